"""Native FMI 2.0 co-simulation FMUs (issue #8, in progress): no Python in the FMU at run time."""
import math
import re

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from conftest import PAPER_ANGLES
from peterfmu.fmusim import LogCollector, run_fmu, slave
from peterfmu.native import build_native

START = dict(PAPER_ANGLES, theta_start=1e-5, eta_start=2e-5, phi_start=1e-4, delta_start=1e-7)


@pytest.fixture(scope="module")
def native_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("native")
    build_native(out)
    return out


@pytest.mark.parametrize("name", ["SinglePendulum", "DoublePendulum"])
def test_native_fmu_validates_and_carries_its_sources(native_dir, name):
    import zipfile
    assert validate_fmu(str(native_dir / f"{name}.fmu")) == []
    members = zipfile.ZipFile(native_dir / f"{name}.fmu").namelist()
    for f in ("peterfmu_model.c", "peterfmu_kinematics.c", "fmi2_cs.c", "peterfmu_params.h"):
        assert f"sources/{f}" in members


@pytest.mark.parametrize("name", ["SinglePendulum", "DoublePendulum"])
def test_native_and_pythonfmu_fmus_agree(fmu_dir, native_dir, name):
    """1000 s at 0.04 s steps, misaligned, all coordinates displaced: 1e-10 of each channel's
    amplitude (measured 2e-11 to 4e-11: both step exactly, their transition matrices differ by
    ~1e-15 of rounding, which accumulates over 25000 steps)."""
    t1, y1 = run_fmu(native_dir / f"{name}.fmu", START, 1000.0, 0.04)
    t2, y2 = run_fmu(fmu_dir / f"{name}.fmu", START, 1000.0, 0.04)
    assert np.max(np.abs(y1 - y2) / np.max(np.abs(y2), axis=0)) < 1e-10


def test_native_bad_input_is_an_fmi2error_naming_it(native_dir):
    log = LogCollector.get()
    fmu = native_dir / "SinglePendulum.fmu"
    for name, value, match in (("m", -1.0, r"parameter m = -1 \[kg\] is out of range: allowed \(0, 100\] kg"),
                               ("I33", 1e-3, r"parameter I33 = 0.001 \[kg.m2\] exceeds the sum"),
                               ("theta0", 0.5, r"parameter theta0 = 0.5 \[rad\] is out of range"),
                               ("kappa_t", math.nan, r"parameter kappa_t = nan is not finite")):
        s, vr = slave(fmu, f"nbad_{name}", log)
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.setReal([vr[name]], [value])
        with pytest.raises(FMICallException, match=r"status 3 \(error\)"):
            s.exitInitializationMode()
        with pytest.raises(FMICallException, match=r"status 3 \(error\)"):
            s.doStep(0.0, 0.04)                               # not initialized
        s.freeInstance()
        assert any(i == f"nbad_{name}" and st == 3 and re.search(match, m) for i, st, m in log.messages), name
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
