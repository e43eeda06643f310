"""An effect the catalogue lacks: an electrostatic torsional spring on the TM (e.g. from a
capacitive sensor's bias), written the way the README walks through.

Usage:  peterfmu compare DATA --effect-file validation/examples/electrostatic_spring.py \
            --effect electrostatic_spring
"""
from peterfmu.effects import Effect, register
from peterfmu.model import with_terms
from peterfmu.parameters import Param


@register
class ElectrostaticSpring(Effect):
    """Adds k_es to the torsional stiffness of the TM (K[phi, phi] += k_es).

    Degenerate with a larger kappa_t in one run: only a change of the bias (k_es ~ V^2) tells them apart.
    """

    name = "electrostatic_spring"
    explanation = "an extra torsional stiffness from the sensor's electrostatic bias: the torsion line moves up"
    params = (Param("k_es", 0.0, "N.m/rad", -1e-8, 1e-8, "electrostatic torsional stiffness", "effect default: off"),)
    search = {"k_es": (-2e-9, 2e-9)}
    degeneracy = "indistinguishable from a larger kappa_t in one run"

    def apply(self, lin, values):
        K = lin.K.copy()
        j = lin.index("phi") if "phi" in lin.coordinates else lin.index("phi_b")
        K[j, j] += values["k_es"]
        return with_terms(lin, K=K)
