"""Campaigns on Dask (peterfmu.campaign): the same results on a LocalCluster as serially, no result
lost to a killed worker, bad records in their own rows, a joint fit whose sigma shrinks as
1/sqrt(records), the parametric bootstrap and the detectability map.

Records: synthetic, 10 to 20 min at 2 Hz (the model's own noise; the truths are the values they
were made with)."""
import json
import math
import os
import signal

import numpy as np
import pandas as pd
import pytest
from scipy.stats import binom

from peterfmu import campaign as cp
from peterfmu.cli import main
from peterfmu.effects import resolve
from peterfmu.synth import synthesize

ANISO = {"aniso_eps": 0.01, "aniso_alpha": -0.2, "eta_start": 2e-5}
"""A hidden swing anisotropy (the bench's kind, smaller) and a swing ringing from its start."""


def _write(path, duration=600.0, seed=1, effects=(), overrides=None):
    synthesize("single", overrides or {}, resolve(effects), duration=duration, fs=2.0, seed=seed).to_hdf5(path)
    return str(path)


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    """Three good records (two null, one with the anisotropy), one that is not a record, one too short."""
    d = tmp_path_factory.mktemp("records")
    paths = [_write(d / "a_null1.h5", seed=1), _write(d / "b_aniso.h5", seed=2, effects=("swing_anisotropy",),
                                                      overrides=ANISO),
             _write(d / "c_null2.h5", seed=3)]
    (d / "d_broken.h5").write_text("this is not HDF5")
    _write(d / "e_short.h5", duration=40.0, seed=4)  # 80 samples: fewer than a record needs
    return d, paths


def _rows(res):
    return [{k: v for k, v in r.items() if k != "seconds"} for r in res.rows]


@pytest.fixture(scope="module")
def serial_campaign(records, tmp_path_factory):
    d, _ = records
    return cp.diagnose_campaign([str(d / "*.h5")], tmp_path_factory.mktemp("serial"), quiet=True)


def test_a_campaign_on_a_two_worker_local_cluster_gives_the_serial_results_to_the_last_digit(
        records, serial_campaign, tmp_path):
    """Every task does the same arithmetic on one core wherever it runs: rows equal exactly."""
    d, _ = records
    with cp.engine(workers=2) as run:
        par = cp.diagnose_campaign([str(d / "*.h5")], tmp_path, run=run, quiet=True)
    assert _rows(par) == _rows(serial_campaign)
    table = pd.read_parquet(tmp_path / "campaign.parquet")
    assert list(table["record"]) == [r["record"] for r in par.rows]
    assert (tmp_path / "selection.png").is_file() and (tmp_path / "parameters.png").is_file()


def test_bad_records_are_reported_in_their_rows_and_the_others_complete(serial_campaign):
    rows = {os.path.basename(r["record"]): r for r in serial_campaign.rows}
    assert rows["d_broken.h5"]["status"] == "failed"
    assert "d_broken.h5" in rows["d_broken.h5"]["message"] and "\n" not in rows["d_broken.h5"]["message"]
    assert rows["e_short.h5"]["status"] == "failed" and "80" in rows["e_short.h5"]["message"]
    for name in ("a_null1.h5", "b_aniso.h5", "c_null2.h5"):
        assert rows[name]["status"] == "ok"
    # the hidden anisotropy is found, within 3 sigma of its truth; the null records select nothing
    assert rows["b_aniso.h5"]["selected"].split(",")[0] == "swing_anisotropy"
    assert abs(rows["b_aniso.h5"]["aniso_eps"] - ANISO["aniso_eps"]) < 3 * rows["b_aniso.h5"]["aniso_eps_sigma"]
    assert rows["a_null1.h5"]["selected"] == "" and rows["c_null2.h5"]["selected"] == ""


def test_a_worker_killed_mid_campaign_loses_no_finished_result(records, serial_campaign, tmp_path):
    """One of the two workers is SIGKILLed while it runs a record: Dask runs that record again
    elsewhere; every finished result was written as it came and the campaign completes."""
    d, paths = records
    killed = []
    with cp.engine(workers=2) as run:
        client = run.client

        class Killing:
            def run(self, fn, items):
                for i, res in run.run(fn, items):
                    if not killed:
                        busy = [a for a, keys in client.processing().items() if keys]
                        pids = client.run(os.getpid)
                        if busy:
                            os.kill(pids[busy[0]], signal.SIGKILL)
                            killed.append(busy[0])
                    yield i, res

        got = cp.diagnose_campaign([str(d / "*.h5")], tmp_path, run=Killing(), quiet=True)
    assert killed, "no worker was busy when the first result came"
    assert _rows(got) == _rows(serial_campaign)
    assert len(list((tmp_path / "records").glob("*.json"))) == len(got.rows)


def test_resume_skips_the_records_already_done(records, tmp_path):
    d, paths = records
    first = cp.diagnose_campaign(paths[:2], tmp_path, quiet=True)
    again = cp.diagnose_campaign(paths, tmp_path, resume=True, quiet=True)
    assert again.resumed == 2
    assert _rows(again)[:2] == _rows(first)
    assert again.rows[2]["status"] == "ok"


