"""Closed loop: the SSP run by two hosts that share no code, against the loop's theory."""
import numpy as np
import pytest
from fmpy.validation import validate_fmu

from peterfmu.analysis import fit_sinusoids
from peterfmu.cosim import (closed_loop_reference, injection_response, run_fmpy, run_fmpy_simulate_ssp,
                            run_libcosim)
from peterfmu.fmusim import slave

SINE_ONLY = {"disturbance": {"noise_tau_z": 0.0, "noise_F_x": 0.0, "sine_F_x": 0.0},
             "tm": {"phi_start": 0.0, "theta_start": 0.0, "eta_start": 0.0}}


@pytest.mark.parametrize("name", ["Controller", "Disturbance"])
def test_companion_fmus_validate(fmu_dir, name):
    assert validate_fmu(str(fmu_dir / f"{name}.fmu")) == []


@pytest.mark.parametrize("ssp", ["closed_loop.ssp", "closed_loop_double.ssp"])
def test_fmpy_and_libcosim_agree(fmu_dir, ssp):
    """Both hosts use the same Jacobi fixed-step exchange; they agree to 1e-12 of each signal's range
    (in practice to the last bit). libcosim applies the SSD's ParameterBindings, fmpy the SSV."""
    t1, a = run_fmpy(fmu_dir / ssp, 60.0)
    t2, b = run_libcosim(fmu_dir / ssp, 60.0)
    np.testing.assert_allclose(t2, t1, atol=1e-12)
    for k in a:
        scale = max(np.max(np.abs(a[k])), 1e-300)
        assert np.max(np.abs(a[k] - b[k])) <= 1e-12 * scale, k
    assert np.max(np.abs(a["tm.phi"])) > 0 and np.max(np.abs(a["controller.tau_z"])) > 0


def test_fmpy_simulate_ssp_differs_only_by_its_first_step(fmu_dir):
    """fmpy's own simulate_ssp starts every connector at 0 and stamps the values after a step with the
    step's start time. Shifted by one row, its plant input is ours except the controller's first
    command, which saw phi = 0 instead of phi_start."""
    t1, a = run_fmpy(fmu_dir / "closed_loop.ssp", 20.0)
    t3, c = run_fmpy_simulate_ssp(fmu_dir / "closed_loop.ssp", 20.0)
    ours, theirs = a["controller.tau_z"][1:], c["controller.tau_z"][: len(a["controller.tau_z"]) - 1]
    assert abs(theirs[0] - ours[0]) > 1e-3 * abs(ours[0])         # the first command differs
    assert np.max(np.abs(c["disturbance.tau_z"][:100] - a["disturbance.tau_z"][1:101])) < 1e-25


@pytest.mark.parametrize("model, ssp", [("single", "closed_loop.ssp"), ("double", "closed_loop_double.ssp")])
def test_cosimulation_is_the_discrete_loop_of_the_model_matrices(fmu_dir, model, ssp):
    """The reference loop uses only the state-space matrices (exact ZOH) and the controller's law:
    equal to 1e-10 of each signal over 600 s (a drifting sample clock would show here)."""
    t, a = run_fmpy(fmu_dir / ssp, 600.0)
    tr, r = closed_loop_reference(model, stop_time=600.0)
    for k in ("tm.phi", "tm.x", "tm.y", "controller.tau_z", "controller.F_x"):
        scale = np.max(np.abs(r[k]))
        assert np.max(np.abs(a[k] - r[k])) <= 1e-10 * scale, k


def test_measured_sensitivity_matches_the_analytic_closed_loop_response(fmu_dir):
    """An injected tau_z sine at 0.02 Hz (near the closed-loop torsion resonance, 0.016 Hz): phi's
    steady-state response measured from the co-simulation equals the z-domain closed-loop transfer
    function of the model's matrices and the controller's law, to 1e-6 (the transient has decayed
    by e^-20 after 300 s)."""
    t, a = run_fmpy(fmu_dir / "closed_loop.ssp", 600.0, overrides=SINE_ONLY)
    sel = t > 300.0
    fit = fit_sinusoids(np.column_stack([a["tm.phi"][sel], a["disturbance.tau_z"][sel]]), 25.0, [0.02],
                        refine=False)
    measured = fit.amplitudes[0, 0] / fit.amplitudes[0, 1] * np.exp(1j * (fit.phases[0, 0] - fit.phases[0, 1]))
    H = injection_response("single", 0.02)
    assert abs(measured / H - 1) < 1e-6
    # the loop moved and damped the torsion resonance: near the open-loop line (2.15 mHz) the open
    # loop responds 100 times more than the closed one
    f_t = 0.0021499458 * 1.001
    off = {"kp_phi": 0.0, "kd_phi": 0.0}
    assert abs(injection_response("single", f_t, ctl=off)) > 100 * abs(injection_response("single", f_t))


def test_disturbance_is_reproducible_by_seed(fmu_dir):
    runs = []
    for seed in (7, 7, 8):
        t, a = run_fmpy(fmu_dir / "closed_loop.ssp", 10.0, overrides={"disturbance": {"seed": seed}})
        runs.append(a["disturbance.tau_z"])
    assert np.array_equal(runs[0], runs[1]) and not np.array_equal(runs[0], runs[2])


@pytest.mark.parametrize("name", ["DoublePendulum", "Controller", "Disturbance"])
def test_state_save_run_restore_rerun_is_identical(fmu_dir, name):
    s, vr = slave(fmu_dir / f"{name}.fmu", f"state_{name}")
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    if name == "DoublePendulum":
        s.setReal([vr["theta_start"]], [1e-5])
    if name == "Disturbance":
        s.setReal([vr["noise_tau_z"], vr["sine_F_x"]], [1e-12, 1e-9])
    s.exitInitializationMode()
    outs = {"DoublePendulum": ["y", "theta"], "Controller": ["tau_z", "F_x"], "Disturbance": ["tau_z", "F_x"]}[name]

    def step(k):
        if name == "Controller":  # a moving measurement, so that the PD law has something to do
            s.setReal([vr["phi"], vr["x"]], [1e-5 * np.sin(0.1 * k), 1e-6 * np.cos(0.2 * k)])
        s.doStep(k * 0.04, 0.04)
        return s.getReal([vr[o] for o in outs])

    for k in range(50):
        step(k)
    state = s.serializeFMUstate(s.getFMUstate())
    run = lambda: [step(50 + k) for k in range(50)]  # noqa: E731
    first = run()
    s.setFMUstate(s.deSerializeFMUstate(state))
    second = run()
    s.terminate(); s.freeInstance()
    assert first == second and len(set(map(tuple, first))) > 1
