"""Running the closed-loop SSP with two independent hosts, and the loop's theory.

* :func:`run_fmpy` -- a small fixed-step master on fmpy's FMU2Slave (this package): instantiate,
  apply the SSV parameter set, initialize, read every output and pass it along the connections,
  then per communication step: set inputs, step every FMU from the same time (Jacobi), read the
  outputs, pass them along. fmpy's own ``fmpy.ssp.simulate_ssp`` differs in two ways: it starts
  every connector at 0 instead of the FMUs' initial outputs (so the controller's first sample sees
  phi = 0), and it labels each row with the step's start time though it holds the values at its
  end; :func:`run_fmpy_simulate_ssp` runs it for comparison.
* :func:`run_libcosim` -- the Open Simulation Platform's C++ engine through libcosimpy, which
  applies the SSD's ParameterBindings itself and uses the same Jacobi fixed-step scheme.
* :func:`closed_loop_reference` -- the loop computed from the model's state-space matrices and
  the controller's discrete law alone (no FMU): exact zero-order-hold plant, one communication
  step from each output to the input it feeds.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from .companions import disturbance_value, pd_step, saturate
from .model import INPUTS, OUTPUTS, assemble, initial_state
from .parameters import Values
from .ssp import CONNECTIONS, SCENARIO
from .statespace import zoh

RECORDED = [("tm", o) for o in OUTPUTS] + [("controller", "tau_z"), ("controller", "F_x"),
                                           ("disturbance", "tau_z"), ("disturbance", "F_x")]
"""Signals recorded by both hosts, as (component, variable)."""


def run_fmpy(ssp_path, stop_time: float, step: float = 0.04, overrides: dict | None = None):
    """Simulate the SSP with the package's fmpy master; returns (t, {"comp.var": values})."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from fmpy.ssp.ssd import find_components, read_ssd, read_ssv

    ssd = read_ssd(str(ssp_path))
    params = {p.name: p.value for p in read_ssv(str(ssp_path), "closed_loop.ssv").parameters}
    for comp, values in (overrides or {}).items():
        params.update({f"{comp}.{k}": v for k, v in values.items()})
    unzip = Path(extract(str(ssp_path)))
    fmus, vrs, types = {}, {}, {}
    for comp in find_components(ssd.system):
        path = unzip / comp.source
        md = read_model_description(str(path))
        vrs[comp.name] = {v.name: v.valueReference for v in md.modelVariables}
        types[comp.name] = {v.name: v.type for v in md.modelVariables}
        s = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(path)),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName=comp.name)
        s.instantiate()
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        for name, value in params.items():
            c, _, var = name.partition(".")
            if c == comp.name:
                if types[c][var] == "Integer":
                    s.setInteger([vrs[c][var]], [int(value)])
                else:
                    s.setReal([vrs[c][var]], [float(value)])
        s.exitInitializationMode()
        fmus[comp.name] = s

    def get(c, v):
        return fmus[c].getReal([vrs[c][v]])[0]

    def transfer():
        values = [get(a, ca) for a, ca, b, cb in CONNECTIONS]
        for (a, ca, b, cb), value in zip(CONNECTIONS, values):
            fmus[b].setReal([vrs[b][cb]], [value])

    n = int(round(stop_time / step))
    t = np.arange(n + 1) * step
    rec = {f"{c}.{v}": np.empty(n + 1) for c, v in RECORDED}

    def record(k):
        for c, v in RECORDED:
            rec[f"{c}.{v}"][k] = get(c, v)

    transfer()
    record(0)
    for k in range(n):
        for s in fmus.values():
            s.doStep(currentCommunicationPoint=t[k], communicationStepSize=step)
        transfer()
        record(k + 1)
    for s in fmus.values():
        s.terminate()
        s.freeInstance()
    return t, rec


def run_fmpy_simulate_ssp(ssp_path, stop_time: float, step: float = 0.04):
    """fmpy's own SSP master (with the SSV parameter set), for comparison; (t, {"comp.var": values})."""
    from fmpy.ssp.simulation import simulate_ssp
    from fmpy.ssp.ssd import read_ssv

    ps = read_ssv(str(ssp_path), "closed_loop.ssv")
    res = simulate_ssp(str(ssp_path), stop_time=stop_time, step_size=step, parameter_set=ps)
    return res["time"], {name: res[name] for name in res.dtype.names if name != "time"}


def run_libcosim(ssp_path, stop_time: float, step: float = 0.04):
    """Simulate the SSP with libcosim (libcosimpy); (t, {"comp.var": values}).

    libcosimpy counts time in integer nanoseconds.
    """
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.WARNING)  # libcosim logs every FMI call at debug level otherwise

    with tempfile.TemporaryDirectory(prefix="peterfmu_ssp_") as tmp:
        # libcosim reads an SSP folder; unpack the archive
        import zipfile
        zipfile.ZipFile(ssp_path).extractall(tmp)
        step_ns = int(round(step * 1e9))
        ex = CosimExecution.from_ssp_file(tmp, step_size=step_ns)
        n = int(round(stop_time / step))
        obs = CosimObserver.create_time_series(buffer_size=n + 2)
        ex.add_observer(obs)
        index = {info.name.decode(): info.index for info in ex.slave_infos()}
        refs = {}
        for c, v in RECORDED:
            vr = {d.name.decode(): d.reference for d in ex.slave_variables(index[c])}[v]
            refs[(c, v)] = vr
            obs.start_time_series(index[c], vr, CosimVariableType.REAL)
        ex.simulate_until(int(round(stop_time * 1e9)))
        rec = {}
        t = None
        for (c, v), vr in refs.items():
            # libcosimpy 0.0.6 trims its buffer by counting step numbers equal to 0, which also drops
            # the last real sample when step 0 is included: fetch the last step separately.
            times, steps, values = obs.time_series_real_samples(index[c], vr, 0, n + 1)
            t_last, s_last, v_last = obs.time_series_real_samples(index[c], vr, n, 1)
            rec[f"{c}.{v}"] = np.asarray(list(values) + list(v_last), dtype=float)[:n + 1]
            t = np.asarray(list(times) + list(t_last), dtype=float)[:n + 1] * 1e-9
    return t, rec


