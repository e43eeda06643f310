"""Native FMI 2.0 co-simulation FMUs: no Python in the FMU at run time."""
import math

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from conftest import PAPER_ANGLES
from fmu_helpers import logged_error, refused_at_initialization
from peterfmu.fmusim import LogCollector, run_fmu, slave
from peterfmu.model import OUTPUTS
from peterfmu.native import bench_native

START = dict(PAPER_ANGLES, theta_start=1e-5, eta_start=2e-5, phi_start=1e-4, delta_start=1e-7)


@pytest.mark.parametrize("name", ["SinglePendulum", "DoublePendulum"])
def test_native_fmus_validate_and_carry_their_sources(native_dir, name):
    import zipfile
    for path, srcs in ((native_dir / f"{name}.fmu", ("fmi2.c",)),
                       (native_dir / "fmi3" / f"{name}.fmu", ("fmi3.c", "fmi2.c", "buildDescription.xml",
                                                             "fmi3Functions.h"))):
        assert validate_fmu(str(path)) == [], path
        members = zipfile.ZipFile(path).namelist()
        for f in ("peterfmu_model.c", "peterfmu_kinematics.c", "peterfmu_params.h", *srcs):
            assert f"sources/{f}" in members, (path, f)


@pytest.mark.parametrize("name", ["SinglePendulum", "DoublePendulum"])
def test_fmi3_fmu_steps_exactly_like_the_fmi2_one(native_dir, name):
    sv = dict(START, paper_eq1=True)
    t2, y2 = run_fmu(native_dir / f"{name}.fmu", sv, 200.0, 0.04)
    t3, y3 = run_fmu(native_dir / "fmi3" / f"{name}.fmu", sv, 200.0, 0.04)
    assert np.array_equal(y2, y3)


@pytest.mark.parametrize("name", ["SinglePendulum", "DoublePendulum"])
def test_model_exchange_under_cvode_converges_to_the_exact_stepping(native_dir, name):
    """fmpy's CVode on the ME interface vs exact ZOH stepping of the CS interface, 20 s: the
    difference is CVode's (BDF) global error, so it must shrink with the tolerance: at rtol 1e-10
    below 1e-5 of each channel's amplitude (the 8.5 Hz bounce in z is hardest, 1e-6 measured) and
    below what rtol 1e-8 gives in every channel (with the states' nominals, 2e-10 to 4e-5 there)."""
    import fmpy
    sv = dict(PAPER_ANGLES, theta_start=1e-2, eta_start=2e-2, phi_start=1e-1, delta_start=1e-3)
    path = str(native_dir / f"{name}.fmu")
    cs = fmpy.simulate_fmu(path, fmi_type="CoSimulation", stop_time=20.0, output_interval=0.04, step_size=0.04,
                           start_values=sv, output=list(OUTPUTS))
    err = {}
    for rtol in (1e-8, 1e-10):
        me = fmpy.simulate_fmu(path, fmi_type="ModelExchange", solver="CVode", relative_tolerance=rtol,
                               stop_time=20.0, output_interval=0.04, start_values=sv, output=list(OUTPUTS))
        err[rtol] = np.array([np.max(np.abs(me[o] - cs[o])) / np.max(np.abs(cs[o])) for o in OUTPUTS])
    assert np.all(err[1e-10] < 1e-5)
    assert np.all(err[1e-10] < err[1e-8])


def test_native_single_pendulum_steps_over_a_million_times_a_second_from_c():
    """The goal: >= 1 M steps/s from a C host (fmi2DoStep + fmi2GetReal of six outputs);
    measured here ~9 M/s (single) and ~3 M/s (double). A loose floor, not a timing test."""
    assert bench_native("single", steps=2_000_000)["steps_per_second"] > 1e6


@pytest.mark.parametrize("name", ["SinglePendulum", "DoublePendulum"])
def test_native_and_pythonfmu_fmus_agree(fmu_dir, native_dir, name):
    """1000 s at 0.04 s steps, misaligned, all coordinates displaced, torque and force inputs: 1e-10 of each channel's
    amplitude (measured 2e-11 to 4e-11: both step exactly, their transition matrices differ by
    ~1e-15 of rounding, which accumulates over 25000 steps; over a day at 1 s steps it reaches
    4e-9, see the README)."""
    from peterfmu.model import INPUTS
    sig = np.zeros(3, dtype=[("time", float)] + [(n, float) for n in INPUTS])
    sig["time"] = (0.0, 500.0, 1000.0)
    sig["tau_z"] = (1e-11, -2e-11, -2e-11)   # fmpy interpolates: a torque ramp through zero
    sig["F_x"] = (1e-8, 1e-8, 0.0)
    t1, y1 = run_fmu(native_dir / f"{name}.fmu", START, 1000.0, 0.04, input=sig)
    t2, y2 = run_fmu(fmu_dir / f"{name}.fmu", START, 1000.0, 0.04, input=sig)
    assert np.max(np.abs(y1 - y2) / np.max(np.abs(y2), axis=0)) < 1e-10


def test_native_bad_input_is_an_fmi2error_naming_it(native_dir):
    log = LogCollector.get()
    fmu = native_dir / "SinglePendulum.fmu"
    for name, value, match in (("m", -1.0, r"parameter m = -1 \[kg\] is out of range: allowed \(0, 100\] kg"),
                               ("I33", 1e-3, r"parameter I33 = 0.001 \[kg.m2\] exceeds the sum"),
                               ("theta0", 0.5, r"parameter theta0 = 0.5 \[rad\] is out of range"),
                               ("kappa_t", math.nan, r"parameter kappa_t = nan is not finite")):
        s = refused_at_initialization(fmu, f"nbad_{name}", name, value, log)
        with pytest.raises(FMICallException, match=r"status 3 \(error\)"):
            s.doStep(0.0, 0.04)                               # not initialized
        s.freeInstance()
        assert logged_error(log, f"nbad_{name}", match), name
    s, vr = slave(fmu, "nbad_steps", log)
    s.setupExperiment(startTime=0.0); s.enterInitializationMode(); s.exitInitializationMode()
    with pytest.raises(FMICallException, match="status 3"):
        s.doStep(0.0, -0.04)
    s.setReal([vr["tau_z"]], [math.nan])
    with pytest.raises(FMICallException, match="status 3"):
        s.doStep(0.0, 0.04)
    s.setReal([vr["tau_z"]], [0.0])
    s.doStep(0.0, 0.04)
    s.terminate(); s.freeInstance()


def test_native_two_instances_and_state_restore(native_dir):
    fmu = native_dir / "DoublePendulum.fmu"
    a, vra = slave(fmu, "na")
    b, vrb = slave(fmu, "nb")
    for s, vr, v in ((a, vra, 1e-5), (b, vrb, 2e-5)):
        s.setupExperiment(startTime=0.0); s.enterInitializationMode()
        s.setReal([vr["theta_start"]], [v])
        s.exitInitializationMode()
    for k in range(100):
        a.doStep(k * 0.04, 0.04); b.doStep(k * 0.04, 0.04)
    assert b.getReal([vrb["y"]])[0] == pytest.approx(2 * a.getReal([vra["y"]])[0], rel=1e-12)
    state = a.serializeFMUstate(a.getFMUstate())
    first = [a.doStep((100 + k) * 0.04, 0.04) or a.getReal([vra["y"]])[0] for k in range(50)]
    a.setFMUstate(a.deSerializeFMUstate(state))
    second = [a.doStep((100 + k) * 0.04, 0.04) or a.getReal([vra["y"]])[0] for k in range(50)]
    assert first == second
    for s in (a, b):
        s.terminate(); s.freeInstance()
