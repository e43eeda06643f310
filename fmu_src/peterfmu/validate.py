"""Validation suite: the built FMUs, run by fmpy only, against the analytic eigenfrequencies.

Every line is estimated from the FMU's outputs by a variable-projection least-squares fit of
undamped sinusoids (:func:`peterfmu.analysis.fit_sinusoids`), not read off an FFT bin; the fit
starts from the eigenproblem's frequencies and is accepted only if the lines explain the record
to 1e-9 (a line at a wrong frequency leaves a residual of the order of its amplitude). The model
(:func:`peterfmu.model.assemble`) supplies only the *expected* values.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.linalg import eigh

from .analysis import fit_sinusoids
from .build import FMU_NAMES, build_fmus
from .fmusim import run_fmu
from .model import OUTPUTS, assemble
from .modes import closed_forms, normal_modes
from .nonlinear import RigidPendulum
from .parameters import Values

PAPER = {"theta0": 0.036, "eta0": -0.0084}
RESIDUAL_TOL = 1e-9
LINE_TOL = 1e-8
IX, IY, IZ, ITH, IET, IPH = range(6)


@dataclass
class Row:
    """One line of the report: what was expected, what the FMU gave, and whether it is within tolerance."""

    case: str
    quantity: str
    expected: float
    measured: float
    tolerance: float
    relative: bool = True
    note: str = ""
    at_least: bool = False
    """A bound, not a target: the row passes if measured >= expected (tolerance unused)."""

    @property
    def error(self) -> float:
        d = self.measured - self.expected
        return d / self.expected if self.relative and self.expected != 0 else d

    @property
    def passed(self) -> bool:
        if self.at_least:
            return bool(self.measured >= self.expected)
        return bool(np.isfinite(self.error) and abs(self.error) <= self.tolerance)


@dataclass
class Report:
    rows: list = field(default_factory=list)
    figures: list = field(default_factory=list)
    text: list = field(default_factory=list)

    def add(self, *args, **kw):
        self.rows.append(Row(*args, **kw))

    @property
    def failures(self):
        return [r for r in self.rows if not r.passed]

    def document(self, out: Path):
        """The report as a :class:`peterfmu.document.Document` (figures: PNGs in ``out``)."""
        from .document import Document, Heading, Image, Table, Text
        rows = []
        for r in self.rows:
            tol = ">= expected" if r.at_least else f"{r.tolerance:.1e}" + ("" if r.relative else " abs")
            rows.append([r.case, r.quantity, float(r.expected), float(r.measured), f"{r.error:+.2e}", tol,
                         "yes" if r.passed else "**NO**", r.note])
        n = len(self.rows)
        doc = Document("peterfmu validation report", [
            Text("Every measured value comes from the FMUs run by fmpy (no back door into the Python model); "
                 "expected values come from the analytic model. Errors are relative unless the tolerance column "
                 "says `abs`."),
            Table(["case", "quantity", "expected", "measured", "error", "tolerance", "pass", "note"], rows,
                  sortable=True, fmt=".10g"),
            *[Text(t) for t in self.text if t]])
        for title, name in self.figures:
            doc.add(Heading(title), Image(title, out / name))
        return doc.add(Text(f"**{n - len(self.failures)} of {n} rows pass.**"))


def _eig_hz(lin):
    return np.sqrt(np.clip(eigh(lin.K, lin.M, eigvals_only=True), 0, None)) / (2 * np.pi)


def _alias(f, fs):
    return np.abs(f - np.round(f / fs) * fs)


def _check_record(rep, case, fit):
    rep.add(case, "residual of the fitted lines / record rms", 0.0, fit.residual_rms / fit.signal_rms,
            RESIDUAL_TOL, relative=False, note="the record is these lines and nothing else")


def case_single_ideal(rep, fmu):
    v = Values("single").values
    cf = closed_forms(v)
    eig = _eig_hz(assemble("single"))
    case = "SinglePendulum ideal"
    t, y = run_fmu(fmu, {"theta_start": 1e-5, "phi_start": 1e-4, "delta_start": 1e-7}, 2000.0, 0.04)
    fit = fit_sinusoids(y, 25.0, [eig[0], eig[1], eig[3]])
    _check_record(rep, case + " (theta, phi, delta displaced)", fit)
    t, y2 = run_fmu(fmu, {"eta_start": 1e-5}, 500.0, 0.04)
    fit2 = fit_sinusoids(y2, 25.0, [eig[2]])
    _check_record(rep, case + " (eta displaced)", fit2)
    measured = {"torsion": fit.frequencies_hz[0], "swing y": fit.frequencies_hz[1],
                "bounce": fit.frequencies_hz[2], "swing x": fit2.frequencies_hz[0]}
    for name, f in measured.items():
        rep.add(case, f"{name} vs closed form [Hz]", cf[name], f, LINE_TOL)
    for name, e in zip(("torsion", "swing y", "swing x", "bounce"), eig):
        rep.add(case, f"{name} vs eigenproblem [Hz]", e, measured[name], LINE_TOL)
    rep.add("Paper's bounce slip", "bounce [Hz]: paper says 8.8, sqrt(kappa_b/m) from its own values",
            cf["bounce"], measured["bounce"], LINE_TOL,
            note=f"the paper's 8.8 Hz is {8.8 / cf['bounce'] - 1:+.1%} off its own kappa_b = 299.6 N/m, m = 0.106 kg")
    return measured


def _doublet(fmu, overrides, quick):
    """Split [Hz] and tilts [deg] of the swing doublet measured from an fmpy run."""
    paper = overrides.get("paper_eq1", False)
    lin = assemble("single", overrides)
    eig = _eig_hz(lin)
    sv = dict(overrides, theta_start=1e-5, eta_start=2e-5, phi_start=1e-4, delta_start=1e-7)
    if paper:
        t, y = run_fmu(fmu, sv, 1000.0, 0.04)
        fs, exp = 25.0, eig
    else:  # a 0.01 mHz split needs a long record; 1 s steps alias the lines, which costs nothing
        t, y = run_fmu(fmu, sv, 3000.0 if quick else 6000.0, 1.0)
        fs, exp = 1.0, _alias(eig, 1.0)
    fit = fit_sinusoids(y, fs, exp)
    order = np.argsort(np.abs(fit.frequencies_hz - exp[1]))[:2] if not paper else [1, 2]
    k_lo, k_hi = sorted(order, key=lambda k: abs(fit.frequencies_hz[k] - exp[1]))
    split = abs(fit.frequencies_hz[k_hi] - fit.frequencies_hz[k_lo])
    tilts = (fit.tilt_deg(k_lo), fit.tilt_deg(k_hi))
    modes = normal_modes(lin)
    return split, tilts, (modes[1].tilt_deg, modes[2].tilt_deg), eig[2] - eig[1], fit


def case_misalignment_sweep(rep, fmu, quick, out):
    grid = [(0.02, -0.005), (0.036, -0.0084), (0.05, 0.02)] if quick else \
        [(0.01, 0.0), (0.02, -0.005), (0.036, -0.0084), (0.03, 0.03), (0.05, -0.02), (0.05, 0.05)]
    results = {True: [], False: []}
    for paper in (True, False):
        conv = "eq. (1)" if paper else "consistent"
        for th0, et0 in grid:
            ov = {"theta0": th0, "eta0": et0, "paper_eq1": paper}
            split, tilts, tilts_eig, split_eig, fit = _doublet(fmu, ov, quick)
            case = f"Misalignment sweep, {conv}, ({th0 * 1e3:g}, {et0 * 1e3:g}) mrad"
            _check_record(rep, case, fit)
            rep.add(case, "swing split [Hz] vs eigenproblem", split_eig, split, 1e-6 if paper else 1e-3,
                    note="" if paper else "split 1e-5 of the line: 1e-3 of it is 1e-8 of the frequency")
            for k in (0, 1):
                # a direction: -90 and +90 degrees are the same line in the x-y plane
                meas = tilts_eig[k] + ((tilts[k] - tilts_eig[k] + 90.0) % 180.0 - 90.0)
                rep.add(case, f"tilt of swing {k + 1} [deg] vs eigenvector (mod 180)", tilts_eig[k], meas, 1e-4,
                        relative=False)
            if paper:
                law = 10.156 * (th0 ** 2 + et0 ** 2)
                rep.add(case, "split [Hz]: the paper's law 10.156 (theta0^2 + eta0^2) vs eq. (1)", law, split,
                        0.25, note="its law takes q ~ m l_cm l1 and small coupling; see the text")
                if th0 != 0:
                    # the paper's alpha = -arctan(eta0/theta0) is measured the other way round
                    rep.add(case, "Lissajous tilt [deg]: -(paper's alpha) vs the upper swing", math.degrees(
                        math.atan(et0 / th0)), tilts[1], 1.0, relative=False,
                        note="first-order law; the paper counts the angle clockwise")
            results[paper].append((math.hypot(th0, et0), split, split_eig))
    rep.text.append(
        "**Misalignment sweep.** With eq. (1) the swing splits by about 10-11 Hz/rad^2 times "
        "(theta0^2 + eta0^2); the paper's law 10.156 (theta0^2 + eta0^2) is an approximation of it "
        "(q_theta ~ q_eta ~ m l_cm l1 and a weak coupling give nu_s q^2 / (2 I33 I'11) = 9.8 Hz/rad^2; "
        "eq. (1)'s exact q and the full eigenproblem give ~10.8 at the paper's angles, 6 % above the "
        "law, and more at 50 mrad where the coupling is no longer weak). The consistent model splits "
        "the swing ~1000 times less, because the gravity couplings it keeps cancel the inertial ones.")
    _plot_sweep(results, out)
    rep.figures.append(("Swing split against misalignment, both conventions", "sweep.png"))


def _plot_sweep(results, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    a = np.linspace(0.005, 0.075, 50)
    ax.loglog(a * 1e3, 10.156 * a ** 2 * 1e3, "k--", label="paper's law 10.156 a^2")
    for paper, style, lab in ((True, "o", "eq. (1), FMU"), (False, "s", "consistent, FMU")):
        r = np.array(results[paper])
        ax.loglog(r[:, 0] * 1e3, r[:, 1] * 1e3, style, label=lab)
    ax.set_xlabel("misalignment a = sqrt(theta0^2 + eta0^2) [mrad]")
    ax.set_ylabel("swing split [mHz]")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "sweep.png", dpi=110)
    plt.close(fig)


def case_nonlinear(rep, fmu, quick):
    case = "Nonlinear rigid body (Newton-Euler)"
    v = Values("single", PAPER).values
    rp = RigidPendulum.from_values(v)
    f_ne = rp.linearized_frequencies()
    f_cons = _eig_hz(assemble("single", PAPER))
    f_paper = _eig_hz(assemble("single", dict(PAPER, paper_eq1=True)))
    for name, a, b in zip(("torsion", "swing 1", "swing 2", "bounce"), f_cons, f_ne):
        rep.add(case, f"{name} [Hz]: numerically linearized N-E vs consistent model", a, b, 1e-9)
    rep.add(case, "swing split [Hz]: N-E vs consistent", f_cons[2] - f_cons[1], f_ne[2] - f_ne[1], 1e-4)
    ratio = (f_paper[2] - f_paper[1]) / (f_ne[2] - f_ne[1])
    rep.add(case, "eq. (1) split / N-E split, at least", 100.0, ratio, 0.0, relative=False, at_least=True,
            note=f"eq. (1) overstates the rigid body's split {ratio:.0f} times")
    T = 20.0 if quick else 60.0
    dq0 = np.array([1e-6, -0.5e-6, 1e-6, 1e-9])
    t, y_ne = rp.simulate(dq0, T, 10.0, rtol=1e-10, atol=1e-14)
    sv = dict(PAPER, theta_start=dq0[0], eta_start=dq0[1], phi_start=dq0[2], delta_start=dq0[3])
    for paper, label in ((False, "consistent"), (True, "eq. (1)")):
        _, y_fmu = run_fmu(fmu, dict(sv, paper_eq1=paper), T, 0.1)
        dev = max(np.max(np.abs(y_ne[:, c] - y_fmu[:, c])) / np.max(np.abs(y_ne[:, c])) for c in (IX, IY))
        if not paper:
            rep.add(case, f"x, y over {T:g} s: max |N-E - FMU (consistent)| / amplitude", 0.0, dev, 1e-3,
                    relative=False, note="same displacement from rest; what remains is nonlinear")
        else:
            rep.add(case, f"x, y over {T:g} s: max |N-E - FMU (eq. (1))| / amplitude, at least", 0.1, dev, 0.0,
                    relative=False, at_least=True, note="eq. (1)'s 14.7 mHz doublet drifts away from the rigid body")
    rep.text.append(
        "**Which model to trust.** The Newton-Euler simulation integrates the rigid body's full "
        "nonlinear equations (Euler's law about the suspension point, Newton's law along the fibre), "
        "written independently of the Lagrangian derivation. Linearized numerically it reproduces the "
        "consistent model's frequencies to 1e-10; started from the same small displacement, its free "
        "motion follows the consistent FMU to the size of the nonlinear terms, while the eq. (1) FMU's "
        "14.7 mHz doublet drifts away from it within seconds of beating. A rigid pendulum with misaligned principal axes hangs "
        "tilted so that its centre of mass is below the suspension point; linearizing about the "
        "untilted configuration, as eq. (1) does, drops gravity couplings of the same order as the "
        "inertial ones it keeps. Trust the consistent model; use `paper_eq1` only to reproduce the paper.")


def case_paper_1dof(rep, fmu, out):
    case = "Paper's 1-DoF numbers"
    sv = dict(PAPER, paper_eq1=True)
    split, tilts, tilts_eig, split_eig, fit = _doublet(fmu, sv, True)
    rep.add(case, "eq. (1) swing split [mHz] vs the paper's 14 mHz", 14.0, split * 1e3, 0.06,
            note="the paper reads 14 mHz off its data; eq. (1) gives 14.70")
    rep.add(case, "eq. (1) Lissajous tilt [deg] vs the paper's -13 deg (Fig. 1)", -13.0, tilts[1], 0.5,
            relative=False)
    split_c, tilts_c, _, split_c_eig, _ = _doublet(fmu, PAPER, True)
    rep.add(case, "consistent swing split [mHz], same angles", split_c_eig * 1e3, split_c * 1e3, 1e-3,
            note="about 0.008 mHz: misalignment alone cannot make the doublet")
    _plot_fig1(fmu, out)
    rep.figures.append(("Fig. 1 of the paper replayed: Lissajous figure over 80 s and phi", "fig1.png"))


def _plot_fig1(fmu, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    # displaced at 45 degrees from both eq. (1) swing axes (-13 and 77 degrees): both ring equally
    a, lc = 20e-6, Values("single").values["l_c"]
    sv0 = {"theta_start": a * math.sin(math.radians(32)) / lc, "eta_start": -a * math.cos(math.radians(32)) / lc,
           "phi_start": 1e-4}
    for row, (paper, lab) in enumerate(((True, "eq. (1)"), (False, "consistent"))):
        t, y = run_fmu(fmu, dict(sv0, paper_eq1=paper, **PAPER), 1000.0, 0.04)
        sel = t <= 80.0
        axes[row, 0].plot(y[sel, IX] * 1e6, y[sel, IY] * 1e6, lw=0.6)
        axes[row, 0].set_xlabel("x [um]")
        axes[row, 0].set_ylabel("y [um]")
        axes[row, 0].set_title(f"{lab}: y vs x, first 80 s")
        axes[row, 1].plot(t, y[:, IPH] * 1e6, lw=0.6)
        ins = axes[row, 1].inset_axes([0.55, 0.55, 0.4, 0.35])
        z = (t > 100) & (t < 180)
        ins.plot(t[z], y[z, IPH] * 1e6, lw=0.6)
        axes[row, 1].set_xlabel("t [s]")
        axes[row, 1].set_ylabel("phi [urad]")
        axes[row, 1].set_title(f"{lab}: phi, zoom: modulation at the swing")
    fig.tight_layout()
    fig.savefig(out / "fig1.png", dpi=100)
    plt.close(fig)


def case_double(rep, fmu, quick, out):
    case = "DoublePendulum"
    lin = assemble("double")
    eig = _eig_hz(lin)
    sv = {"theta_start": 1e-5, "eta_start": 2e-5, "phi_start": 1e-4, "delta_start": 1e-7,
          "a_phi_start": 1e-4, "a_theta_start": 1e-6, "a_delta_start": 1e-8}
    t, y = run_fmu(fmu, sv, 2000.0 if quick else 4000.0, 0.04)
    fit = fit_sinusoids(y, 25.0, eig)
    _check_record(rep, case, fit)
    names = [m.name for m in normal_modes(lin)]
    for name, e, f in zip(names, eig, fit.frequencies_hz):
        rep.add(case, f"{name} [Hz] vs eigenproblem", e, f, LINE_TOL)
    f = fit.frequencies_hz
    for label, target, k, tol in (("upper torsion", 1.4e-3, 0, 0.10), ("crossbar swing", 0.40, 2, 0.03),
                                  ("crossbar swing", 0.40, 3, 0.03), ("TM swing not in x", 0.58, 4, 0.03),
                                  ("TM swing", 0.61, 5, 0.03)):
        rep.add(case, f"{label} [Hz] vs the paper's reported peak", target, f[k], tol)
    _plot_fig4(t, y, out)
    rep.figures.append(("Fig. 4 style spectra of DoublePendulum.fmu", "fig4.png"))


def _plot_fig4(t, y, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.signal import welch
    fs = 1.0 / (t[1] - t[0])
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    f, p = welch(y, fs=fs, nperseg=len(t), window="hann", axis=0)
    for ax, (lo, hi), chans in ((axes[0], (2e-4, 5e-3), ("phi", "x")), (axes[1], (0.3, 0.7), ("x", "y", "z")),
                                (axes[2], (5.0, 10.0), ("x", "y", "z"))):
        band = (f >= lo) & (f <= hi)
        for c in chans:
            ax.semilogy(f[band], np.sqrt(p[band, OUTPUTS.index(c)]) + 1e-30, lw=0.8, label=c)
        ax.set_xlabel("f [Hz]")
        ax.legend()
    axes[0].set_ylabel("ASD [unit/sqrt(Hz)]")
    axes[0].set_title("torsion modes")
    axes[1].set_title("swings")
    axes[2].set_title("bounces")
    fig.tight_layout()
    fig.savefig(out / "fig4.png", dpi=100)
    plt.close(fig)


def _constant_input(name, value, stop):
    """fmpy input table holding every input of the FMU, ``name`` at ``value``, the others at 0."""
    from .model import INPUTS
    sig = np.zeros(2, dtype=[("time", float)] + [(n, float) for n in INPUTS])
    sig["time"] = (0.0, stop)
    sig[name] = value
    return sig


def case_steps_and_inputs(rep, fmu):
    case = "Step-size independence"
    sv = dict(PAPER, theta_start=1e-5, eta_start=2e-5, phi_start=1e-4, delta_start=1e-7)
    runs = {h: run_fmu(fmu, sv, 200.0, h) for h in (0.01, 0.04, 1.0)}
    t1, y1 = runs[1.0]
    scale = np.max(np.abs(runs[0.01][1]), axis=0)
    for h in (0.01, 0.04):
        t, y = runs[h]
        idx = np.searchsorted(t, t1 - 1e-9)
        rep.add(case, f"max |y({h} s steps) - y(1 s steps)| / amplitude", 0.0,
                float(np.max(np.abs(y[idx] - y1) / scale)), 1e-9, relative=False)
    case = "Input response"
    v = Values("single").values
    tau = 1e-12
    t, y = run_fmu(fmu, {}, 3000.0, 0.04, input=_constant_input("tau_z", tau, 3000.0))
    fit = fit_sinusoids(y, 25.0, [_eig_hz(assemble("single"))[0]])
    rep.add(case, "static torsion tau_z / kappa_t [rad]", tau / v["kappa_t"], fit.offset[IPH], 1e-8)
    F = 1e-9
    t, y = run_fmu(fmu, {}, 300.0, 0.04, input=_constant_input("F_x", F, 300.0))
    fit = fit_sinusoids(y, 25.0, [_eig_hz(assemble("single"))[2]])
    rep.add(case, "static swing offset x = F_x l_c / (m g) [m]", F * v["l_c"] / (v["m"] * v["g"]),
            fit.offset[IX], 1e-8)


def case_long_run(rep, fmu, quick):
    days = 1 if quick else 3
    case = f"Long run ({days} day{'s' if days > 1 else ''}, 1 s steps, no damping)"
    sv = dict(PAPER, theta_start=1e-5, eta_start=2e-5, phi_start=1e-4, delta_start=1e-7)
    t, y = run_fmu(fmu, sv, days * 86400.0, 1.0)
    exp = _alias(_eig_hz(assemble("single", PAPER)), 1.0)
    w = 6000
    first, last = fit_sinusoids(y[:w], 1.0, exp), fit_sinusoids(y[-w:], 1.0, exp)
    lin = assemble("single", PAPER)
    omega = 2 * np.pi * _eig_hz(lin)
    # modal energy ~ omega^2 A^2 in the channel where each line is largest
    e1 = sum((omega[k] * first.amplitudes[k].max()) ** 2 for k in range(4))
    e2 = sum((omega[k] * last.amplitudes[k].max()) ** 2 for k in range(4))
    rep.add(case, "energy at the end / energy at the start (from the lines' amplitudes)", 1.0, e2 / e1, 1e-9)


def run_validation(fmu_dir="build", report_dir="validation/report", quick=False, build=True) -> Report:
    """Run every case; write ``report_dir/report.md`` with its figures; return the report."""
    fmu_dir, out = Path(fmu_dir), Path(report_dir)
    out.mkdir(parents=True, exist_ok=True)
    if build or not all((fmu_dir / f"{n}.fmu").exists() for n in FMU_NAMES.values()):
        build_fmus(fmu_dir)
    single, double = fmu_dir / "SinglePendulum.fmu", fmu_dir / "DoublePendulum.fmu"
    rep = Report()
    if quick:
        rep.text.append("Run with --quick: shorter records, a smaller misalignment grid and a 1-day "
                        "long run instead of 3 days; every case is still run.")
    case_single_ideal(rep, single)
    case_misalignment_sweep(rep, single, quick, out)
    case_nonlinear(rep, single, quick)
    case_paper_1dof(rep, single, out)
    case_double(rep, double, quick, out)
    case_steps_and_inputs(rep, single)
    case_long_run(rep, single, quick)
    rep.document(out).write(out)
    return rep
