"""Groundwork of the native FMUs: the C port of the model assembly and of the exact ZOH
stepping, compiled with gcc here, against the Python model it ports."""
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import eigh, expm

from conftest import PAPER_ANGLES
from peterfmu import derive
from peterfmu.effects import resolve
from peterfmu.model import assemble
from peterfmu.native import NativeModel, params_header
from peterfmu.parameters import Values
from peterfmu.statespace import zoh

CASES = [("single", {}), ("single", PAPER_ANGLES), ("single", dict(PAPER_ANGLES, paper_eq1=True)),
         ("single", {"theta0": 0.05, "eta0": 0.03, "phi0": 0.4, "I22": 3e-4, "l_c": 0.72}),
         ("double", {}), ("double", {"theta0": 0.02, "a_eta0": 0.01, "a_phi0": 0.3}),
         ("double", dict(PAPER_ANGLES, paper_eq1=True))]


@pytest.fixture(scope="module")
def native():
    return {m: NativeModel(m) for m in ("single", "double")}


def test_generated_c_kinematics_are_up_to_date():
    assert Path(derive.GENERATED_C).read_text() == derive.generate_c(), "run: python -m peterfmu.derive"


@pytest.mark.parametrize("model, overrides", CASES)
def test_c_model_assembles_the_same_state_space_as_python(native, model, overrides):
    """A, B, C of the C port equal the Python model's to 1e-14 of each matrix's largest entry."""
    A, B, C, q = native[model].assemble(Values(model, overrides).values)
    lin = assemble(model, overrides)
    for mine, ref in zip((A, B, C), lin.state_space()[:3]):
        assert np.max(np.abs(mine - ref)) <= 1e-14 * np.max(np.abs(ref))
    np.testing.assert_allclose(q, lin.q_eq, rtol=0, atol=1e-15)


@pytest.mark.parametrize("h, tol", [(0.04, 1e-14), (1.0, 1e-13), (30.0, 1e-10)])
def test_c_transition_matrix_accuracy_against_the_exact_modal_one(native, h, tol):
    """The undamped model's exact transition matrix from its modes (cos, sin of omega h) is the
    reference. Measured accuracy of the C expm (balancing, Pade degree by norm, scaling and
    squaring), relative to the largest entry: 1.2e-15 at 0.04 s, 1.4e-14 at 1 s, 3e-11 at 30 s
    (the Python model, balanced + scipy.linalg.expm: 1.7e-15, 2.2e-13, 3e-11; unbalanced the C
    port had 4e-14 at 0.04 s)."""
    lin = assemble("double", PAPER_ANGLES)
    A, B, C, _ = lin.state_space()
    w2, V = eigh(lin.K, lin.M)
    w, Vi = np.sqrt(w2), np.linalg.inv(V)
    c, s = np.cos(w * h), np.sin(w * h)
    exact = np.block([[V @ np.diag(c) @ Vi, V @ np.diag(s / w) @ Vi], [V @ np.diag(-w * s) @ Vi, V @ np.diag(c) @ Vi]])
    Phi, Gam = native["double"].zoh(A, B, h)
    assert np.max(np.abs(Phi - exact)) <= tol * np.max(np.abs(exact))
    Phi_ref, Gam_ref = zoh(A, B, h)
    assert np.max(np.abs(Gam - Gam_ref)) <= tol * np.max(np.abs(Gam_ref))


def test_c_expm_of_a_rotation_is_exact_to_round_off(native):
    w, h = 53.16, 1.0                       # the bounce over a 1 s step: 53 rad
    A = np.array([[0.0, 1.0], [-w * w, 0.0]])
    Phi, _ = native["single"].zoh(np.pad(A, ((0, 6), (0, 6))), np.zeros((8, 6)), h)
    exact = expm(A * h)
    ref = np.array([[np.cos(w * h), np.sin(w * h) / w], [-w * np.sin(w * h), np.cos(w * h)]])
    np.testing.assert_allclose(exact, ref, atol=1e-11 * w)
    assert np.max(np.abs(Phi[:2, :2] - ref)) <= 1e-11 * w


def test_effect_without_a_native_implementation_is_refused():
    class Fake:
        name, params = "damping", ()
    with pytest.raises(ValueError, match=r"effect 'damping' has no native implementation: allowed sensor_crosstalk"):
        params_header("single", [Fake()])
    assert "PF_xtalk_rz" in params_header("single", resolve(["sensor_crosstalk"]))


@pytest.mark.parametrize("r", [(0.02, -0.01, 0.05), (1e-9, 0.0, -2e-9), (0.0, 0.0, 0.0)])
def test_c_sensor_crosstalk_is_the_same_exact_rotation_as_python(r):
    """sensor_crosstalk built into a native FMU: its readout C equals the Python model's (the exact
    rotation exp(-[r]x), Rodrigues; series below |r| = 1e-6) to 1e-14 of C's largest entry, and the
    frame rotation is orthogonal to round-off."""
    from peterfmu.effects import rotation
    eff = resolve(["sensor_crosstalk"])
    nm = NativeModel("single", eff)
    over = dict(zip(("xtalk_rx", "xtalk_ry", "xtalk_rz"), r))
    vals = Values("single", over, extra=tuple(p for e in eff for p in e.params)).values
    _, _, C, _ = nm.assemble(vals)
    ref = assemble("single", over, eff).state_space()[2]
    assert np.max(np.abs(C - ref)) <= 1e-14 * np.max(np.abs(ref))
    R = rotation(np.array(r))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
