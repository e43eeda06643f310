"""Markdown reports with plots for ``compare`` and ``diagnose`` (``--report DIR``)."""
from __future__ import annotations

from pathlib import Path


def _psd_plot(problem, comparisons, labels, path):
    """Per channel: the record's PSD (left) and the innovations' spectrum of each model over that of
    white innovations (right: 1 where the model explains the record)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = problem.spectra
    nc = len(problem.channels)
    fig, axes = plt.subplots(nc, 2, figsize=(12, 2.2 * nc), squeeze=False, sharex=True)
    conv = 2.0 / (s.fs * 3.0 * s.nperseg / 8.0)  # E|X|^2 -> one-sided PSD (Hann)
    for i, ch in enumerate(problem.channels):
        ax, res = axes[i]
        ax.loglog(s.freqs, s.P[:, i, i].real * conv, color="0.4", lw=0.8, label="measured")
        for cmp, lab in zip(comparisons, labels):
            sp = cmp.spectra
            res.loglog(sp.freqs, sp.P[:, i, i].real / (3.0 * sp.nperseg / 8.0), lw=0.6, label=lab)
        for ln in problem.lines:
            ax.axvline(ln.frequency_hz, color="r", lw=0.3, alpha=0.5)
        ax.set_ylabel(f"{ch} PSD")
        res.set_ylabel(f"{ch} innovations / white")
        res.axhline(1, color="k", lw=0.5)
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


def lines_table(comparison):
    """The record's lines with the model's error at each (Markdown table) and what is unexplained."""
    out = ["| record line [Hz] | channels | error | worst channel |", "|---|---|---|---|"]
    for ln in comparison.lines:
        worst = max(ln.by_channel, key=ln.by_channel.get)
        out.append(f"| {ln.frequency_hz:.7g} | {', '.join(ln.channels)} | {ln.error:.3g} | "
                   f"{worst} ({ln.by_channel[worst]:.3g}) |")
    out += [f"| continuum | | {comparison.continuum:.3g} | |", "",
            "| model mode [Hz] | name |", "|---|---|"]
    for m in comparison.modes:
        out.append(f"| {m['frequency_hz']:.7g} | {m['name']} |")
    out += [""]
    if comparison.unexplained:
        out += ["| unexplained [Hz] | channels | |", "|---|---|---|"]
        for u in comparison.unexplained:
            out.append(f"| {u['frequency_hz']:.7g} | {', '.join(u['channels'])} | {u['kind']} |")
    else:
        out.append("Nothing unexplained: the innovations show none of the record's lines and no line of their own.")
    return out


def breakdown(comparison):
    """Error and innovations' whiteness per channel (Markdown table)."""
    out = ["| channel | error | innovation variance | Ljung-Box (20 lags) | p |", "|---|---|---|---|---|"]
    for ch, err in comparison.by_channel.items():
        w = comparison.whiteness[ch]
        out.append(f"| {ch} | {err:.3g} | {w['variance']:.4g} | {w['ljung_box']:.4g} | {w['p_value']:.3g} |")
    return out


def _check_folder(out_dir) -> Path:
    from .parameters import ParameterError
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ParameterError(f"--report {str(out)!r} is a file: allowed a folder (it is created if missing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ParameterError(f"--report {str(out)!r} cannot be created ({e.strerror}): allowed a writable folder") \
            from None
    return out


def write_compare_report(problem, comparison, out_dir, title="peterfmu compare") -> Path:
    """report.md + spectra.png for one comparison."""
    out = _check_folder(out_dir)
    _psd_plot(problem, [comparison], ["model"], out / "spectra.png")
    fit = comparison.fit
    md = [f"# {title}", "", f"Record: `{problem.m.path}`, {problem.m.duration:g} s at {problem.m.fs:g} Hz; "
          f"lines from Welch spectra of {problem.spectra.nseg} segments of "
          f"{problem.spectra.nperseg / problem.m.fs:g} s.", "",
          f"**Error {comparison.error:.4g}** (about 1 when the model explains the record to its noise); "
          f"log L {fit.loglike:.10g} (exact, Kalman filter).", "",
          "Noise levels: " + ", ".join(f"`{k}` = {v:.4g}" for k, v in fit.levels.items()),
          "", "## Where it fails", "", *lines_table(comparison), "", "## Error and whiteness per channel", "",
          *breakdown(comparison), "", "## Spectra", "", "![spectra](spectra.png)", ""]
    path = out / "report.md"
    path.write_text("\n".join(md))
    return path


def write_diagnosis_report(diagnosis, out_dir) -> Path:
    """report.md + spectra.png + error.png: the error falling step by step."""
    from .diagnose import format_diagnosis
    out = _check_folder(out_dir)
    pb = diagnosis.problem
    labels = ["baseline"] + [f"+ {s.name}" for s in diagnosis.selected]
    errors = [diagnosis.baseline.error] + [s.error for s in diagnosis.selected]
    _psd_plot(pb, diagnosis.comparisons, labels, out / "spectra.png")
    _error_plot(labels, errors, out / "error.png")
    md = [f"# peterfmu diagnose ({diagnosis.model}, {diagnosis.convention})", "", "```",
          format_diagnosis(diagnosis), "```", "", "## The error step by step", "", "![error](error.png)", "",
          "## The record's spectra and each model's innovations", "",
          "Left: PSD per channel (record lines marked); right: the innovations' spectrum over that of white "
          "innovations (1: explained).", "", "![spectra](spectra.png)", ""]
    for lab, cmp in zip(labels, diagnosis.comparisons):
        md += [f"## {lab}: where it fails", "", *lines_table(cmp), "", "Error and whiteness per channel:", "",
               *breakdown(cmp), ""]
    path = out / "report.md"
    path.write_text("\n".join(md))
    return path
