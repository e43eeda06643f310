"""Markdown reports with plots for ``compare`` and ``diagnose`` (``--report DIR``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .compare import model_spectra


def _psd_plot(problem, comparisons, labels, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = problem.spectra
    nc = len(problem.channels)
    fig, axes = plt.subplots(nc, 2, figsize=(12, 2.2 * nc), squeeze=False, sharex=True)
    models = [np.einsum("bii->bi", model_spectra(problem, c.fit)[0]).real for c in comparisons]
    for i, ch in enumerate(problem.channels):
        conv = 2.0 * s.scale[i] ** 2 / (s.fs * s.window_power)
        ax, res = axes[i]
        ax.loglog(s.freqs, s.P[:, i, i].real * conv, color="0.6", lw=0.8, label="measured")
        for m, lab in zip(models, labels):
            ax.loglog(s.freqs, m[:, i] * conv, lw=0.9, label=lab)
            res.semilogx(s.freqs, 10 * np.log10(s.P[:, i, i].real / m[:, i]), lw=0.6, label=lab)
        ax.set_ylabel(f"{ch} PSD")
        res.set_ylabel(f"{ch} data/model [dB]")
        res.axhline(0, color="k", lw=0.5)
    axes[0, 0].legend(fontsize=7)
    axes[0, 1].legend(fontsize=7)
    axes[-1, 0].set_xlabel("frequency [Hz]")
    axes[-1, 1].set_xlabel("frequency [Hz]")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _error_plot(labels, errors, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot(range(len(errors)), errors, "o-")
    ax.set_xticks(range(len(errors)), labels, rotation=20, fontsize=8)
    ax.set_yscale("log")
    ax.axhline(1.0, color="k", lw=0.5, ls="--")
    ax.set_ylabel("error (1 = explained to the noise)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _lines_table(comparison):
    out = ["| data line [Hz] | +- [Hz] | FWHM [Hz] | channels |", "|---|---|---|---|"]
    for ln in comparison.lines:
        out.append(f"| {ln.frequency_hz:.7g} | {ln.sigma_hz:.2g} | {ln.fwhm_hz:.3g} | {', '.join(ln.channels)} |")
    out += ["", "| model mode [Hz] | channels where it stands out |", "|---|---|"]
    for m in comparison.modes:
        seen = m.get("apparent_hz", m["frequency_hz"])
        at = f" (seen at {seen:.7g}, aliased)" if abs(seen - m["frequency_hz"]) > 1e-9 * m["frequency_hz"] else ""
        out.append(f"| {m['frequency_hz']:.7g}{at} | {', '.join(m['channels']) or '(not excited)'} |")
    out += [""]
    if comparison.mismatches:
        out += ["| mismatch | at [Hz] | channels | detail |", "|---|---|---|---|"]
        for mm in comparison.mismatches:
            out.append(f"| {mm.kind} | {mm.frequency_hz:.7g} | {', '.join(mm.channels)} | {mm.detail} |")
    else:
        out.append("No mismatch: every line of the data is where the model puts it, in the channels it puts it.")
    return out


def _breakdown(comparison):
    bands = list(next(iter(comparison.by_channel.values())))
    out = ["| channel | " + " | ".join(bands) + " |", "|---" * (len(bands) + 1) + "|"]
    for ch, row in comparison.by_channel.items():
        out.append(f"| {ch} | " + " | ".join(f"{row[b]:.3g}" for b in bands) + " |")
    return out


def write_compare_report(problem, comparison, out_dir, title="peterfmu compare") -> Path:
    """report.md + spectra.png for one comparison."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _psd_plot(problem, [comparison], ["model"], out / "spectra.png")
    md = [f"# {title}", "", f"Record: `{problem.m.path}`, {problem.m.duration:g} s at {problem.m.fs:g} Hz; "
          f"Welch {problem.spectra.nseg} segments of {problem.spectra.nperseg / problem.m.fs:g} s.", "",
          f"**Error {comparison.error:.4g}** (about 1 when the model explains the record to its noise).", "",
          "Fitted: " + (", ".join(f"`{k}` = {v:.6g}" for k, v in comparison.fit.parameters.items()) or "nuisance only"),
          "", "## Where it fails", "", *_lines_table(comparison), "", "## Error per channel and band", "",
          *_breakdown(comparison), "", "## Spectra", "", "![spectra](spectra.png)", ""]
    path = out / "report.md"
    path.write_text("\n".join(md))
    return path


def write_diagnosis_report(diagnosis, out_dir) -> Path:
    """report.md + spectra.png + error.png: the error falling step by step."""
    from .diagnose import format_diagnosis
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pb = diagnosis.problem
    labels = ["baseline"] + [f"+ {s.name}" for s in diagnosis.selected]
    errors = [diagnosis.baseline.error] + [s.error for s in diagnosis.selected]
    _psd_plot(pb, diagnosis.comparisons, labels, out / "spectra.png")
    _error_plot(labels, errors, out / "error.png")
    md = [f"# peterfmu diagnose ({diagnosis.model}, {diagnosis.convention})", "", "```",
          format_diagnosis(diagnosis), "```", "", "## The error step by step", "", "![error](error.png)", "",
          "## Measured and model spectra before and after each selected effect", "",
          "Left: PSD per channel; right: measured/model in dB (0 dB: explained).", "", "![spectra](spectra.png)", ""]
    for lab, cmp in zip(labels, diagnosis.comparisons):
        md += [f"## {lab}: where it fails", "", *_lines_table(cmp), "", "Error per channel and band:", "",
               *_breakdown(cmp), ""]
    path = out / "report.md"
    path.write_text("\n".join(md))
    return path
