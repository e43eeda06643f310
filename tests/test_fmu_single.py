"""SinglePendulum.fmu driven by fmpy only (no back door into the Python model)."""
import math
import re
import subprocess
import sys
import zipfile
from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from conftest import PAPER_ANGLES
from peterfmu.fmusim import LogCollector, measure_lines, run_fmu, slave
from peterfmu.model import INPUTS, OUTPUTS, assemble
from peterfmu.modes import normal_modes
from peterfmu.parameters import table

START = {"theta_start": 1e-5, "eta_start": 2e-5, "phi_start": 1e-4, "delta_start": 1e-7}


@pytest.fixture(scope="module")
def fmu(fmu_dir):
    return fmu_dir / "SinglePendulum.fmu"


def expected_lines(overrides, alias_fs=None):
    f = np.array([m.frequency_hz for m in normal_modes(assemble("single", overrides))])
    if alias_fs:  # a line sampled at fs shows at |f - k fs|
        f = np.abs(f - np.round(f / alias_fs) * alias_fs)
    return f


def test_fmpy_validate_finds_no_problem(fmu):
    assert validate_fmu(str(fmu)) == []


def test_model_description_carries_the_parameter_table(fmu):
    md = ElementTree.fromstring(zipfile.ZipFile(fmu).read("modelDescription.xml"))
    svs = {sv.get("name"): sv for sv in md.iter("ScalarVariable")}
    for p in table("single"):
        sv = svs[p.name]
        assert sv.get("causality") == "parameter"
        assert p.description in sv.get("description")
        if p.kind == "real":
            real = sv.find("Real")
            if p.unit != "1":
                assert real.get("unit") == p.unit
            assert float(real.get("min")) == p.lower and float(real.get("max")) == p.upper
    for name in OUTPUTS:
        assert svs[name].get("causality") == "output"
    for name in INPUTS:
        assert svs[name].get("causality") == "input"
    assert md.find("DefaultExperiment").get("stopTime") == "1000.0"


def test_simulated_lines_match_the_eigenfrequencies(fmu):
    """Ideal pendulum: torsion, swing and bounce of an fmpy run vs the eigenproblem, 1e-8 relative."""
    t, y = run_fmu(fmu, START, stop_time=2000.0, step=0.04)
    f = expected_lines({})
    chk = measure_lines(y, 25.0, [f[0], f[1], f[3]])          # the ideal swing doublet is degenerate
    assert chk.relative_residual < 1e-9                        # the record is these three lines
    assert np.max(np.abs(chk.relative_error)) < 1e-8


def test_with_paper_eq1_the_fmu_swing_splits_by_14p7_mhz(fmu):
    """The seed paper's eq. (1) at theta0 = 36 mrad, eta0 = -8.4 mrad splits the swing by about 14.7 mHz."""
    sv = dict(START, paper_eq1=True, **PAPER_ANGLES)
    t, y = run_fmu(fmu, sv, stop_time=2000.0, step=0.04)
    chk = measure_lines(y, 25.0, expected_lines(dict(PAPER_ANGLES, paper_eq1=True)))
    assert chk.relative_residual < 1e-9
    split = (chk.measured_hz[2] - chk.measured_hz[1]) * 1e3
    assert split == pytest.approx(14.70, abs=0.01)


def test_consistent_fmu_swing_splits_by_only_0p008_mhz(fmu):
    """Same angles, consistent model: a 5000 s record at 1 s steps (lines aliased by fs = 1 Hz)
    resolves the 0.008 mHz doublet, because its two lines swing in different directions."""
    sv = dict(START, **PAPER_ANGLES)
    t, y = run_fmu(fmu, sv, stop_time=5000.0, step=1.0)
    exp = expected_lines(PAPER_ANGLES, alias_fs=1.0)
    chk = measure_lines(y, 1.0, exp)
    assert chk.relative_residual < 1e-9
    assert np.max(np.abs(chk.relative_error)) < 1e-8
    true_split = np.diff(expected_lines(PAPER_ANGLES))[1] * 1e3
    measured_split = abs(chk.measured_hz[2] - chk.measured_hz[1]) * 1e3   # aliasing flips the order
    assert measured_split == pytest.approx(true_split, rel=1e-3)
    assert measured_split == pytest.approx(0.0082, abs=0.0003)


