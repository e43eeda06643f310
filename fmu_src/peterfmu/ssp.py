"""The closed-loop system as SSP 1.0: ``build/closed_loop.ssp`` (SinglePendulum) and
``build/closed_loop_double.ssp`` (DoublePendulum), written by ``peterfmu build``.

Three components: ``tm`` (the pendulum FMU), ``controller`` (Controller.fmu) and ``disturbance``
(Disturbance.fmu). Connections: tm.phi -> controller.phi, tm.x -> controller.x,
controller.tau_z -> tm.tau_z, controller.F_x -> tm.F_x, disturbance.tau_z -> controller.inj_tau_z,
disturbance.F_x -> controller.inj_F_x (the injection enters at the actuator command).

The scenario's parameters are written twice, with the same values: as ParameterBindings inside the
SSD (libcosim applies them; fmpy's ``simulate_ssp`` ignores them) and as a parameter set
``closed_loop.ssv`` next to the SSD in the archive, with component-qualified names, which fmpy
takes as ``parameter_set``.
"""
from __future__ import annotations

import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

SCENARIO = {
    "tm": {"phi_start": 1e-5, "theta_start": 1e-6, "eta_start": 2e-6},
    "controller": {"kp_phi": 3.7e-7, "kd_phi": 5.2e-6, "kp_x": 0.5, "kd_x": 0.2, "sample_period": 0.04},
    "disturbance": {"sine_tau_z": 1e-12, "sine_F_x": 1e-10, "sine_frequency": 0.02, "noise_tau_z": 1e-13,
                    "noise_F_x": 1e-11, "sample_period": 0.04, "seed": 7},
}
"""Default closed-loop scenario: a displaced TM held by the controller, an injection sine near the
closed-loop torsion resonance and a little seeded noise."""

STEP = 0.04
CONNECTIONS = [("tm", "phi", "controller", "phi"), ("tm", "x", "controller", "x"),
               ("controller", "tau_z", "tm", "tau_z"), ("controller", "F_x", "tm", "F_x"),
               ("disturbance", "tau_z", "controller", "inj_tau_z"), ("disturbance", "F_x", "controller", "inj_F_x")]
CONNECTORS = {"tm": [("tau_z", "input"), ("F_x", "input"), ("x", "output"), ("y", "output"), ("z", "output"),
                     ("theta", "output"), ("eta", "output"), ("phi", "output")],
              "controller": [("phi", "input"), ("x", "input"), ("inj_tau_z", "input"), ("inj_F_x", "input"),
                             ("tau_z", "output"), ("F_x", "output")],
              "disturbance": [("tau_z", "output"), ("F_x", "output")]}
_NS = ('xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon" '
       'xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription" '
       'xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues"')


def _value(name, v):
    kind = "Integer" if name == "seed" else "Real"
    return f'<ssv:Parameter name={quoteattr(name)}><ssv:{kind} value="{v!r}"/></ssv:Parameter>'


def ssd_text(fmu_name: str, scenario: dict = SCENARIO, stop_time: float = 300.0) -> str:
    """SystemStructure.ssd of the closed loop around ``fmu_name`` (e.g. "SinglePendulum")."""
    sources = {"tm": fmu_name, "controller": "Controller", "disturbance": "Disturbance"}
    parts = [f'<?xml version="1.0" encoding="UTF-8"?>\n<ssd:SystemStructureDescription {_NS} '
             f'name="closed_loop" version="1.0">', '<ssd:System name="closed_loop">', "<ssd:Elements>"]
    for comp, src in sources.items():
        parts.append(f'<ssd:Component name="{comp}" source="resources/{src}.fmu" '
                     'type="application/x-fmu-sharedlibrary">')
        parts.append("<ssd:Connectors>")
        for name, kind in CONNECTORS[comp]:
            parts.append(f'<ssd:Connector name="{name}" kind="{kind}"><ssc:Real/></ssd:Connector>')
        parts.append("</ssd:Connectors>")
        parts.append("<ssd:ParameterBindings><ssd:ParameterBinding><ssd:ParameterValues>"
                     f'<ssv:ParameterSet version="1.0" name="{comp}"><ssv:Parameters>')
        parts += [_value(n, v) for n, v in scenario[comp].items()]
        parts.append("</ssv:Parameters></ssv:ParameterSet></ssd:ParameterValues></ssd:ParameterBinding>"
                     "</ssd:ParameterBindings>")
        parts.append("</ssd:Component>")
    parts.append("</ssd:Elements>")
    parts.append("<ssd:Connections>")
    for a, ca, b, cb in CONNECTIONS:
        parts.append(f'<ssd:Connection startElement="{a}" startConnector="{ca}" endElement="{b}" endConnector="{cb}"/>')
    parts.append("</ssd:Connections>")
    parts.append("</ssd:System>")
    parts.append(f'<ssd:DefaultExperiment startTime="0.0" stopTime="{stop_time!r}"/>')
    parts.append("</ssd:SystemStructureDescription>")
    return "\n".join(parts) + "\n"


def ssv_text(scenario: dict = SCENARIO) -> str:
    """The same parameters as a parameter set with component-qualified names (for fmpy)."""
    params = [_value(f"{comp}.{n}", v) for comp, values in scenario.items() for n, v in values.items()]
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n<ssv:ParameterSet {_NS} version="1.0" name="closed_loop">\n'
            "<ssv:Parameters>\n" + "\n".join(params) + "\n</ssv:Parameters>\n</ssv:ParameterSet>\n")


def write_closed_loop_ssps(out, models=("single", "double")) -> list[Path]:
    """Write closed_loop.ssp (single) and closed_loop_double.ssp (double) with the FMUs in ``out``."""
    from .build import COMPANIONS, FMU_NAMES
    out = Path(out)
    written = []
    for model in models:
        name = FMU_NAMES[model]
        path = out / ("closed_loop.ssp" if model == "single" else "closed_loop_double.ssp")
        with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("SystemStructure.ssd", ssd_text(name))
            z.writestr("closed_loop.ssv", ssv_text())
            for fmu in (name, *COMPANIONS):
                z.write(out / f"{fmu}.fmu", f"resources/{fmu}.fmu")
        written.append(path)
    return written
