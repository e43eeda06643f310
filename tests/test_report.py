"""The reports (peterfmu.report, peterfmu.document): one description rendered as Markdown and as a
self-contained HTML page, the page checked in a real browser (headless Chromium through Playwright).

The browser tests need Debian's ``chromium`` (``.ci/run`` installs it and sets
PETERFMU_REQUIRE_BROWSER=1, which turns a missing browser into a failure instead of a skip)."""
import html
import json
import math
import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import solve_discrete_lyapunov

from peterfmu import kalman
from peterfmu.cli import main
from peterfmu.diagnose import diagnose
from peterfmu.document import Document, Figure, Heatmap, Panel, Table, Trace, _cell
from peterfmu.effects import resolve
from peterfmu.exact import ExactFit, Problem
from peterfmu.parameters import ParameterError
from peterfmu.report import (KEEP_BINS, _check_folder, compare_document, diagnosis_document, display_grid,
                             envelope, innovations_figure, spectra_figure)
from peterfmu.residuals import compare_fit
from peterfmu.synth import as_measurement, synthesize

ROOT = Path(__file__).resolve().parents[1]
SCREENSHOT = ROOT / "docs" / "img" / "diagnose-report.png"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def test_model_spectrum_is_the_fourier_sum_of_the_autocovariance():
    """kalman.spectrum of a stable sampled model equals (2 / fs) sum_k Gamma_k exp(-i w k), with
    Gamma_0 = C P C' + R, Gamma_k = C A^k P C' (P the stationary covariance, A P A' + Q = P):
    Wiener-Khinchin, independent of the resolvent formula it is computed with. Tolerance 1e-9
    relative (the sum is truncated where |A^k| < 1e-16)."""
    rng = np.random.default_rng(3)
    n, p, fs = 5, 2, 4.0
    V = rng.normal(size=(n, n))
    A = V @ np.diag([0.9, -0.5, 0.7, 0.3, 0.85]) @ np.linalg.inv(V)
    L = rng.normal(size=(n, n))
    Q = L @ L.T
    C = rng.normal(size=(p, n))
    R = np.array([0.3, 0.7])
    sys = kalman.Discrete(A, Q, C, R, np.zeros((n, 0)), np.zeros((p, 0)), 0, np.zeros((n, n)), ("x", "y"))
    P = solve_discrete_lyapunov(A, Q)
    f = np.array([0.01, 0.3, 1.1, 1.9])
    w = 2 * np.pi * f / fs
    S = np.array([np.diag(C @ P @ C.T) + R] * len(f), complex)
    Ak = np.eye(n)
    for k in range(1, 600):
        Ak = Ak @ A
        G = np.diag(C @ Ak @ P @ C.T)
        S += 2 * np.real(np.exp(-1j * np.outer(w, [k])) * G[None, :])  # Gamma_-k = Gamma_k' (diagonal: equal)
    assert kalman.spectrum(sys, f, fs) == pytest.approx(2.0 * S.real / fs, rel=1e-9)


def test_display_keeps_every_bin_at_the_lines_and_each_cells_extremes_elsewhere():
    """display_grid: every bin within KEEP_BINS bins of a kept frequency is a cell of its own; away
    from it cells are 1/500 decade; envelope keeps each cell's lowest and highest bin, so a narrow
    spike between the lines survives the decimation."""
    df = 1e-4
    f = np.arange(2, 200_000) * df
    starts = display_grid(f, [0.57], [0.0], df)
    near = np.flatnonzero(np.abs(f - 0.57) <= KEEP_BINS * df)
    assert set(near) <= set(starts) and all(np.diff(starts)[np.searchsorted(starts, near[:-1])] == 1)
    assert len(starts) < 3500                      # 5 decades at 500 per decade and the kept bins
    y = np.ones_like(f)
    y[150_001] = 1e3                               # a spike far from the kept lines
    kept = envelope(y, starts)
    assert 150_001 in kept and np.all(np.diff(kept) > 0)


@pytest.fixture(scope="module")
def diagnosed():
    """A 2 h record at 2 Hz of the anisotropic pendulum (eps 0.02), diagnosed among two candidates."""
    m = as_measurement(synthesize("single", {"theta_start": 1e-5, "eta_start": -5e-6, "phi_start": 1e-4,
                                             "aniso_eps": 0.02, "aniso_alpha": -0.2},
                                  resolve(["swing_anisotropy"]), duration=7200.0, fs=2.0, seed=5))
    return diagnose(m, names=["swing_anisotropy", "damping"])