def test_fmu_output_does_not_depend_on_the_communication_step(fmu):
    """0.04 s vs 1 s steps, 1000 s, misaligned: agreement to 1e-9 of each channel's amplitude."""
    sv = dict(START, **PAPER_ANGLES)
    t1, y1 = run_fmu(fmu, sv, stop_time=1000.0, step=0.04)
    t2, y2 = run_fmu(fmu, sv, stop_time=1000.0, step=1.0)
    idx = np.searchsorted(t1, t2 - 1e-9)
    np.testing.assert_allclose(t1[idx], t2, atol=1e-9)
    scale = np.max(np.abs(y1), axis=0)
    assert np.max(np.abs(y1[idx] - y2) / scale) < 1e-9


def test_several_runs_with_different_parameters_in_one_process(fmu):
    """fmpy unpacks each run into a fresh folder; the slave must not depend on a previous one."""
    for m in (0.08, 0.106, 0.2):
        t, y = run_fmu(fmu, dict(START, m=m), stop_time=300.0, step=0.04)
        exp = expected_lines({"m": m})
        chk = measure_lines(y, 25.0, [exp[0], exp[1], exp[3]])
        assert np.max(np.abs(chk.relative_error)) < 1e-7


def _slave(fmu, name, log=None):
    return slave(fmu, name, log)


def _init(s, vr, **values):
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    for k, v in values.items():
        if isinstance(v, bool):
            s.setBoolean([vr[k]], [v])
        else:
            s.setReal([vr[k]], [v])
    s.exitInitializationMode()


def _run(s, vr, n, h=0.04):
    for k in range(n):
        s.doStep(k * h, h)
    return s.getReal([vr[o] for o in OUTPUTS])


def test_two_instances_in_one_process_and_reinstantiation_after_free(fmu):
    a, vra = _slave(fmu, "a")
    b, vrb = _slave(fmu, "b")
    _init(a, vra, theta_start=1e-5)
    _init(b, vrb, theta_start=2e-5, m=0.2)
    ya, yb = _run(a, vra, 500), _run(b, vrb, 500)
    a.terminate(); a.freeInstance()
    c, vrc = _slave(fmu, "c")
    _init(c, vrc, theta_start=1e-5)
    yc = _run(c, vrc, 500)
    yb2 = _run(b, vrb, 0)
    b.terminate(); b.freeInstance()
    c.terminate(); c.freeInstance()
    assert yc == ya                         # a fresh instance repeats the first one exactly
    assert yb2 == yb and yb != ya           # the second instance kept its own state and parameters


@pytest.mark.parametrize("name, value, match", [
    ("m", -1.0, r"parameter m = -1.0 \[kg\] is out of range: allowed \(0, 100\] kg"),
    ("I11", -1e-4, r"parameter I11 = -0.0001"),
    ("I33", 1e-3, r"I33 = 0.001 .*exceeds the sum"),
    ("l0", 0.0, r"parameter l0 = 0.0 .*allowed \(0, 10\] m"),
    ("kappa_t", 0.0, r"parameter kappa_t = 0.0"),
    ("kappa_b", -1.0, r"parameter kappa_b = -1.0"),
    ("theta0", 0.5, r"parameter theta0 = 0.5 \[rad\] is out of range: allowed \[-0.1, 0.1\] rad"),
    ("m", math.nan, r"parameter m = nan is not finite"),
    ("g", math.inf, r"parameter g = inf is not finite"),
])
def test_bad_parameter_is_an_fmi2error_with_a_message_naming_it(fmu, name, value, match):
    log = LogCollector.get()
    s, vr = _slave(fmu, f"bad_{name}", log)
    with pytest.raises(FMICallException, match=r"fmi2ExitInitializationMode failed with status 3 \(error\)"):
        _init(s, vr, **{name: value})
    s.freeInstance()
    mine = [(st, msg) for inst, st, msg in log.messages if inst == f"bad_{name}"]
    assert any(st == 3 and re.search(match, msg) for st, msg in mine), mine


