"""The measurement commands from the shell: synth, compare, diagnose, fit."""
import json
import math

import pytest

from peterfmu.cli import main

SYNTH = ["--duration", "3600", "--fs", "2", "--seed", "7", "--set", "theta_start=3e-5", "--set", "eta_start=-2e-5",
         "--set", "phi_start=2e-4", "--set", "theta_dot_start=4e-5"]


@pytest.fixture(scope="module")
def doublet_csv(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "doublet.csv"
    assert main(["synth", str(out), "--effect", "swing_anisotropy", "--set", "aniso_eps=0.05",
                 "--set", f"aniso_alpha={math.radians(-13)}", *SYNTH]) == 0
    return out


def test_synth_writes_the_csv_contract(doublet_csv):
    """Header time + the six observables, 7200 rows (1 h at 2 Hz)."""
    lines = doublet_csv.read_text().splitlines()
    assert lines[0] == "time,x,y,z,theta,eta,phi"
    assert len(lines) == 1 + 7200


def test_synth_writes_the_channels_asked_for_and_refuses_unknown_or_repeated_ones(tmp_path, capsys):
    """--channels x,y,z,eta,phi (PETER without theta) writes those columns in that order; a
    channel unknown or given twice is refused by name and no file is written."""
    out = tmp_path / "r.csv"
    assert main(["synth", str(out), "--duration", "10", "--fs", "2", "--channels", "x,y,z,eta,phi"]) == 0
    assert out.read_text().splitlines()[0] == "time,x,y,z,eta,phi"
    for bad, match in (("x,q", "'q' unknown"), ("x,y,x", "x given twice"), ("theta,", "'' unknown")):
        bad_out = tmp_path / "bad.csv"
        assert main(["synth", str(bad_out), "--duration", "10", "--fs", "2", "--channels", bad]) == 2
        assert match in capsys.readouterr().err and not bad_out.exists()


def test_compare_json_shows_the_ideal_model_missing_the_upper_line(doublet_csv, capsys):
    """compare --json: one object; the ideal model leaves the record's 0.585 Hz line in its
    innovations (unexplained), and its error is far above 1."""
    assert main(["compare", str(doublet_csv), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["error"] > 2.0
    assert {"loglike", "noise", "lines", "whiteness", "unexplained", "by_channel"} <= set(out)
    assert any(abs(u["frequency_hz"] - 0.585) < 0.002 for u in out["unexplained"])


def test_diagnose_json_schema_and_selection(doublet_csv, capsys, tmp_path):
    """diagnose --json prints exactly one JSON object with the documented keys; the hidden effect is
    selected first, with its likelihood ratio, threshold and sigmas, and the report is written."""
    assert main(["diagnose", str(doublet_csv), "--json", "--quiet", "--candidate", "swing_anisotropy",
                 "--candidate", "kappa_t", "--report", str(tmp_path / "rep")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"baseline_error", "candidates", "selected", "unexplained"} <= set(out)
    first = out["selected"][0]
    assert first["name"] == "swing_anisotropy"
    assert {"name", "error", "parameters", "lr", "threshold", "sigmas"} <= set(first)
    assert first["lr"] > first["threshold"]
    assert first["error"] < 0.5 * out["baseline_error"]
    assert (tmp_path / "rep" / "report.md").is_file() and (tmp_path / "rep" / "error.png").is_file()


def test_fit_json_reports_sigmas_correlation_noise_and_whiteness(doublet_csv, capsys):
    """fit --json: the hidden anisotropy with a sigma and a sandwich sigma, a correlation matrix with a
    unit diagonal, the fitted noise levels and each channel's innovation whiteness."""
    assert main(["fit", str(doublet_csv), "--effect", "swing_anisotropy", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    p = out["parameters"]["aniso_eps"]
    assert abs(p["value"] - 0.05) < 5 * p["sigma"] and p["sigma_sandwich"] is not None
    assert out["correlation"]["matrix"][0][0] == 1.0
    assert set(out["whiteness"]) == {"x", "y", "z", "theta", "eta", "phi"}
    assert "sensor_x" in out["noise"]


@pytest.mark.parametrize("argv, match", [
    (["compare", "nope.csv"], r"measurement file 'nope.csv' does not exist"),
    (["compare", "{data}", "--effect", "wobble"], r"effect 'wobble' is unknown: allowed .*swing_anisotropy"),
    (["diagnose", "{data}", "--candidate", "wobble"], r"candidate 'wobble' is unknown for the single model"),
    (["synth", "x.csv", "--effect", "swing_anisotropy", "--set", "aniso_eps=2"],
     r"parameter aniso_eps = 2.0 \[1\] is out of range: allowed \[0, 0.5\]"),
    (["synth", "x.csv", "--fs", "0"], r"fs 0.0 Hz: allowed a finite positive number"),
    (["fit", "{data}"], r"nothing to fit"),
    (["diagnose", "{data}", "--segment", "9000"], r"--segment 9000.0 s: allowed 8 to 3600 s for this record"),
    (["compare", "{data}", "--segment", "-1"], r"--segment -1.0: allowed a length in seconds >= 0"),
    (["compare", "{data}", "--noise", "pink"], r"--noise 'pink': pink unknown; allowed white, red, drift"),
])
def test_bad_input_is_one_line_naming_the_thing(argv, match, doublet_csv, capsys):
    """A user mistake: exit 2 and one line on stderr naming the thing, its value and what is allowed."""
    argv = [a.replace("{data}", str(doublet_csv)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    with pytest.raises(AssertionError):  # no traceback text
        assert "Traceback" in err
    import re
    assert re.search(match, err), err


def test_user_effect_file_goes_through_the_same_api(doublet_csv, capsys):
    """validation/examples/electrostatic_spring.py: loaded by --effect-file, its parameter fitted by
    fit (none is hidden: it is within 3 sigma of 0) and listed. The model nests the anisotropy
    alone (k_es = 0), so its fit ends at least as high (to 1e-2, the optimizer's tolerance is
    1e-4); from a single noise start it ends 1.3e4 lower here, with k_es 8.7 sigma from zero."""
    assert main(["fit", str(doublet_csv), "--json", "--effect-file", "validation/examples/electrostatic_spring.py",
                 "--effect", "electrostatic_spring", "--effect", "swing_anisotropy"]) == 0
    out = json.loads(capsys.readouterr().out)
    k = out["parameters"]["k_es"]
    assert abs(k["value"]) < 3 * k["sigma"]
    assert main(["fit", str(doublet_csv), "--json", "--effect", "swing_anisotropy"]) == 0
    alone = json.loads(capsys.readouterr().out)
    assert out["loglike"] >= alone["loglike"] - 1e-2
