"""peterfmu bench: it reports ratios to same-run floors; it never fails on timing."""
import json

from peterfmu.cli import main


def test_unknown_bench_section_is_refused_by_name(capsys):
    """A user mistake: exit 2 and one line naming the section and the allowed ones."""
    assert main(["bench", "--only", "warp"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--only 'warp': allowed step_cost, large_steps, likelihood, diagnosis, campaign, loading" in err


def test_quick_loading_section_reports_every_reader_as_one_json_object(capsys, tmp_path):
    """--json prints exactly one object with the machine and, per reader, a positive time (a 2 h,
    25 Hz record in --quick); --out writes the same object to a file."""
    assert main(["bench", "--quick", "--only", "loading", "--json", "--out", str(tmp_path / "b.json")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert json.loads((tmp_path / "b.json").read_text())["loading"]["seconds"].keys() == out["loading"]["seconds"].keys()
    assert out["quick"] is True and out["machine"]["cores"] >= 1
    secs = out["loading"]["seconds"]
    assert {"peterfmu read_csv", "numpy.loadtxt", "peterfmu read_hdf5"} <= set(secs)
    assert all(v > 0 for v in secs.values())
    assert out["loading"]["samples_per_channel"] == 7200 * 25