def test_markdown_and_html_are_renderings_of_one_description(diagnosed, tmp_path):
    """Every table of the description is in report.md and in index.html, row by row with the same
    cells; every figure is a PNG of the Markdown and a plot of the page; the correlation is a table
    of the Markdown and a heat map of the page; and the page needs no network: nothing loaded from
    outside, no address in the page's own content."""
    d = diagnosis_document(diagnosed)
    path = d.write(tmp_path)
    md, page = path.read_text(), (tmp_path / "index.html").read_text()
    html_rows = [re.sub(r"<[^>]+>", "|", r) for r in re.findall(r"<tr>(.*?)</tr>", page)]
    md_rows = [ln for ln in md.splitlines() if ln.startswith("| ")]
    tables = [b for b in d.blocks if isinstance(b, Table)]
    assert sum(len(t.rows) for t in tables) > 10
    for t in tables:
        for row in t.rows:
            cells = [_cell(c, t.fmt) for c in row]
            assert any(all(c.replace("|", "\\|") in r for c in cells) for r in md_rows), cells
            assert any(all(re.sub(r"`([^`]+)`|\*\*", r"\1", html.escape(c)) in r for c in cells)
                       for r in html_rows), cells
    for fig in [b for b in d.blocks if isinstance(b, Figure)]:
        assert (tmp_path / f"{fig.key}.png").stat().st_size > 5000 and f"({fig.key}.png)" in md
        assert f'id="{fig.key}-0"' in page
    heat = next(b for b in d.blocks if isinstance(b, Heatmap))
    assert "| aniso_eps | 1.000 |" in md and f'"labels":{json.dumps(heat.labels)}' in page
    assert not re.search(r"<(script|link|img)[^>]+(src|href)=", page)  # nothing loaded: Plotly.js is inlined
    assert "http" not in page[page.index("</head>"):]


def test_the_pages_figure_data_is_the_description_even_with_a_closing_script_tag_in_a_name(tmp_path):
    """The page's JSON data block holds every trace of the description (names exact, values to
    DIGITS significant digits, relative 1e-3), and a name holding '</script>' cannot end the block."""
    name = "model: </script><b>+ x"
    y = np.array([1.0, 2.5e-13, np.nan, 3.14159e7])
    fig = Figure("f", "t", [Panel("p", [Trace(name, np.arange(4.0), y), Trace("record", ("g", np.arange(4)), y)])],
                 grids={"g": (np.float64(0.5), np.float64(0.25))})
    Document("d", [fig]).write(tmp_path)
    page = (tmp_path / "index.html").read_text()
    block = re.search(r'<script type="application/json" id="peterfmu-figures">(.*?)</script>', page, re.S).group(1)
    data = json.loads(block)
    traces = data[0]["panels"][0]["traces"]
    assert [t["name"] for t in traces] == [name, "record"] and data[0]["xs"] == {"g": [0.5, 0.25]}
    got = np.array([np.nan if v is None else v for v in traces[0]["y"]])
    np.testing.assert_allclose(got, y, rtol=1e-3)
    assert traces[1]["x"] == {"grid": "g", "k": [0, 1, 2, 3]}


def test_report_folder_that_is_a_file_is_refused_before_any_work(tmp_path, capsys):
    """--report naming a file: a one-line error naming it, exit 2, before the record is read."""
    f = tmp_path / "afile"
    f.write_text("x")
    with pytest.raises(ParameterError, match="--report .*afile.* is a file: allowed a folder"):
        _check_folder(f)
    assert main(["compare", str(tmp_path / "missing.csv"), "--report", str(f)]) == 2
    err = capsys.readouterr().err
    assert "is a file" in err and "Traceback" not in err


# -- in the browser ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None:
        if os.environ.get("PETERFMU_REQUIRE_BROWSER"):
            pytest.fail("PETERFMU_REQUIRE_BROWSER is set and no chromium is installed (apt-get install chromium)")
        pytest.skip("no chromium: apt-get install chromium (CI installs it)")
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield b
        b.close()


def _open(browser, path, width=1300, height=2400):
    page = browser.new_page(viewport={"width": width, "height": height})
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    t0 = time.perf_counter()
    page.goto(path.resolve().as_uri())
    page.wait_for_function("window.peterfmuReady === true", timeout=30_000)
    return page, errors, time.perf_counter() - t0


DRAWN = """id => { const gd = document.getElementById(id);
  return {traces: gd.data.map(t => [t.name, t.x.length, t.y.length, t.visible]),
          drawn: gd.querySelectorAll('.scatterlayer .trace').length}; }"""


