"""The reports of ``compare``, ``diagnose`` and ``fit`` (``--report DIR``).

Each report is one :class:`peterfmu.document.Document`, written as ``report.md`` (with PNGs) and as
the interactive ``index.html``. Its spectra are shown on a display grid: every bin within a band
about each record line and each model mode (:data:`KEEP_BINS` bins or :data:`KEEP_FWHM` line
widths either side, whichever is wider), elsewhere the power averaged over cells of
1/:data:`PER_DECADE` of a decade, each drawn as its lowest and highest bin (a plot of the page is
about 1100 pixels wide: over five decades a cell is about one pixel column).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import kalman
from .document import Code, Document, Figure, Heading, Heatmap, Panel, Table, Text, Toggles, Trace, _md_table, _cell

PER_DECADE = 250
"""Display cells per decade of frequency away from the lines (about one per pixel column; finer
cells only add points that land on the same pixels and slow the page)."""
KEEP_BINS = 20
KEEP_FWHM = 5.0

UNITS = {"x": "m", "y": "m", "z": "m", "theta": "rad", "eta": "rad", "phi": "rad"}


def display_grid(freqs, keep_hz, widths_hz, df, per_decade: int = PER_DECADE) -> np.ndarray:
    """Start indices of the display cells of the bins ``freqs`` [Hz] (for ``np.add.reduceat``):
    one bin per cell within ``max(KEEP_BINS df, KEEP_FWHM width)`` of each ``keep_hz``, else
    log-spaced cells of ``1 / per_decade`` decade."""
    f = np.asarray(freqs, float)
    keep = np.zeros(len(f), bool)
    for f0, w in zip(keep_hz, widths_hz):
        half = max(KEEP_BINS * df, KEEP_FWHM * w)
        keep |= np.abs(f - f0) <= half
    cell = np.floor(np.log10(np.maximum(f, 1e-300)) * per_decade).astype(np.int64)
    cell = np.where(keep, -1 - np.arange(len(f)), cell)  # a kept bin is a cell of its own
    return np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])


def envelope(y, starts) -> np.ndarray:
    """Indices of the bins of ``y`` kept for display: per cell (``starts``), its lowest and its
    highest bin, in order."""
    stops = np.r_[starts[1:], len(y)]
    keep = []
    for a, b in zip(starts, stops):
        if b - a == 1:
            keep.append(a)
        else:
            i, j = a + int(np.argmin(y[a:b])), a + int(np.argmax(y[a:b]))
            keep += [min(i, j), max(i, j)] if i != j else [i]
    return np.asarray(keep, int)


def _grid(problem, comparisons):
    """The display cells' starts and each cell's middle bin (where a model's spectrum is drawn)."""
    s = problem.spectra
    keep = [ln.frequency_hz for ln in problem.lines]
    widths = [ln.fwhm_hz for ln in problem.lines]
    for cmp in comparisons:
        for m in cmp.modes:
            keep.append(m["frequency_hz"])
            widths.append(0.0)
    starts = display_grid(s.freqs, keep, widths, s.df)
    return starts, (starts + np.r_[starts[1:], len(s.freqs)] - 1) // 2


def _bins(spectra, idx):
    """(grid key, DFT bin numbers) of the display points ``idx`` of the spectra's frequencies."""
    return ("f", np.rint(spectra.freqs[idx] / spectra.df).astype(int))


def _mark_labels(problem, comparisons, labels):
    out = []
    for k, ln in enumerate(problem.lines):
        errs = []
        for cmp, lab in zip(comparisons, labels):
            e = next((le.error for le in cmp.lines if abs(le.frequency_hz - ln.frequency_hz) < 1e-12), np.nan)
            errs.append(f"{lab} {e:.3g}")
        out.append((ln.frequency_hz, f"record line {ln.frequency_hz:.6g} Hz ({', '.join(ln.channels)}); "
                                      f"error: {'; '.join(errs)}"))
    return out


def spectra_figure(problem, comparisons, labels) -> Figure:
    """Per channel: the record's ASD, its noise floor and each model's expected ASD."""
    from .lines import noise_floor
    s = problem.spectra
    starts, mid = _grid(problem, comparisons)
    f = s.freqs[mid]
    conv = 2.0 / (s.fs * 3.0 * s.nperseg / 8.0)  # E|X|^2 of the Hann-windowed DFT -> one-sided PSD
    rec = np.einsum("bii->bi", s.P).real * conv
    floor = noise_floor(s) * conv
    model = [kalman.spectrum(problem.system(c.fit.effects, c.fit.parameters, c.fit.levels), f, s.fs)
             for c in comparisons]
    marks = _mark_labels(problem, comparisons, labels)
    panels = []
    for j, ch in enumerate(problem.channels):
        k = envelope(rec[:, j], starts)
        tr = [Trace("record", _bins(s, k), np.sqrt(rec[k, j]), style="line"),
              Trace("record noise floor", np.array([f[0], f[-1]]), np.sqrt([floor[j]] * 2), style="dot")]
        tr += [Trace(f"model: {lab}", _bins(s, mid), np.sqrt(m[:, j]), group=lab, style="dash")
               for lab, m in zip(labels, model)]
        panels.append(Panel(f"{ch}", tr, "frequency [Hz]", f"ASD [{UNITS[ch]}/sqrt(Hz)]", True, True, marks))
    return Figure("spectra", "The record's spectra and each model's expected spectrum", panels,
                  f"Amplitude spectral densities (Welch, {s.nseg} segments of {s.nperseg / s.fs:g} s); "
                  "red marks: the record's lines (hover for each model's error there).", {"f": (0.0, s.df)})


def innovations_figure(problem, comparisons, labels) -> Figure:
    """Per channel: the innovations' spectrum over that of white innovations (1: explained)."""
    starts, mid = _grid(problem, comparisons)
    f = problem.spectra.freqs[mid]
    marks = _mark_labels(problem, comparisons, labels)
    panels = []
    for j, ch in enumerate(problem.channels):
        tr = [Trace("white (1)", np.array([f[0], f[-1]]), np.ones(2), style="dot")]
        for k, (lab, cmp) in enumerate(zip(labels, comparisons)):
            sp = cmp.spectra
            ratio = sp.P[:, j, j].real / (3.0 * sp.nperseg / 8.0)
            i = envelope(ratio, starts)
            tr.append(Trace(f"innovations: {lab}", _bins(sp, i), ratio[i], group=lab, visible=k == len(labels) - 1))
        panels.append(Panel(f"{ch} innovations", tr, "frequency [Hz]", "PSD / white", True, True, marks))
    return Figure("innovations", "Where each model still fails: its innovations' spectra", panels,
                  "Each channel's innovations (divided by their standard deviation) over white noise: 1 where "
                  "the model explains the record; the final model is drawn, the others are in the legend.",
                  {"f": (0.0, problem.spectra.df)})


def error_figure(steps, problem) -> Figure:
    """The error (global and per record line) at each model of ``steps`` (Step-like objects)."""
    cats = [s.name if k == 0 else f"+ {s.name}" for k, s in enumerate(steps)]
    x = np.arange(len(steps), dtype=float)
    text = [f"{c}: error {s.error:.4g}" + (f", LR {s.lr:.4g} (threshold {s.threshold:.3g})" if k else "")
            for k, (c, s) in enumerate(zip(cats, steps))]
    tr = [Trace("error", x, np.array([s.error for s in steps]), style="lines+markers", text=text)]
    for k, ln in enumerate(problem.lines):
        y = [next((e["error"] for e in s.line_errors if abs(e["frequency_hz"] - ln.frequency_hz) < 1e-12), np.nan)
             for s in steps]
        tr.append(Trace(f"line {ln.frequency_hz:.5g} Hz", x, np.array(y), style="dot",
                        text=[f"line {ln.frequency_hz:.6g} Hz, {c}: error {v:.4g}" for c, v in zip(cats, y)]))
    return Figure("error", "", [Panel("", tr, "model", "error (1: explained to the noise)",
                                                            False, True, categories=cats)],
                  "The global error (solid) and each record line's (dotted); hover for the likelihood ratio.")


def line_blocks(comparison) -> list:
    """The record's lines with the model's error at each, the model's modes, what is unexplained."""
    rows = []
    for ln in comparison.lines:
        worst = max(ln.by_channel, key=ln.by_channel.get)
        rows.append([float(ln.frequency_hz), ", ".join(ln.channels), ln.error, f"{worst} ({ln.by_channel[worst]:.3g})"])
    rows.append(["continuum", "", comparison.continuum, ""])
    out = [Table(["record line [Hz]", "channels", "error", "worst channel"], rows, sortable=True, fmt=".7g")]
    if comparison.unexplained:
        out.append(Table(["unexplained [Hz]", "channels", ""],
                         [[float(u["frequency_hz"]), ", ".join(u["channels"]), u["kind"]]
                          for u in comparison.unexplained], fmt=".7g"))
    else:
        out.append(Text("Nothing unexplained: the innovations show none of the record's lines and no line of "
                        "their own."))
    return out


def breakdown_table(comparison) -> Table:
    """Error and innovations' whiteness per channel."""
    rows = [[ch, err, comparison.whiteness[ch]["variance"], comparison.whiteness[ch]["ljung_box"],
             comparison.whiteness[ch]["p_value"]] for ch, err in comparison.by_channel.items()]
    return Table(["channel", "error", "innovation variance", "Ljung-Box (20 lags)", "p"], rows, sortable=True)


def modes_table(problem, fit) -> Table:
    """The fitted model's modes with each one's relative amplitude in the record's channels."""
    from .modes import normal_modes
    rows = []
    for m in normal_modes(problem.linear(fit.effects, fit.parameters)):
        tilt = f"{m.tilt_deg:.1f}" if m.tilt_deg is not None else ""
        rows.append([m.frequency_hz, m.name, tilt] + [m.channels[c] for c in problem.channels])
    return Table(["mode [Hz]", "name", "tilt [deg]"] + [f"in {c}" for c in problem.channels], rows,
                 sortable=True, fmt=".5g")


def _as_md(block) -> list:
    if isinstance(block, Table):
        return _md_table(block.header, [[_cell(c, block.fmt) for c in r] for r in block.rows])
    return [block.text]


def lines_table(comparison) -> list:
    """:func:`line_blocks` as Markdown lines (for the terminal)."""
    out = []
    for b in line_blocks(comparison):
        out += _as_md(b) + [""]
    return out


def breakdown(comparison) -> list:
    """:func:`breakdown_table` as Markdown lines (for the terminal)."""
    return _as_md(breakdown_table(comparison))


def _check_folder(out_dir) -> Path:
    from .parameters import ParameterError
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ParameterError(f"--report {str(out)!r} is a file: allowed a folder (it is created if missing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".peterfmu-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise ParameterError(f"--report {str(out)!r} cannot be written ({e.strerror}): allowed a writable folder") \
            from None
    return out


def _record_text(problem) -> Text:
    return Text(f"Record: `{problem.m.path}`, {problem.m.duration:g} s at {problem.m.fs:g} Hz, channels "
                f"{', '.join(problem.channels)}; lines from Welch spectra of {problem.spectra.nseg} segments of "
                f"{problem.spectra.nperseg / problem.m.fs:g} s. Likelihood: exact (Kalman filter).")


def _parameter_blocks(names, values, sigmas, sandwich=None, correlation=None) -> list:
    head = ["parameter", "estimate", "sigma"] + (["sandwich sigma"] if sandwich is not None else [])
    rows = [[n, float(values[n]), float(sigmas.get(n, np.nan))] + ([float(sandwich.get(n, np.nan))] if sandwich
                                                                     is not None else []) for n in names]
    out = [Table(head, rows, sortable=True, fmt=".7g")]
    if correlation is not None and len(names) > 1:
        out.append(Heatmap("correlation", "Correlation of the fitted parameters", list(names),
                           np.asarray(correlation, float)))
    return out


def compare_document(problem, comparison, title="peterfmu compare") -> Document:
    fit = comparison.fit
    doc = Document(title, [_record_text(problem),
                           Text(f"**Error {comparison.error:.4g}** (about 1 when the model explains the record to "
                                f"its noise); log L {fit.loglike:.10g}."),
                           Text("Noise levels: " + ", ".join(f"`{k}` = {v:.4g}" for k, v in fit.levels.items())),
                           Heading("Where it fails"), *line_blocks(comparison),
                           Heading("Error and whiteness per channel"), breakdown_table(comparison),
                           Heading("Spectra"), spectra_figure(problem, [comparison], ["model"]),
                           innovations_figure(problem, [comparison], ["model"]),
                           Heading("The model's modes"), modes_table(problem, fit)])
    return doc


def diagnosis_document(diagnosis) -> Document:
    from .diagnose import format_diagnosis
    pb = diagnosis.problem
    steps = [diagnosis.baseline] + list(diagnosis.selected)
    labels = ["baseline"] + [f"+ {s.name}" for s in diagnosis.selected]
    final = diagnosis.comparisons[-1]
    doc = Document(f"peterfmu diagnose ({diagnosis.model}, {diagnosis.convention})", [_record_text(pb)])
    doc.add(Heading("Summary"), Code(format_diagnosis(diagnosis)))
    doc.add(Heading("The error step by step"), error_figure(steps, pb),
            Table(["model", "error", "LR", "threshold", "log L"],
                  [[lab, s.error, s.lr if k else np.nan, s.threshold if k else np.nan, s.loglike]
                   for k, (lab, s) in enumerate(zip(labels, steps))], fmt=".6g"))
    doc.add(Heading("Candidates, each alone on the baseline"),
            Table(["candidate", "error", "LR", "threshold", "score", "still unexplained [Hz]", "fitted"],
                  [[c.name, c.error, c.lr, c.threshold, c.score, " ".join(f"{f:.4g}" for f in c.unexplained) or "-",
                    ", ".join(f"{k}={v:.6g}" for k, v in c.parameters.items())] for c in diagnosis.candidates],
                  sortable=True))
    doc.add(Heading("Spectra"), Toggles(labels), spectra_figure(pb, diagnosis.comparisons, labels),
            innovations_figure(pb, diagnosis.comparisons, labels))
    if diagnosis.selected:
        last = diagnosis.selected[-1]
        corr = last.correlation.get("matrix") if last.correlation else None
        doc.add(Heading("Fitted parameters of the final model"),
                *_parameter_blocks(list(last.parameters), last.parameters, last.sigmas, correlation=corr))
        if last.flat:
            doc.add(Text(_flat_text(last.flat)))
    doc.add(Heading("The final model: where it fails"), *line_blocks(final),
            Heading("The final model's innovations per channel"), breakdown_table(final),
            Heading("The final model's modes"), modes_table(pb, final.fit))
    for lab, cmp in zip(labels[:-1], diagnosis.comparisons[:-1]):
        doc.add(Heading(f"{lab}: where it fails", 3), *line_blocks(cmp))
    return doc


def _flat_text(flat) -> str:
    from .exact import describe_flat
    text = describe_flat(flat)
    return text[0].upper() + text[1:] + "."


def fit_document(problem, result, comparison) -> Document:
    doc = Document(f"peterfmu fit ({', '.join(result.effects) or 'table parameters'})", [_record_text(problem)])
    doc.add(Text(f"**Error {result.error:.4g}**; log L {result.loglike:.10g}."),
            Heading("Fitted parameters"),
            *_parameter_blocks(list(result.names), result.values, result.errors, result.sandwich,
                               result.correlation))
    if result.unconstrained:
        doc.add(Text("Not constrained by this record: " + ", ".join(f"`{n}`" for n in result.unconstrained)))
    if result.flat:
        doc.add(Text(_flat_text(result.flat)))
    if result.held:
        doc.add(Text("At a bound of its range (no sigma): " + ", ".join(f"`{n}`" for n in result.held)))
    doc.add(Heading("Where it fails"), *line_blocks(comparison),
            Heading("Innovations per channel"), breakdown_table(comparison),
            Heading("Spectra"), spectra_figure(problem, [comparison], ["fitted model"]),
            innovations_figure(problem, [comparison], ["fitted model"]),
            Heading("The model's modes"), modes_table(problem, comparison.fit))
    return doc


def write_compare_report(problem, comparison, out_dir, title="peterfmu compare") -> Path:
    """``report.md`` (with PNGs) and ``index.html`` for one comparison; returns the Markdown's path."""
    out = _check_folder(out_dir)
    return compare_document(problem, comparison, title).write(out)


def write_diagnosis_report(diagnosis, out_dir) -> Path:
    """``report.md`` (with PNGs) and ``index.html``: the error falling step by step."""
    out = _check_folder(out_dir)
    return diagnosis_document(diagnosis).write(out)


def write_fit_report(problem, result, comparison, out_dir) -> Path:
    """``report.md`` (with PNGs) and ``index.html`` of a fit."""
    out = _check_folder(out_dir)
    return fit_document(problem, result, comparison).write(out)
