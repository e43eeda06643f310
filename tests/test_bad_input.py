"""What users really feed the CLI and the readers: each case a clear one-line error naming the thing,
its value and what is allowed (no traceback, no silent clipping, no NaN), or, where the input is
legitimate, a correct answer."""
import json
import re
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from peterfmu.cli import main
from peterfmu.effects import EffectError, load_effect_file
from peterfmu.exact import Problem, identifiable_inputs
from peterfmu.measurement import DataError, read_measurement
from peterfmu.model import assemble
from peterfmu.parameters import ParameterError
from peterfmu.synth import as_measurement, synthesize


def _one_line_error(capsys, match):
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err, err
    return err


# -- synth ---------------------------------------------------------------------------------
@pytest.mark.parametrize("args, match", [
    (["--duration", "inf"], "duration inf s: allowed a finite positive number"),
    (["--duration", "nan"], "duration nan s: allowed a finite positive number"),
    (["--fs", "-2"], "fs -2.0 Hz: allowed a finite positive number"),
    (["--seed", "-1"], "seed -1: allowed an integer from 0"),
    (["--duration", "1e9"], "is 2e+09 samples: allowed 2 to 2e+07"),
    (["--fs", "1e9"], "samples: allowed 2 to 2e+07"),
    (["--force-asd", "nan", "0", "0", "0", "0", "0"], "force_asd of F_x nan: allowed a finite ASD >= 0"),
    (["--force-asd", "-1", "0", "0", "0", "0", "0"], "force_asd of F_x -1.0: allowed a finite ASD >= 0"),
    (["--sensor-asd", "inf", "1", "1", "1", "1", "1"], "sensor_asd of x inf: allowed a finite ASD >= 0"),
    (["--set", "m=1e-100"], "the model is singular at these values (m = 1e-100"),
    (["--set", "I33=1e-100"], "I33 = 1e-100; mass matrix condition number"),
])
def test_synth_refuses_bad_arguments_by_name_and_writes_nothing(tmp_path, capsys, args, match):
    out = tmp_path / "r.csv"
    assert main(["synth", str(out), "--duration", "60", "--fs", "2", *args]) == 2
    _one_line_error(capsys, match)
    assert not out.exists()


def test_masses_that_make_the_model_singular_are_refused_in_both_models():
    """Values each inside its range (m = 1e-100 kg, a crossbar of 1e-11 kg) whose mass matrix is
    singular to round-off: ParameterError naming the masses and inertias, not NaN equations."""
    with pytest.raises(ParameterError, match=r"singular at these values \(m = 1e-100"):
        assemble("single", {"m": 1e-100})
    with pytest.raises(ParameterError, match=r"singular at these values \(a_m = 1e-11"):
        assemble("double", {"a_m": 1e-11})


# -- readers -------------------------------------------------------------------------------
def _csv(path, rows, header="time,x,y"):
    path.write_text(header + "\n" + "".join(",".join(r) + "\n" for r in rows))
    return path


def _noise(n, rng):
    return [[f"{k * 0.5}", f"{rng.normal() * 1e-9:.6e}", f"{rng.normal() * 1e-9:.6e}"] for k in range(n)]


def _h5(path, **datasets):
    with h5py.File(path, "w") as f:
        for k, v in datasets.items():
            if v is None:
                f.create_group(k)
            else:
                f[k] = v
    return path


