"""What hosts do to the FMUs: rebuild them from their sources (fmpy compile), run model exchange at
their default tolerances, vary the communication step, build them with effects."""
import subprocess
import sys
import time
from pathlib import Path
import zipfile

import fmpy
import numpy as np
import pytest

from peterfmu.model import OUTPUTS, assemble
from peterfmu.native import build_native, build_native3
from peterfmu.statespace import Stepper, zoh

MISALIGNED = {"theta0": 0.036, "eta0": -0.0084}


@pytest.mark.parametrize("amplitude", [1e-6, 1e-3])
@pytest.mark.parametrize("name", ["SinglePendulum", "DoublePendulum"])
def test_model_exchange_at_the_hosts_default_tolerance_matches_the_exact_stepping(native_dir, name, amplitude):
    """fmpy's CVode with no tolerance given (it takes the FMU's DefaultExperiment tolerance, 1e-9,
    and atol = rtol * the states' nominals, 1e-6 rad / 1e-12 m scaled by each coordinate's
    frequency): ME within 1e-4 of each channel's amplitude of the exact ZOH stepping of CS over 20 s,
    at the small and the large end of a real pendulum's amplitudes (nominals of 1 would leave them
    below the absolute tolerance). The bounce (170 cycles) is the hardest: 1e-5 measured."""
    sv = dict(MISALIGNED, theta_start=amplitude, eta_start=-2 * amplitude, phi_start=5 * amplitude,
              delta_start=1e-3 * amplitude)
    path = str(native_dir / f"{name}.fmu")
    cs = fmpy.simulate_fmu(path, fmi_type="CoSimulation", stop_time=20.0, output_interval=0.04, step_size=0.04,
                           start_values=sv, output=list(OUTPUTS))
    me = fmpy.simulate_fmu(path, fmi_type="ModelExchange", solver="CVode", stop_time=20.0, output_interval=0.04,
                           start_values=sv, output=list(OUTPUTS))
    err = {o: np.max(np.abs(me[o] - cs[o])) / np.max(np.abs(cs[o])) for o in OUTPUTS}
    assert max(err.values()) < 1e-4, err


def _same_run(a, b, stop=20.0):
    sv = dict(MISALIGNED, theta_start=1e-5, phi_start=1e-4)
    ra = fmpy.simulate_fmu(str(a), stop_time=stop, step_size=0.04, start_values=sv, output=list(OUTPUTS))
    rb = fmpy.simulate_fmu(str(b), stop_time=stop, step_size=0.04, start_values=sv, output=list(OUTPUTS))
    return max(np.max(np.abs(ra[o] - rb[o])) / np.max(np.abs(rb[o])) for o in OUTPUTS)


def _without_binary(src, dest):
    """A copy of the FMU without its linux64 platform binary: only a build from its sources gives it one."""
    name = f"binaries/linux64/{Path(src).stem}.so"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            if item.filename != name:
                zout.writestr(item, zin.read(item.filename))
    assert name not in zipfile.ZipFile(dest).namelist()
    return name