def test_bad_step_and_input_are_fmi2errors_and_nothing_crashes(fmu):
    s, vr = _slave(fmu, "bad")
    s.setupExperiment(startTime=0.0)
    with pytest.raises(FMICallException, match="status 3"):
        s.doStep(0.0, 0.04)                                  # before initialization
    s.enterInitializationMode(); s.exitInitializationMode()
    with pytest.raises(FMICallException, match="status 3"):
        s.doStep(0.0, -0.04)                                 # negative step
    s.setReal([vr["F_x"]], [math.nan])
    with pytest.raises(FMICallException, match="status 3"):
        s.doStep(0.0, 0.04)                                  # NaN input
    s.setReal([vr["F_x"]], [0.0])
    s.doStep(0.0, 0.04)                                      # the instance is still usable
    assert all(math.isfinite(v) for v in s.getReal([vr[o] for o in OUTPUTS]))
    s.terminate(); s.freeInstance()


def test_fmu_state_restores_the_dynamic_state_exactly(fmu):
    s, vr = _slave(fmu, "state")
    _init(s, vr, theta_start=1e-5, phi_start=1e-4)
    _run(s, vr, 100)
    state = s.serializeFMUstate(s.getFMUstate())
    y1 = [s.doStep(4.0 + k * 0.04, 0.04) or s.getReal([vr[o] for o in OUTPUTS]) for k in range(50)]
    s.setFMUstate(s.deSerializeFMUstate(state))
    y2 = [s.doStep(4.0 + k * 0.04, 0.04) or s.getReal([vr[o] for o in OUTPUTS]) for k in range(50)]
    s.terminate(); s.freeInstance()
    assert y1 == y2


def test_fmpy_simulate_exits_0_from_folders_of_every_length(fmu, tmp_path):
    """pythonfmu 0.7.0 released its interpreter state a second time after exit had freed it (a
    write into freed memory; the shim now releases it first, README "What we fixed"). Whether
    glibc noticed depended on the heap's layout: fmpy simulate of this FMU aborted (rc -6,
    "corrupted double-linked list") in every run from a folder of 31-34 characters, i.e. from
    pytest's own tmp folders, and never from the others. So the FMU runs once from folders of
    every length from 20 to 60 characters; each run must exit 0."""
    import tempfile
    fmpy_cli = Path(sys.executable).with_name("fmpy")
    failed, lengths = [], []
    with tempfile.TemporaryDirectory() as base:  # short (tmp_path itself is ~60 characters)
        for n in range(20, 61):
            if n - len(base) - 1 < 1:
                continue
            folder = Path(base) / ("d" * (n - len(base) - 1))
            folder.mkdir()
            copy = folder / fmu.name
            copy.write_bytes(fmu.read_bytes())
            lengths.append(len(str(folder)))
            r = subprocess.run([str(fmpy_cli), "simulate", str(copy), "--stop-time", "1", "--output-file",
                                str(tmp_path / "o.csv")], capture_output=True, text=True)
            if r.returncode != 0:
                failed.append((len(str(folder)), r.returncode, r.stderr[-300:]))
    assert set(range(31, 35)) <= set(lengths), lengths
    assert not failed, failed


def test_fifty_consecutive_fmpy_simulate_shell_runs_exit_0(fmu, tmp_path):
    """An earlier build exited with rc 134 ("corrupted double-linked list") at interpreter exit; cause and fix: README."""
    fmpy_cli = Path(sys.executable).with_name("fmpy")
    cmd = [str(fmpy_cli), "simulate", str(fmu), "--stop-time", "1000", "--output-interval", "0.04",
           "--start-values", "theta_start", "1e-5", "phi_start", "1e-4", "--output-file", str(tmp_path / "o.csv")]
    runs = [subprocess.run(cmd, capture_output=True, text=True) for _ in range(50)]
    failed = [(k, r.returncode, r.stderr[-1500:]) for k, r in enumerate(runs) if r.returncode != 0]
    assert not failed, failed
    data = np.genfromtxt(tmp_path / "o.csv", delimiter=",", names=True)
    assert len(data) == 25001 and data["theta"][0] == 1e-5