@pytest.mark.parametrize("make, match", [
    (lambda p, r: p.with_suffix(".csv").write_bytes(bytes(r.integers(0, 256, 3000, dtype=np.uint8))) and
     p.with_suffix(".csv"), "not a text file (byte 0 is not UTF-8)"),
    (lambda p, r: p.with_suffix(".h5").write_bytes(bytes(r.integers(0, 256, 3000, dtype=np.uint8))) and
     p.with_suffix(".h5"), "not a readable HDF5 measurement"),
    (lambda p, r: _csv(p.with_suffix(".csv"), _noise(60, r)), "the longest stretch without gaps has 60 samples"),
    (lambda p, r: _csv(p.with_suffix(".csv"), [[f"{k}", "nan", "1e-9"] for k in range(300)]),
     "channel x has no finite sample"),
    (lambda p, r: _csv(p.with_suffix(".csv"), [[f"{k}", "inf", f"{k}e-12"] for k in range(300)]),
     "channel x has 300 infinite sample(s), the first at t = 0.0 s"),
    (lambda p, r: _csv(p.with_suffix(".csv"), [[f"{k}", "1e-9" if k != 7 else "-inf", "1e-9"] for k in range(300)]),
     "channel x has 1 infinite sample(s), the first at t = 7.0 s"),
    (lambda p, r: _csv(p.with_suffix(".csv"), [[f"{k}", "0", f"{k}e-12"] for k in range(300)]),
     "channel x is 0.0 throughout: a channel without noise has no likelihood"),
    (lambda p, r: _csv(p.with_suffix(".csv"), _noise(300, r)[:100] + [["50.0", "1e-9"]] + _noise(300, r)[101:]),
     "row 101 has 2 cells under 3 names"),
    (lambda p, r: _h5(p.with_suffix(".h5"), time=np.arange(300.0), x=np.array([b"a"] * 300)),
     "dataset 'x' holds |S1: allowed real numbers"),
    (lambda p, r: _h5(p.with_suffix(".h5"), time=np.arange(300.0), x=np.ones(300) * (1 + 1j)),
     "dataset 'x' holds complex128: allowed real numbers"),
    (lambda p, r: _h5(p.with_suffix(".h5"), time=np.arange(300.0), x=None), "'x' is a group: allowed a dataset"),
    (lambda p, r: _h5(p.with_suffix(".h5"), time=np.arange(300.0), x=1.0), "dataset 'x' has shape (): allowed 1-D"),
    (lambda p, r: _h5(p.with_suffix(".h5"), time=np.arange(300.0), x=r.normal(size=(300, 2)) * 1e-9),
     "dataset 'x' has shape (300, 2): allowed 1-D"),
])
def test_bad_records_are_refused_by_name_from_the_reader_and_the_cli(tmp_path, capsys, make, match):
    path = make(tmp_path / "bad", np.random.default_rng(2))
    with pytest.raises(DataError, match=re.escape(match)):
        read_measurement(path)
    assert main(["compare", str(path)]) == 2
    _one_line_error(capsys, match)


def test_an_empty_cell_is_a_gap_like_a_written_nan_and_the_split_is_said(tmp_path, capsys):
    """pandas reads an empty cell as NaN: it is a gap exactly as a literal NaN, and the CLI says how
    the record was split."""
    rng = np.random.default_rng(3)
    rows = _noise(600, rng)
    a = [r[:] for r in rows]
    b = [r[:] for r in rows]
    a[250][1], b[250][1] = "", "nan"
    ma, mb = read_measurement(_csv(tmp_path / "a.csv", a)), read_measurement(_csv(tmp_path / "b.csv", b))
    assert ma.segments == mb.segments == [(0, 250), (251, 600)] and ma.notes == mb.notes != []
    assert main(["compare", str(tmp_path / "a.csv"), "--json"]) == 0
    assert "note: 1 sample(s) with NaN: the record is split into 2 segment(s)" in capsys.readouterr().err


def test_a_time_column_in_ms_is_noted(tmp_path, capsys):
    """Time written in ms (0, 500, 1000, ...) reads as a record sampled every 500 s: analysed as
    such (the model aliases exactly) and the CLI notes that the time column must be in seconds."""
    rng = np.random.default_rng(4)
    rows = [[f"{k * 500}", f"{rng.normal() * 1e-9:.6e}", f"{rng.normal() * 1e-9:.6e}"] for k in range(300)]
    m = read_measurement(_csv(tmp_path / "ms.csv", rows))
    assert m.fs == pytest.approx(0.002) and any("if its time column is in ms" in n for n in m.notes)
    assert main(["compare", str(tmp_path / "ms.csv"), "--json"]) == 0
    assert "note: time step 500 s" in capsys.readouterr().err