def test_the_joint_sigma_of_a_shared_parameter_shrinks_as_one_over_sqrt_records(tmp_path):
    """Four equal records (20 min at 2 Hz, the same anisotropy, seeds 1-4): the joint sigma equals
    (sum sigma_r^-2)^-1/2 of the records' own within 10 % (the information is summed, noise
    projected out per record), so about half the single records' (within 15 %); the joint
    estimate within 3 sigma of the truth."""
    paths = [_write(tmp_path / f"r{s}.h5", 1200.0, s, ("swing_anisotropy",), ANISO) for s in range(1, 5)]
    jf = cp.joint_fit(paths, ("aniso_eps", "aniso_alpha"), quiet=True)
    for n in ("aniso_eps", "aniso_alpha"):
        own = np.array([r[f"{n}_sigma"] for r in jf.records])
        assert jf.sigmas[n] == pytest.approx(np.sum(own ** -2.0) ** -0.5, rel=0.10)
        assert jf.sigmas[n] == pytest.approx(np.mean(own) / 2.0, rel=0.15)
        assert abs(jf.values[n] - ANISO[n]) < 3 * jf.sigmas[n]
    assert np.allclose(np.diag(jf.correlation), 1.0) and np.all(np.abs(jf.correlation) <= 1.0)
    assert jf.p_consistency > 1e-3  # equal records agree


def test_calibrate_a_null_record_measures_the_rules_false_positive_rate(records):
    """Under the record's fitted null model: every candidate's bootstrap LRs, the rule's
    false-positive rate with its binomial error, and a p-value for the step that stopped the
    diagnosis. Four bootstrap records here (CI); the fraction they select is compatible with the
    stated 1 % (binomial tail above 1e-3)."""
    _, paths = records
    cal = cp.calibrate(paths[0], n=4, quiet=True)
    assert cal.stated_rate == 0.01 and cal.binomial_sigma == pytest.approx(math.sqrt(0.01 * 0.99 / 4))
    hits = round(cal.false_positive_rate * 4)
    assert binom.sf(hits - 1, 4, 0.01) > 1e-3
    assert len(cal.steps) == 1 and not cal.steps[0]["selected"]
    assert 0 < cal.steps[0]["p_value"] <= 1
    assert set(cal.null) >= {"swing_anisotropy", "damping", "kappa_t"}
    assert all(len(v["lrs"]) == 4 for v in cal.null.values())


def test_calibrate_with_drifts_bootstraps_records_that_drift_as_the_fitted_model(tmp_path, monkeypatch):
    """A record with drifts (10 min at 2 Hz, random-walk rates of 1e-10 m/s/sqrt(Hz) and 1e-9
    rad/s/sqrt(Hz), as peterfmu.kalman's drift states define them), calibrated with ``--noise
    drift``: each step's model carries its fitted drift levels (every channel's positive), the
    bootstrap records are synthesized with them and diagnosed with the same noise model, and none
    fails."""
    path = tmp_path / "drift.h5"
    synthesize("single", {}, duration=600.0, fs=2.0, seed=5,
               drift_asd=(1e-10,) * 3 + (1e-9,) * 3).to_hdf5(path)
    opts = cp.Options(noise="drift", max_steps=1)
    start = cp.calibrate_start(str(path), opts)
    assert "failed" not in start
    assert all(v > 0 for v in start["models"][0]["drift_asd"]) and start["models"][0]["red_hz"] == []
    import peterfmu.synth as synth
    made, real = [], synth.synthesize
    monkeypatch.setattr(synth, "synthesize", lambda *a, **kw: made.append(kw) or real(*a, **kw))
    cal = cp.calibrate(str(path), n=2, opts=opts, quiet=True)  # (serial: in this process)
    assert not cal.failed
    assert all(len(v["lrs"]) == 2 for v in cal.null.values())
    assert len(made) == 2 and all(kw["drift_asd"] == start["models"][0]["drift_asd"] for kw in made)


def test_detectability_of_the_anisotropy_rises_with_its_size(tmp_path):
    """Two seeds, 10 min at 2 Hz: eps = 1e-3 is found every time, with a sigma far below it; 1e-8
    never (its fit ends at the bound eps = 0 or near it)."""
    rows = cp.detectability("swing_anisotropy", [1e-8, 1e-3], [600.0], [2.0], seeds=2,
                            opts=cp.Options(overrides=(("eta_start", 2e-5),)), quiet=True)
    p = {r["size"]: r["detection_probability"] for r in rows}
    assert p == {1e-8: 0.0, 1e-3: 1.0}
    big = next(r for r in rows if r["size"] == 1e-3)
    assert big["no_sigma"] == 0 and 0 < big["sigma_median"] < 1e-4
    assert abs(big["rms_error"]) < 3 * big["sigma_median"]
    assert cp.plot_detectability(rows, tmp_path).is_file()