def test_the_diagnosis_page_renders_every_trace_and_a_step_toggle_redraws(diagnosed, browser, tmp_path):
    """In headless Chromium: no console error; every plot holds the traces of the report's
    description with their numbers of points (and the record-line markers); unticking the selected
    step hides its curve in every spectrum panel (one trace fewer drawn) and ticking it brings it
    back; a click on a sortable header sorts the candidates by it. The screenshot is the README's."""
    doc = diagnosis_document(diagnosed)
    doc.write(tmp_path)
    page, errors, _ = _open(browser, tmp_path / "index.html")
    assert errors == []
    figures = [b for b in doc.blocks if isinstance(b, Figure)]
    assert {f.key for f in figures} == {"error", "spectra", "innovations"}
    for fig in figures:
        for i, panel in enumerate(fig.panels):
            got = page.evaluate(DRAWN, f"{fig.key}-{i}")
            want = [(t.name, len(t.x[1]) if isinstance(t.x, tuple) else len(t.x), len(t.y)) for t in panel.traces]
            assert [tuple(t[:3]) for t in got["traces"][:len(want)]] == want
            if panel.marks:
                assert got["traces"][-1][:2] == ["record lines", len(panel.marks)]
            shown = sum(1 for t in got["traces"] if t[3] in (True, None))  # None: never restyled, drawn
            assert got["drawn"] == shown
    step = "+ swing_anisotropy"
    before = page.evaluate(DRAWN, "spectra-0")
    page.uncheck(f'.step-toggle[data-group="{step}"]')
    after = page.evaluate(DRAWN, "spectra-0")
    assert after["drawn"] == before["drawn"] - 1
    assert [t[3] for t in after["traces"] if t[0] == f"model: {step}"] == [False]
    page.check(f'.step-toggle[data-group="{step}"]')
    assert page.evaluate(DRAWN, "spectra-0")["drawn"] == before["drawn"]
    page.click("table.sortable th:text-is('LR')")  # the candidates' LR column
    lr = page.evaluate("""() => Array.from(document.querySelectorAll('table.sortable')).find(
        t => t.tHead.textContent.includes('candidate')).tBodies[0].rows[0].cells[0].textContent""")
    assert lr == min(diagnosed.candidates, key=lambda c: c.lr).name
    assert errors == []
    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOT))
    assert SCREENSHOT.stat().st_size > 50_000


def test_a_day_at_25_hz_report_is_under_10_mb_and_opens_within_3_s(browser, tmp_path):
    """1 day at 25 Hz (2.16 million samples per channel): the compare page, and the spectra of five
    models (a diagnosis of four steps), each under 10 MB and drawn in under 3 s in Chromium; the
    record's spectrum is decimated to at most 7000 points per channel, never at its lines."""
    m = as_measurement(synthesize("single", {"theta_start": 1e-5, "phi_start": 1e-4}, (), duration=86400.0,
                                  fs=25.0, seed=3))
    pb = Problem(m)
    levels = pb.noise_start()
    fit = ExactFit((), pb.values(()).values, (), levels, pb.evaluate((), {}, levels).value, 0)
    cmp = compare_fit(pb, fit)
    labels = ["baseline", "+ a", "+ b", "+ c", "+ d"]
    five = compare_document(pb, cmp)
    five.blocks = [spectra_figure(pb, [cmp] * 5, labels), innovations_figure(pb, [cmp] * 5, labels)]
    for name, doc in (("compare", compare_document(pb, cmp)), ("five", five)):
        doc.write(tmp_path / name)
        page = tmp_path / name / "index.html"
        assert page.stat().st_size < 10e6, name
        runs = [_open(browser, page) for _ in range(2)]   # the faster of two: the page's cost, not the machine's load
        seconds = min(r[2] for r in runs)
        assert runs[0][1] == [] and seconds < 3.0, (name, seconds)
    rec = spectra_figure(pb, [cmp], ["model"]).panels[0].traces[0]
    assert len(rec.y) < 7000
    k = set(rec.x[1].tolist())
    for ln in pb.lines:                             # every bin of the line's band is drawn
        b = int(round(ln.frequency_hz / pb.spectra.df))
        assert set(range(b - KEEP_BINS + 1, b + KEEP_BINS)) <= k


def test_fit_report_has_parameters_sigmas_and_a_correlation_heat_map(tmp_path):
    """peterfmu fit --report: the parameter table (estimate, sigma, sandwich sigma) and the
    correlation heat map with a unit diagonal, in both renderings."""
    rec = tmp_path / "r.csv"
    assert main(["synth", str(rec), "--duration", "3600", "--fs", "2", "--effect", "swing_anisotropy",
                 "--set", "aniso_eps=0.03", "--set", f"aniso_alpha={math.radians(-13)}", "--set",
                 "theta_start=1e-5", "--set", "phi_start=1e-4"]) == 0
    assert main(["fit", str(rec), "--effect", "swing_anisotropy", "--report", str(tmp_path / "rep"), "--json"]) == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    page = (tmp_path / "rep" / "index.html").read_text()
    assert "| aniso_eps |" in md and "sandwich sigma" in md and "Correlation of the fitted parameters" in md
    heat = json.loads(re.search(r'\{"kind":"heatmap".*?\]\]\}', page).group(0))
    assert heat["labels"] == ["aniso_eps", "aniso_alpha"] and heat["z"][0][0] == heat["z"][1][1] == 1