def closed_loop_reference(model: str = "single", scenario: dict = SCENARIO, stop_time: float = 300.0,
                          step: float = 0.04, overrides: dict | None = None):
    """The closed loop from the model's matrices and the controller's law (no FMU).

    Same Jacobi exchange as the hosts: the plant steps with the controller output of the previous
    communication point, the controller samples the plant output and the disturbance at the start
    of its step, its new command reaches the plant one step later.

    Returns
    -------
    t : ndarray
    rec : dict
        "tm.x" ... "tm.phi", "controller.tau_z", "controller.F_x", "disturbance.tau_z", "disturbance.F_x".
    """
    sc = {c: dict(v) for c, v in scenario.items()}
    for c, v in (overrides or {}).items():
        sc[c].update(v)
    values = Values(model, sc["tm"])
    lin = assemble(model, values)
    A, B, C, _ = lin.state_space()
    phi_m, gamma = zoh(A, B, step)
    x = initial_state(lin, values.values)
    ctl, dist = sc["controller"], sc["disturbance"]
    dp = {k: dist[k] for k in ("sine_tau_z", "sine_F_x", "sine_frequency", "noise_tau_z", "noise_F_x",
                               "sample_period")}
    seed = int(dist["seed"])
    limits = (ctl.get("tau_max", 1e-6), ctl.get("F_max", 1e-4))
    n = int(round(stop_time / step))
    t = np.arange(n + 1) * step
    rec = {f"{c}.{v}": np.empty(n + 1) for c, v in RECORDED}
    u_ctrl = np.zeros(2)                       # controller outputs (tau_z, F_x), initially 0
    d = np.array(disturbance_value(dp, seed, 0.0))
    y = C @ x
    prev = (y[OUTPUTS.index("phi")], y[OUTPUTS.index("x")])
    iz, ifx = INPUTS.index("tau_z"), INPUTS.index("F_x")
    for k in range(n + 1):
        for i, o in enumerate(OUTPUTS):
            rec[f"tm.{o}"][k] = y[i]
        rec["controller.tau_z"][k], rec["controller.F_x"][k] = u_ctrl
        rec["disturbance.tau_z"][k], rec["disturbance.F_x"][k] = d
        if k == n:
            break
        phi_k, x_k = y[OUTPUTS.index("phi")], y[OUTPUTS.index("x")]
        u = np.zeros(len(INPUTS))
        u[iz], u[ifx] = u_ctrl
        x = phi_m @ x + gamma @ u
        new = (saturate(pd_step(phi_k, prev[0], ctl["kp_phi"], ctl["kd_phi"], ctl["sample_period"]) + d[0],
                        limits[0]),
               saturate(pd_step(x_k, prev[1], ctl["kp_x"], ctl["kd_x"], ctl["sample_period"]) + d[1], limits[1]))
        prev = (phi_k, x_k)
        u_ctrl = np.array(new)
        d = np.array(disturbance_value(dp, seed, t[k + 1]))
        y = C @ x
    return t, rec


def injection_response(model: str = "single", f_hz: float = 0.02, step: float = 0.04,
                       ctl: dict | None = None, pendulum: dict | None = None) -> complex:
    """Closed-loop frequency response phi / injected tau_z at f_hz, from the matrices (z-domain).

    The discrete loop (Jacobi exchange, one step from each output to its input):
    plant  x_{k+1} = Phi x_k + Gamma_tau u_k,   phi_k = c x_k
    control u_{k+1} = -(kp phi_k + kd (phi_k - phi_{k-1}) / Ts) + d_k
    (the x loop is decoupled from phi in the ideal pendulum and is left out here).
    Solved at z = exp(i 2 pi f Ts): phi = c (zI - Phi)^-1 Gamma u, u = z^-1 (K(z) phi + d),
    K(z) = -(kp + kd (1 - z^-1) / Ts).
    """
    ctl = dict(SCENARIO["controller"], **(ctl or {}))
    lin = assemble(model, pendulum or {})
    A, B, C, _ = lin.state_space()
    phi_m, gamma = zoh(A, B, step)
    c = C[OUTPUTS.index("phi")]
    g = gamma[:, INPUTS.index("tau_z")]
    z = np.exp(2j * np.pi * f_hz * step)
    P = c @ np.linalg.solve(z * np.eye(len(phi_m)) - phi_m, g)
    K = -(ctl["kp_phi"] + ctl["kd_phi"] * (1 - 1 / z) / ctl["sample_period"])
    # phi = P u, u = z^-1 (K phi + d)  ->  phi = P z^-1 d / (1 - P z^-1 K)
    return complex(P / z / (1 - P * K / z))