def _fmpy_compile(path):
    """The shell command a user runs: ``fmpy compile FMU`` (exit 0, no traceback)."""
    run = subprocess.run([str(Path(sys.executable).parent / "fmpy"), "compile", str(path)], capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr[-2000:]


def test_fmpy_compile_rebuilds_the_native_fmu_from_its_listed_sources(native_dir, tmp_path):
    """The native FMI 2.0 FMU lists its SourceFiles: fmpy compile builds the platform binary from
    them, and the rebuilt FMU runs as the original (to 1e-12 of the amplitude: another compiler run)."""
    copy = tmp_path / "SinglePendulum.fmu"
    binary = _without_binary(native_dir / "SinglePendulum.fmu", copy)
    _fmpy_compile(copy)
    assert binary in zipfile.ZipFile(copy).namelist()
    assert _same_run(copy, native_dir / "SinglePendulum.fmu") < 1e-12


def test_fmpy_compile_rebuilds_the_pythonfmu_fmus_shim(fmu_dir, tmp_path):
    """The pythonfmu FMU carries (and lists) the C code of its platform binary, the fmi2Error shim
    in front of pythonfmu's library, with a header of its defines: fmpy compile rebuilds it, the
    rebuilt FMU runs bit for bit as the original and still turns a bad parameter into fmi2Error."""
    from fmpy.fmi1 import FMICallException
    copy = tmp_path / "SinglePendulum.fmu"
    binary = _without_binary(fmu_dir / "SinglePendulum.fmu", copy)
    _fmpy_compile(copy)
    assert binary in zipfile.ZipFile(copy).namelist()
    assert _same_run(copy, fmu_dir / "SinglePendulum.fmu", stop=10.0) == 0.0
    with pytest.raises(FMICallException, match="status 3"):  # 3: fmi2Error (4 would be fmi2Fatal)
        fmpy.simulate_fmu(str(copy), stop_time=1.0, start_values={"m": -1.0})


def test_native_build_with_sensor_crosstalk_and_no_empty_fmu_on_failure(tmp_path):
    """--effect sensor_crosstalk --native builds both FMI versions, its parameters in both
    descriptions; a build that fails (an effect without a native implementation) leaves no FMU."""
    from peterfmu.effects import resolve
    fx = resolve(["sensor_crosstalk"])
    for path in build_native(tmp_path / "n2", effects=fx) + build_native3(tmp_path / "n3", effects=fx):
        md = zipfile.ZipFile(path).read("modelDescription.xml").decode()
        assert 'name="xtalk_rx"' in md, path
    with pytest.raises(ValueError, match="has no native implementation"):
        build_native(tmp_path / "bad", effects=resolve(["damping"]))
    assert not list((tmp_path / "bad").glob("*.fmu"))


def test_a_varying_communication_step_costs_no_exponential_per_step():
    """A host that changes h every step (variable-step masters): past the cache the stepper takes
    Phi and Gamma from A's eigenbasis, equal to the exponential's to 1e-12, at under 0.3 ms a step
    (an exponential per step cost ~2 ms)."""
    A, B, C, _ = assemble("double", MISALIGNED).state_space()
    st = Stepper(A, B, np.full(A.shape[0], 1e-5), C)
    rng = np.random.default_rng(1)
    hs = 0.04 * (1 + 0.1 * rng.random(600))
    t0 = time.perf_counter()
    for h in hs:
        st.step(None, h)
    per_step = (time.perf_counter() - t0) / len(hs)
    assert per_step < 3e-4 and st.expm_count <= 8
    (phi, gamma), _ = st._modal(0.0371)
    p2, g2 = zoh(A, B, 0.0371)
    assert np.max(np.abs(phi - p2)) < 1e-12 * np.max(np.abs(p2))
    assert np.max(np.abs(gamma - g2)) < 1e-12 * np.max(np.abs(g2))


# -- calls the standard forbids: fmi2Error with a message, never fmi2Fatal or a crash -------------
def _description(path):
    from fmpy import read_model_description
    md = read_model_description(str(path))
    return md, {v.name: v.valueReference for v in md.modelVariables}


def test_a_c_host_gets_fmi2error_for_every_forbidden_call_and_the_instance_keeps_working(fmu_dir, tmp_path):
    """A C host (tests/hosts/fmi2_host.c) on the pythonfmu FMU: an unknown value reference (get and
    set), a set on an output, a fixed parameter set after initialization, Integer and String calls
    (the pendulum has none), a garbage serialized state three times in a row and a
    pointer that is no FMU state: each fmi2Error (3) with a log line, then 25 steps and a read are
    fmi2OK and the process exits 0."""
    import sysconfig
    from fmpy import extract
    md, vr = _description(fmu_dir / "SinglePendulum.fmu")
    d = Path(extract(str(fmu_dir / "SinglePendulum.fmu"), unzipdir=str(tmp_path / "fmu")))
    exe = tmp_path / "host"
    headers = Path(fmpy.__file__).parent / "c-code"
    subprocess.run(["gcc", "-O1", "-std=c99", "-D_GNU_SOURCE", f"-I{headers}", "-o", str(exe),
                    str(Path(__file__).parent / "hosts" / "fmi2_host.c"), "-ldl"], check=True)
    libpython = Path(sysconfig.get_config_var("LIBDIR")) / sysconfig.get_config_var("INSTSONAME")
    env = {"LD_PRELOAD": str(libpython), "PYTHONPATH": ":".join(p for p in sys.path if "site-packages" in p),
           "PATH": "/usr/bin:/bin", "PYTHONHOME": sys.base_prefix}
    run = subprocess.run([str(exe), str(d / "binaries" / "linux64" / "SinglePendulum.so"),
                          (d / "resources").as_uri(), md.guid, str(vr["x"]), str(vr["m"])],
                         capture_output=True, text=True, timeout=120, env=env)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    status = dict(line.split()[:2] for line in run.stdout.splitlines() if not line.startswith("log") and " " in line)
    assert status.pop("exit_initialization") == "0" and status.pop("steps") == "0" and status.pop("get_output") == "0"
    assert status and all(v == "3" for v in status.values()), status
    logs = "\n".join(line for line in run.stdout.splitlines() if line.startswith("log"))
    for text in ("value reference 99999 is not a variable", "x is an output", "m is a fixed parameter",
                 "not a serialized state of a peterfmu FMU", "not an FMU state of a peterfmu FMU"):
        assert text in logs, (text, logs)


def _instance(path, name, fmi3=False):
    from fmpy import extract
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave
    md, vr = _description(path)
    d = extract(str(path))
    cls = FMU3Slave if fmi3 else FMU2Slave
    f = cls(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
    if fmi3:
        f.instantiate(loggingOn=True)
    else:
        f.instantiate()
        f.setupExperiment(startTime=0.0)
    return f, vr


def test_a_state_of_another_model_or_with_other_parameters_is_handled_by_the_standard(fmu_dir):
    """fmpy's API on the pythonfmu FMUs: a serialized state of DoublePendulum restored into
    SinglePendulum is fmi2Error; a state of an instance with other parameters (kappa_t) restores
    those parameters and steps with them (both instances then give the same outputs); the outputs
    read in initialization mode are the start state's (not zeros), and a bad parameter there is
    fmi2Error."""
    from fmpy.fmi1 import FMICallException
    a, vr = _instance(fmu_dir / "SinglePendulum.fmu", "a")
    a.setReal([vr["theta_start"]], [1e-5])
    a.enterInitializationMode()
    assert a.getReal([vr["y"]])[0] == pytest.approx(1e-5 * 0.76, rel=1e-6)  # y = l_c theta
    a.setReal([vr["m"]], [-1.0])
    with pytest.raises(FMICallException, match="status 3"):
        a.getReal([vr["y"]])
    a.setReal([vr["m"]], [0.106])
    a.exitInitializationMode()
    for k in range(10):
        a.doStep(0.04 * k, 0.04)
    state = a.getFMUstate()
    b, _ = _instance(fmu_dir / "SinglePendulum.fmu", "b")
    b.setReal([vr["kappa_t"]], [2e-9])
    b.enterInitializationMode()
    b.exitInitializationMode()
    b.setFMUstate(state)
    assert b.getReal([vr["kappa_t"]]) == a.getReal([vr["kappa_t"]])
    for k in range(200):
        a.doStep(0.4 + 0.04 * k, 0.04)
        b.doStep(0.4 + 0.04 * k, 0.04)
    outs = [vr[o] for o in OUTPUTS]
    assert b.getReal(outs) == a.getReal(outs)
    dbl, dvr = _instance(fmu_dir / "DoublePendulum.fmu", "d")
    dbl.enterInitializationMode()
    dbl.exitInitializationMode()
    foreign = dbl.serializeFMUstate(dbl.getFMUstate())
    with pytest.raises(FMICallException, match="status 3"):
        a.deSerializeFMUstate(foreign)
    a.doStep(8.4, 0.04)  # still usable
    for f in (a, b, dbl):
        f.terminate()
        f.freeInstance()


def test_native_fmi3_state_keeps_the_restoring_instances_logger(tmp_path):
    """FMI 3.0 native FMU: a state taken from an instance that is then freed, and a serialized
    state, set into another instance, which then logs a rejected step through its own logger (the
    copied pointer of the freed instance must never be called)."""
    from fmpy.fmi1 import FMICallException
    path = build_native3(tmp_path, models=("single",))[0]
    a, vr = _instance(path, "a", fmi3=True)
    a.enterInitializationMode()
    a.exitInitializationMode()
    for k in range(5):
        a.doStep(0.04 * k, 0.04)
    state = a.getFMUState()
    data = a.serializeFMUState(state)
    a.terminate()
    a.freeInstance()
    b, _ = _instance(path, "b", fmi3=True)
    b.enterInitializationMode()
    b.exitInitializationMode()
    b.setFMUState(state)
    with pytest.raises(FMICallException, match="status 3"):
        b.doStep(0.2, float("nan"))
    b.setFMUState(b.deserializeFMUState(data))
    with pytest.raises(FMICallException, match="status 3"):
        b.doStep(0.2, -1.0)
    b.doStep(0.2, 0.04)
    b.terminate()
    b.freeInstance()


# -- several FMUs in one process ------------------------------------------------------------------
FOREIGN = '''
from pythonfmu import Fmi2Causality, Fmi2Slave, Real


class Foreign(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.out = 0.0
        self.register_variable(Real("out", causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        self.out = current_time + step_size
        return True
'''

SIDE_BY_SIDE = '''
import json, sys
import numpy as np
from fmpy import simulate_fmu
order = sys.argv[1].split(",")
paths = json.loads(sys.argv[2])
out = {}
for key in order:
    start = {} if key in ("foreign", "controller") else {"theta_start": 1e-5, "eta_start": 2e-5}
    if key == "variant":
        start["aniso_eps"] = 0.05  # a variable only this build has
    r = simulate_fmu(paths[key], stop_time=20.0, step_size=0.04, output_interval=0.04, start_values=start)
    out[key] = float(np.sum(np.abs(r[r.dtype.names[1]])) + np.sum(np.abs(r[r.dtype.names[-1]])))
print(json.dumps(out), flush=True)
# the foreign FMU is plain pythonfmu 0.7.0, whose library corrupts the heap at process exit from some
# folders (the bug our shim works around for ours, README "The FMUs"): leave without its exit handlers
import os
os._exit(0)
'''


def test_our_fmus_and_a_foreign_one_run_side_by_side_each_with_its_own_code(fmu_dir, tmp_path):
    """In one process, in three orders: SinglePendulum (pythonfmu), the same built with swing
    anisotropy (eps set to 0.05: other code and variables under the same name), the
    native SinglePendulum, our Controller and a foreign pythonfmu FMU. Each gives the results it
    gives alone (to round-off), the two SinglePendulum builds differ, and nothing fails (the
    Controller after SinglePendulum needs its own copy: "No module named 'peterfmu.companions'"
    otherwise)."""
    from pythonfmu import FmuBuilder
    from peterfmu.build import build_fmus
    script = tmp_path / "Foreign.py"
    script.write_text(FOREIGN)
    foreign = FmuBuilder.build_FMU(script, dest=tmp_path)
    variant = build_fmus(tmp_path / "variant", models=("single",), effects=("swing_anisotropy",),
                         companions=False)[0]
    native = build_native(tmp_path / "native", models=("single",))[0]
    paths = {"ours": str(fmu_dir / "SinglePendulum.fmu"), "variant": str(variant), "native": str(native),
             "controller": str(fmu_dir / "Controller.fmu"), "foreign": str(foreign)}
    (tmp_path / "run.py").write_text(SIDE_BY_SIDE)
    import json
    results = []
    for order in (list(paths), ["foreign", "variant", "controller", "ours", "native"],
                  ["native", "ours", "foreign", "controller", "variant"]):
        run = subprocess.run([sys.executable, str(tmp_path / "run.py"), ",".join(order), json.dumps(paths)],
                             capture_output=True, text=True, timeout=600)
        assert run.returncode == 0, run.stderr[-3000:]
        results.append(json.loads(run.stdout.strip().splitlines()[-1]))
    for key in paths:
        values = [r[key] for r in results]
        assert max(values) - min(values) <= 1e-12 * abs(values[0]), (key, values)
    assert results[0]["ours"] == pytest.approx(results[0]["native"], rel=1e-9)
    assert results[0]["variant"] != pytest.approx(results[0]["ours"], rel=1e-6)


def test_a_host_writing_every_start_value_leaves_l_c_following_l0_plus_l1(fmu_dir, tmp_path):
    """SSP tools and parameter dialogs write every start value. l_c's is 0, which the description
    says means "follows l0 + l1": with every start written and l0 = 0.8 m, the swing arm is
    0.8 + l1 in the pythonfmu, native FMI 2.0 and FMI 3.0 FMUs (y = l_c theta at the start); before,
    a written start value must not freeze l_c (l0 = 0.8 would then be refused naming l_c). A
    positive l_c still sets it."""
    from fmpy import read_model_description
    paths = [fmu_dir / "SinglePendulum.fmu", build_native(tmp_path / "n2", models=("single",))[0],
             build_native3(tmp_path / "n3", models=("single",))[0]]
    for path in paths:
        md = read_model_description(str(path))
        var = {v.name: v for v in md.modelVariables}
        assert float(var["l_c"].start) == 0.0 and "0, its start value: follows l0 + l1" in var["l_c"].description
        l1 = float(var["l1"].start)
        for extra, arm in (({}, 0.8 + l1), ({"l_c": 0.95}, 0.95)):
            r = fmpy.simulate_fmu(str(path), stop_time=0.4, step_size=0.04, apply_default_start_values=True,
                                  start_values={"l0": 0.8, "theta_start": 1e-5, **extra}, output=["y"])
            assert r["y"][0] == pytest.approx(1e-5 * arm, rel=1e-12), (path, extra)


def test_the_native_fmu_refuses_a_fixed_parameter_after_initialization(tmp_path):
    """Native FMI 2.0: setting m after fmi2ExitInitializationMode is fmi2Error naming it; the value
    read back is the one in use; after fmi2Reset it may be set again."""
    from fmpy.fmi1 import FMICallException
    path = build_native(tmp_path, models=("single",))[0]
    f, vr = _instance(path, "n")
    f.enterInitializationMode()
    f.exitInitializationMode()
    with pytest.raises(FMICallException, match="status 3"):
        f.setReal([vr["m"]], [0.2])
    assert f.getReal([vr["m"]]) == [pytest.approx(0.106)]
    f.reset()
    f.setReal([vr["m"]], [0.2])
    assert f.getReal([vr["m"]]) == [0.2]
    f.freeInstance()


@pytest.mark.parametrize("model, values", [("single", {"m": 1e-100}), ("single", {"I33": 1e-100}),
                                           ("double", {"a_m": 1e-11})])
def test_masses_that_make_the_model_singular_are_fmi2error_in_every_fmu(fmu_dir, tmp_path, model, values):
    """Values each inside its range whose mass matrix is singular (condition number above 1e12):
    fmi2Error at initialization naming the masses, in the pythonfmu and the native FMU (not NaN
    outputs with fmi2OK, nor fmi2Fatal "Singular matrix")."""
    from fmu_helpers import refused_at_initialization
    from peterfmu.fmusim import LogCollector
    log = LogCollector.get()  # a logger alive for the process (fmpy keeps the last one in a global)
    name = "SinglePendulum" if model == "single" else "DoublePendulum"
    key, value = next(iter(values.items()))
    for k, path in enumerate((fmu_dir / f"{name}.fmu", build_native(tmp_path, models=(model,))[0])):
        instance = f"singular_{model}_{key}_{k}"
        s = refused_at_initialization(path, instance, key, value, log)
        s.freeInstance()
        text = " ".join(m for i, st, m in log.messages if i == instance and st == 3)
        assert "singular at these values" in text and f"{key} = {value:g}" in text, (path, text)


def test_outputs_read_in_initialization_mode_are_the_start_states_in_every_fmu(fmu_dir, native_dir):
    """FMI: outputs are "calculated" from the start values. Read in initialization mode after
    theta_start = 1e-5 rad and l0 = 0.8 m, y = l_c theta_start with l_c following l0 + l1, in the
    pythonfmu, native FMI 2.0 and FMI 3.0 FMUs (not zeros)."""
    for path, fmi3 in ((fmu_dir / "SinglePendulum.fmu", False), (native_dir / "SinglePendulum.fmu", False),
                       (native_dir / "fmi3" / "SinglePendulum.fmu", True)):
        f, vr = _instance(path, "i", fmi3=fmi3)
        f.enterInitializationMode()
        if fmi3:
            f.setFloat64([vr["theta_start"], vr["l0"]], [1e-5, 0.8])
            y, l1 = f.getFloat64([vr["y"]])[0], f.getFloat64([vr["l1"]])[0]
        else:
            f.setReal([vr["theta_start"], vr["l0"]], [1e-5, 0.8])
            y, l1 = f.getReal([vr["y"]])[0], f.getReal([vr["l1"]])[0]
        assert y == pytest.approx(1e-5 * (0.8 + l1), rel=1e-12), path
        f.exitInitializationMode()
        f.terminate()
        f.freeInstance()