@pytest.mark.parametrize("argv, match", [
    (["campaign", "diagnose", "/nonexistent/*.h5", "--out", "{tmp}", "--serial"], "no file matches '/nonexistent/"),
    (["campaign", "fit", "--joint", "{rec}", "--shared", "bogus", "--out", "{tmp}", "--serial"],
     "--shared bogus: not a parameter"),
    (["campaign", "diagnose", "{rec}", "--out", "{tmp}", "--workers", "0"], "--workers 0: allowed 1 or more"),
    (["campaign", "calibrate", "{rec}", "-n", "0", "--out", "{tmp}", "--serial"], "-n 0: allowed"),
    (["campaign", "detectability", "--effect", "swing_anisotropy", "--sizes", "a,b", "--durations", "600",
      "--out", "{tmp}", "--serial"], "--sizes 'a,b': allowed a comma-separated list of numbers"),
    (["campaign", "detectability", "--effect", "swing_anisotropy", "--sizes", "1e-3", "--durations", "-5",
      "--out", "{tmp}", "--serial"], "--durations -5.0: allowed positive numbers"),
])
def test_campaign_bad_input_is_one_line_naming_it(argv, match, records, tmp_path, capsys):
    rec = records[1][0]
    code = main([a.format(tmp=tmp_path, rec=rec) for a in argv])
    err = capsys.readouterr().err
    assert code == 2
    assert match in err and "Traceback" not in err


def test_campaign_diagnose_cli_writes_the_table_and_prints_each_record(records, tmp_path, capsys):
    _, paths = records
    assert main(["campaign", "diagnose", paths[0], "--out", str(tmp_path), "--serial", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert os.path.basename(paths[0]) in out and "campaign.parquet" in out
    saved = json.loads(next((tmp_path / "records").glob("*.json")).read_text())
    assert saved["row"]["status"] == "ok" and saved["diagnosis"]["baseline_error"] > 0




_SHADOWED = """
import sys
from peterfmu import campaign as cp
sys.path.insert(0, sys.argv[1])  # (the real package is imported: only spawned workers see the copy)
if __name__ == "__main__":
    with cp.engine(workers=1) as run:
        res = cp.diagnose_campaign([sys.argv[2]], sys.argv[3], run=run, quiet=True)
    print(res.rows[0]["status"])
"""


def test_workers_import_the_package_even_where_a_bundled_copy_comes_first_on_sys_path(records, tmp_path):
    """fmpy running a pythonfmu FMU in this interpreter puts the FMU's copy of the model (no tools in
    it) on sys.path, and spawned workers take the driver's sys.path: here a stand-in copy first on
    it (the bench runs the FMUs before its campaign). In a child process with a time limit: workers
    that cannot start make LocalCluster retry them."""
    import subprocess
    import sys
    fake = tmp_path / "bundled"
    (fake / "peterfmu").mkdir(parents=True)
    (fake / "peterfmu" / "__init__.py").write_text("")
    _, paths = records
    try:
        got = subprocess.run([sys.executable, "-c", _SHADOWED, str(fake), paths[0], str(tmp_path / "out")],
                             capture_output=True, text=True, timeout=180)
    except subprocess.TimeoutExpired:
        pytest.fail("the campaign did not finish in 180 s: its workers could not start")
    assert got.stdout.strip().splitlines()[-1:] == ["ok"], got.stderr[-2000:]


def test_a_campaign_on_records_of_an_independent_truth_model_finds_and_joins_their_anisotropy(tmp_path):
    """Three records of the hand-written truth (tests/truth.py, apart from peterfmu's model: forces
    at the cube centre, a ringing start, a random-walk drift in every channel, gaps; 20 min at 2 Hz,
    seeds 7-9, anisotropy 0.015 along 0.4 rad), drifts modelled: every record names
    swing_anisotropy first with eps within 3 sigma of the truth; the joint fit's eps and alpha are
    within 3 sigma of it, its sigmas (sum sigma_r^-2)^-1/2 of the records' own within 10 %, and
    the records agree (consistency p above 1e-3)."""
    from truth import truth_record, write_hdf5
    paths = [write_hdf5(truth_record(duration=1200.0, seed=s, red=False), tmp_path / f"t{s}.h5") for s in (7, 8, 9)]
    opts = cp.Options(noise="drift", candidates=("swing_anisotropy", "sensor_crosstalk", "kappa_t", "damping"))
    res = cp.diagnose_campaign(paths, tmp_path / "diag", opts, quiet=True)
    for r in res.rows:
        assert r["status"] == "ok", r
        assert r["selected"].split(",")[0] == "swing_anisotropy", r
        assert abs(r["aniso_eps"] - 0.015) < 3 * r["aniso_eps_sigma"], r
    jf = cp.joint_fit(paths, ("aniso_eps", "aniso_alpha"), opts, quiet=True)
    assert [r["status"] for r in jf.records] == ["ok"] * 3, jf.records
    for n, truth in (("aniso_eps", 0.015), ("aniso_alpha", 0.4)):
        own = np.array([r[f"{n}_sigma"] for r in jf.records])
        assert jf.sigmas[n] == pytest.approx(np.sum(own ** -2.0) ** -0.5, rel=0.10)
        assert abs(jf.values[n] - truth) < 3 * jf.sigmas[n]
    assert jf.p_consistency > 1e-3
