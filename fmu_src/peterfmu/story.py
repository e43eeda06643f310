"""The seed paper's 1-DoF story replayed on bundled synthetic data.

The paper's ideal model could not explain its 1-DoF record: a swing doublet (0.558/0.572 Hz) whose
Lissajous figure is tilted by about 13 degrees, the torsion channel showing the swing frequencies,
and the doublet in z. With its eq. (1) a misalignment of ~36/-8.4 mrad explained all three. In a
consistent rigid-body model that misalignment barely splits the swing (0.008 mHz), so the bundled
record is made by a mechanism that produces, in a consistent model, exactly the channel pattern eq.
(1) predicts at the paper's angles (so that eq. (1) explains it as it explained the paper's data):

* ``swing_anisotropy``: the swing stiffness 5.22 % larger along -13.14 deg (an anisotropic clamp):
  the tilted doublet split by 14.7 mHz, eq. (1)'s split and tilt at 36/-8.4 mrad;
* ``lever_coupling``: the phi readout sees 11.73 rad/m of x and -2.24 rad/m of y (an optical lever
  off axis): phi shows the upper swing line at 12.25 rad per metre of x, eq. (1)'s value, and the
  lower one at 0.5 rad/m (eq. (1): none);
* ``sensor_crosstalk``: a sensor frame tilted by -17.1 / 34.0 urad about x / y: z sees the lower
  swing line at 2.5e-5 of y, eq. (1)'s value, and the upper one at 3e-5 of x (eq. (1): none).

So eq. (1) with a misalignment explains the doublet, its tilt, phi at the upper and z at the lower
line, and leaves a little for a readout effect; the consistent model needs all three.

The record (2 h at 2 Hz, six channels, float32 HDF5, ~0.4 MB) is regenerated bit for bit by
:func:`write_story` from :data:`RECIPE` (tested).
"""
from __future__ import annotations

import math
from pathlib import Path

DATA = Path(__file__).resolve().parents[2] / "validation" / "data" / "paper_story.h5"
"""The bundled record (in the checkout: validation/data/paper_story.h5)."""

RECIPE = dict(
    effects=("swing_anisotropy", "lever_coupling", "sensor_crosstalk"),
    values=dict(aniso_eps=0.0522, aniso_alpha=math.radians(-13.14), lever_kx=11.728, lever_ky=-2.2373,
                xtalk_rx=-1.707e-5, xtalk_ry=3.398e-5,
                theta_start=3e-5, eta_start=-2e-5, phi_start=2e-4, theta_dot_start=4e-5),
    duration=7200.0, fs=2.0, seed=2024,
    force_asd=(3e-11, 3e-11, 1e-12, 1e-14, 1e-14, 1e-14),
)
"""How the bundled record is made: hidden effects and their values, initial motion [rad, rad/s],
length [s], rate [Hz], seed, white force/torque noise [N, N m per sqrt(Hz)]."""


def story_record():
    """The bundled record's synthetic source (:class:`peterfmu.synth.Synthetic`)."""
    from .effects import resolve
    from .synth import synthesize
    r = RECIPE
    return synthesize("single", dict(r["values"]), resolve(r["effects"]), duration=r["duration"], fs=r["fs"],
                      seed=r["seed"], force_asd=r["force_asd"])


def write_story(path=DATA) -> Path:
    """(Re)write the bundled record: float32 channels, so it stays small (7 significant digits,
    far below the record's sensor noise)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    story_record().to_hdf5(path, dtype="float32")
    return path


def replay(path=DATA, report="validation/report/story", workers=None, say=print) -> dict:
    """The story: the ideal model against the record (where it fails), then the diagnosis in the
    consistent model and under the paper's eq. (1), each with a report, and the checks of
    :func:`story_checks`. Returns the three results and the checks."""
    from .diagnose import diagnose, format_diagnosis
    from .exact import Problem
    from .measurement import read_measurement
    from .report import write_diagnosis_report
    from .residuals import compare_fit

    m = read_measurement(path)
    report = Path(report)
    pb = Problem(m, threads=workers)
    ideal = compare_fit(pb, pb.fit())
    say(f"ideal model: error {ideal.error:.3g}; where it fails:")
    for u in ideal.unexplained:
        say(f"  {u['frequency_hz']:9.5f} Hz  {','.join(u['channels']):<16} {u['kind']}")
    out = {"ideal": ideal, "lines": pb.lines}
    for label, overrides in (("consistent", {}), ("paper_eq1", {"paper_eq1": True})):
        say(f"\n-- diagnosis, {'the consistent model' if not overrides else 'the paper eq. (1)'} --")
        d = diagnose(m, overrides=overrides, workers=workers)
        say(format_diagnosis(d))
        say(f"report: {write_diagnosis_report(d, report / label)}")
        out[label] = d
    out["checks"] = story_checks(out["ideal"], out["lines"], out["consistent"], out["paper_eq1"])
    say("\n-- the story, checked --")
    for text, ok in out["checks"]:
        say(f"  {'ok  ' if ok else 'FAIL'} {text}")
    return out


def story_checks(ideal, lines, consistent, paper):
    """What the replay must show, as (statement, holds) pairs: ``ideal`` is the ideal model's
    comparison, ``lines`` the record's lines, ``consistent`` and ``paper`` the two diagnoses."""
    swing = [ln for ln in lines if 0.3 < ln.frequency_hz < 1.0]
    failed = {c for u in ideal.unexplained if 0.3 < u["frequency_hz"] < 1.0 for c in u["channels"]}
    checks = [("the data show a swing doublet", len(swing) == 2),
              ("the data show the swing in z and phi", all({"z", "phi"} <= set(ln.channels) for ln in swing)),
              ("the ideal model leaves the doublet unexplained",
               sum(1 for u in ideal.unexplained if 0.3 < u["frequency_hz"] < 1.0) >= 1),
              ("the ideal model fails the swing in z and in phi", {"z", "phi"} <= failed)]
    mis = next((s for s in paper.selected if s.name == "misalignment"), None)
    checks.append(("under eq. (1) the diagnosis selects misalignment", mis is not None))
    if mis is not None:
        t0, e0 = abs(mis.parameters["theta0"]), abs(mis.parameters["eta0"])
        checks.append((f"with angles of the paper's size: |theta0| = {t0 * 1e3:.1f} mrad (paper 36), "
                       f"|eta0| = {e0 * 1e3:.1f} mrad (paper 8.4)", 0.025 < t0 < 0.05 and 0.004 < e0 < 0.015))
    cons = [s.name for s in consistent.selected]
    checks.append((f"the consistent model selects {', '.join(RECIPE['effects'])} (selected: {', '.join(cons)})",
                   set(RECIPE["effects"]) <= set(cons)))
    alone = next(c for c in consistent.candidates if c.name == "misalignment")
    checks.append((f"in the consistent model misalignment is not selected and, alone, leaves the doublet "
                   f"unexplained (error {alone.error:.3g}, baseline {consistent.baseline.error:.3g}; still "
                   f"unexplained: {', '.join(f'{f:.4g} Hz' for f in alone.unexplained) or 'nothing'})",
                   "misalignment" not in cons and any(0.3 < f < 1.0 for f in alone.unexplained)))
    for label, d in (("consistent", consistent), ("eq. (1)", paper)):
        errs = [d.baseline.error] + [s.error for s in d.selected]
        checks.append((f"{label}: the error falls step by step " + " -> ".join(f"{e:.3g}" for e in errs),
                       len(errs) > 1 and all(b < a for a, b in zip(errs, errs[1:]))))
    return checks