FUZZ = textwrap.dedent("""
    import json, sys, time
    import numpy as np, h5py
    from peterfmu.measurement import DataError, read_measurement
    rng = np.random.default_rng(int(sys.argv[2]))
    base = sys.argv[1]
    t = np.arange(400) / 4.0
    cols = {"time": t, "x": 1e-7 * np.sin(t) + 1e-9 * rng.normal(size=400), "phi": 1e-6 * np.cos(0.1 * t)}
    good_csv = ("time,x,phi\\n" + "".join(f"{a!r},{b!r},{c!r}\\n" for a, b, c in zip(*cols.values()))).encode()
    with h5py.File(base + "good.h5", "w") as f:
        for k, v in cols.items():
            f[k] = v
    good_h5 = open(base + "good.h5", "rb").read()
    out = {"cases": 0, "ok": 0, "refused": 0, "other": [], "slowest": 0.0}
    for case in range(int(sys.argv[3])):
        kind = case % 4
        if kind == 0:      # truncated CSV
            data, suffix = good_csv[:int(rng.integers(0, len(good_csv)))], ".csv"
        elif kind == 1:    # bytes flipped in a CSV
            b = bytearray(good_csv)
            for i in rng.integers(0, len(b), int(rng.integers(1, 30))):
                b[i] = int(rng.integers(0, 256))
            data, suffix = bytes(b), ".csv"
        elif kind == 2:    # HDF5 truncated or flipped
            b = bytearray(good_h5[:int(rng.integers(0, len(good_h5)))] if rng.random() < 0.5 else good_h5)
            for i in rng.integers(0, len(b), int(rng.integers(0, 30))) if len(b) else []:
                b[i] = int(rng.integers(0, 256))
            data, suffix = bytes(b), ".h5"
        else:              # HDF5 with a dataset of another dtype or shape
            dt = ["i1", "u8", "f2", "f4", "c8", "S4", "?", "2d", "scalar", "group", "short"][int(rng.integers(0, 11))]
            name = ["time", "x", "phi"][int(rng.integers(0, 3))]
            with h5py.File(base + "mut.h5", "w") as f:
                for k, v in cols.items():
                    if k != name:
                        f[k] = v
                    elif dt == "2d":
                        f[k] = np.column_stack([v, v])
                    elif dt == "scalar":
                        f[k] = 1.0
                    elif dt == "group":
                        f.create_group(k)
                    elif dt == "short":
                        f[k] = v[:200]
                    elif dt == "S4":
                        f[k] = np.array([b"1.0"] * len(v))
                    else:
                        f[k] = (v * 1e9).astype(dt)
            data, suffix = open(base + "mut.h5", "rb").read(), ".h5"
        path = base + "case" + suffix
        open(path, "wb").write(data)
        t0 = time.perf_counter()
        try:
            m = read_measurement(path)
            assert m.fs > 0 and all(np.all(np.isfinite(v[a:b])) for v in m.channels.values() for a, b in m.segments)
            out["ok"] += 1
        except DataError:
            out["refused"] += 1
        except Exception as err:  # what the test looks for
            out["other"].append(f"case {case} (kind {kind}): {type(err).__name__}: {err}")
        out["slowest"] = max(out["slowest"], time.perf_counter() - t0)
        out["cases"] += 1
    print(json.dumps(out))
""")


