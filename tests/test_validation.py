"""The validation suite's quick run: every case runs through fmpy and passes its tolerance."""
from peterfmu.validate import run_validation

CASES = ("SinglePendulum ideal", "Paper's bounce slip", "Misalignment sweep, eq. (1)", "Misalignment sweep, consistent",
         "Nonlinear rigid body", "Paper's 1-DoF numbers", "DoublePendulum", "Step-size independence",
         "Input response", "Long run")


def test_quick_validation_passes_every_case_and_writes_the_report(fmu_dir, tmp_path):
    rep = run_validation(fmu_dir, tmp_path, quick=True, build=False)
    failed = [(r.case, r.quantity, r.expected, r.measured) for r in rep.failures]
    assert failed == []
    for case in CASES:                                     # no case skipped
        assert any(r.case.startswith(case) for r in rep.rows), case
    text = (tmp_path / "report.md").read_text()
    for png in ("sweep.png", "fig1.png", "fig4.png"):
        assert (tmp_path / png).stat().st_size > 10_000 and png in text
    assert "Which model to trust" in text
    page = (tmp_path / "index.html").read_text()           # the same report as one page, figures embedded
    body = page[page.index("</head>"):]                       # (Plotly.js itself holds such strings)
    assert body.count("data:image/png;base64,") == text.count("\n![") == 3 and "Which model to trust" in body


def test_a_wrong_expectation_fails_its_row():
    """The report's pass column is a real test: a row off by more than its tolerance fails."""
    from peterfmu.validate import Row
    assert not Row("c", "q", 1.0, 1.0 + 2e-8, 1e-8).passed
    assert Row("c", "q", 1.0, 1.0 + 5e-9, 1e-8).passed
    assert not Row("c", "q", 100.0, 99.0, 0.0, at_least=True).passed