def test_fuzzed_csv_and_hdf5_records_give_a_measurement_or_a_named_refusal(tmp_path):
    """400 seeded mutations of a valid CSV and HDF5 record (truncations, byte flips, datasets of other
    dtypes and shapes), read in a child process (a crash in the HDF5 library would show as its exit
    status): every case returns a Measurement whose segments are finite or raises DataError, none
    takes over 2 s, and the whole run over 120 s."""
    script = tmp_path / "fuzz.py"
    script.write_text(FUZZ)
    run = subprocess.run([sys.executable, str(script), str(tmp_path) + "/", "11", "400"], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["cases"] == 400 and out["other"] == [], out["other"][:5]
    assert out["ok"] >= 5 and out["refused"] > 300 and out["slowest"] < 2.0  # most mutations break the contract


# -- effects and --set ---------------------------------------------------------------------
EFFECT_FILES = {
    "syntax.py": ("def broken(:\n", r"effect file .*syntax\.py.*: syntax error at line 1"),
    "imports.py": ("import no_such_module_here\n", r"fails on import: ModuleNotFoundError: No module named"),
    "raises.py": ("from peterfmu.effects import Effect\nclass Boom(Effect):\n    name = 'boom'\n"
                  "    def apply(self, lin, v):\n        raise RuntimeError('kaput')\n",
                  r"effect 'boom' \(raises\.py\): apply raised RuntimeError: kaput"),
    "none.py": ("from peterfmu.effects import Effect\nclass Nothing(Effect):\n    name = 'nothing'\n"
                "    def apply(self, lin, v):\n        lin.K[0, 0] += 1.0\n",
                r"effect 'nothing': apply returned NoneType: allowed the LinearModel"),
    "clash.py": ("from peterfmu.effects import Effect\nfrom peterfmu.parameters import Param\n"
                 "class Clash(Effect):\n    name = 'clash'\n"
                 "    params = (Param('kappa_t', 1.0, 'N m/rad', 0.0, 2.0, 'x'),)\n",
                 r"effect 'clash': parameter 'kappa_t' is a row of the parameter table"),
}


@pytest.mark.parametrize("name", list(EFFECT_FILES))
def test_a_broken_effect_file_is_one_named_error(tmp_path, capsys, name):
    src, match = EFFECT_FILES[name]
    f = tmp_path / name
    f.write_text(src)
    rec = tmp_path / "r.csv"
    assert main(["synth", str(rec), "--duration", "600", "--fs", "2"]) == 0
    capsys.readouterr()
    effect = {"raises.py": ["--effect", "boom"], "none.py": ["--effect", "nothing"]}.get(name, [])
    assert main(["compare", str(rec), "--effect-file", str(f), *effect]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert re.search(match, err), err
    if name in ("syntax.py", "imports.py", "clash.py"):
        with pytest.raises((EffectError, ParameterError), match=match):
            load_effect_file(f)


def test_set_knows_the_effects_parameters_in_compare_fit_and_diagnose(tmp_path, capsys):
    """--set loss_swing=0.01 with --effect damping: compare uses it (its log-likelihood differs from
    the default loss's), fit starts from it, diagnose accepts it for its candidates."""
    rec = tmp_path / "r.csv"
    assert main(["synth", str(rec), "--duration", "1800", "--fs", "2", "--set", "theta_start=1e-5"]) == 0
    capsys.readouterr()
    lls = []
    for extra in ([], ["--set", "loss_swing=0.01"]):
        assert main(["compare", str(rec), "--effect", "damping", "--json", *extra]) == 0
        lls.append(json.loads(capsys.readouterr().out)["loglike"])
    assert lls[1] < lls[0] - 10          # a loss of 0.01 (Q 100) widens the ringing swing: a worse fit
    assert main(["fit", str(rec), "--effect", "damping", "--set", "loss_swing=0.01", "--json"]) == 0
    assert "loss_swing" in json.loads(capsys.readouterr().out)["parameters"]
    assert main(["diagnose", str(rec), "--set", "loss_swing=0.01", "--candidate", "damping", "--json",
                 "--quiet"]) == 0


# -- channel subsets -----------------------------------------------------------------------
def test_a_mode_no_channel_sees_leaves_the_likelihood_finite_and_unchanged():
    """A record of x, y, phi (no z): the bounce is unobservable, its filter covariance would grow
    without bound; the model is reduced to the modes the channels see (kalman.observable_basis),
    so log L is finite and does not depend on kappa_b at all (to 1e-9 relative), and F_z, which only
    drives the bounce, is not among the fitted forcings."""
    syn = synthesize("single", {"theta_start": 1e-5, "phi_start": 1e-4}, (), duration=1800.0, fs=2.0, seed=4)
    pb = Problem(as_measurement(syn, channels=("x", "y", "phi")))
    assert pb.inputs == ("F_x", "F_y", "tau_z")
    assert identifiable_inputs(assemble("single"), channels=("x",)) == ("F_x",)
    levels = pb.noise_start()
    a = pb.evaluate((), {}, levels).value
    b = pb.evaluate((), {"kappa_b": 2 * pb.values(()).values["kappa_b"]}, levels).value
    assert np.isfinite(a) and b == pytest.approx(a, rel=1e-9)
    fit = pb.fit()
    assert fit.converged and np.isfinite(fit.loglike)


# -- build ---------------------------------------------------------------------------------
def test_a_native_build_of_an_effect_without_c_code_is_refused_before_anything_is_built(tmp_path, capsys):
    """``build --native --effect lever_coupling``: the C model implements sensor_crosstalk only; the
    command says so by name and writes no FMU at all (not the pythonfmu ones first)."""
    out = tmp_path / "out"
    assert main(["build", "--out", str(out), "--models", "single", "--effect", "lever_coupling", "--native"]) == 2
    _one_line_error(capsys, "--native: effect 'lever_coupling' has no native implementation: allowed sensor_crosstalk")
    assert not out.exists() or not any(out.rglob("*.fmu"))


def test_a_build_with_an_effect_writes_its_fmus(tmp_path, capsys):
    """``build --effect lever_coupling`` (its parameters in rad/m, a unit built from SI symbols)
    writes the FMU, with no traceback."""
    out = tmp_path / "out"
    assert main(["build", "--out", str(out), "--models", "single", "--effect", "lever_coupling"]) == 0
    assert (out / "SinglePendulum.fmu").is_file() and "Traceback" not in capsys.readouterr().err
