"""The main job: build the FMUs, print the eigenfrequency tables, check the FMUs with fmpy, replay
the paper's 1-DoF story on the bundled record (peterfmu.story)."""
from __future__ import annotations

from pathlib import Path

from .build import FMU_NAMES, build_fmus
from .cli import _fmt_modes
from .fmusim import measure_lines, run_fmu
from .model import assemble
from .modes import closed_forms, normal_modes
from .parameters import Values

PAPER_ANGLES = {"theta0": 0.036, "eta0": -0.0084}
"""Misalignment the seed paper fits to its 1-DoF data [rad]."""


def run_demo(out="build") -> int:
    out = Path(out)
    for f in build_fmus(out):
        print(f"wrote {f}")
    from .native import bench_native, build_native, build_native3
    for f in build_native(out / "native") + build_native3(out / "native" / "fmi3"):
        print(f"wrote {f}")
    print("\n== SinglePendulum, ideal (no misalignment) ==")
    print(_fmt_modes(normal_modes(assemble("single"))))
    cf = closed_forms(Values("single").values)
    print("closed forms: " + ", ".join(f"{k} {v:.6g} Hz" for k, v in cf.items()))
    print("note: the paper quotes a bounce at 8.8 Hz; its own kappa_b and m give "
          f"{cf['bounce']:.3f} Hz")
    for paper in (True, False):
        conv = "seed paper eq. (1)" if paper else "consistent linearization"
        modes = normal_modes(assemble("single", dict(PAPER_ANGLES, paper_eq1=paper)))
        split = (modes[2].frequency_hz - modes[1].frequency_hz) * 1e3
        print(f"\n== SinglePendulum, theta0 = 36 mrad, eta0 = -8.4 mrad, {conv}: "
              f"swing split {split:.4g} mHz ==")
        print(_fmt_modes(modes))
    print("\n== DoublePendulum (crossbar released) ==")
    print(_fmt_modes(normal_modes(assemble("double"))))

    failures = 0
    print("\n== FMU check: fmpy runs, lines estimated from the outputs vs the eigenproblem ==")
    start = {"theta_start": 1e-5, "eta_start": 2e-5, "phi_start": 1e-4, "delta_start": 1e-7}
    for model in ("single", "double"):
        expected = [m.frequency_hz for m in normal_modes(assemble(model))]
        if model == "single":  # the ideal swing doublet is degenerate: one line
            expected = [expected[0], expected[1], expected[3]]
        sv = dict(start)
        if model == "double":
            sv.update({"a_phi_start": 1e-4, "a_theta_start": 1e-6, "a_delta_start": 1e-8})
        t, y = run_fmu(out / f"{FMU_NAMES[model]}.fmu", sv, stop_time=2000.0, step=0.04)
        chk = measure_lines(y, 25.0, expected)
        fit_ok = chk.relative_residual < 1e-9
        failures += not fit_ok
        print(f"  {FMU_NAMES[model]}: the fitted lines leave {chk.relative_residual:.1e} of the record "
              f"unexplained ({'ok' if fit_ok else 'FAIL'}, tolerance 1e-9)")
        for e, m, r in zip(chk.expected_hz, chk.measured_hz, chk.relative_error):
            ok = abs(r) < 1e-8
            failures += not ok
            print(f"  {FMU_NAMES[model]:<15} expected {e:.10g} Hz  measured {m:.10g} Hz  "
                  f"rel. error {r:+.1e}  {'ok' if ok else 'FAIL'} (tolerance 1e-8)")
    print("\nFMU check:", "all lines within 1e-8" if not failures else f"{failures} line(s) off")

    for model in ("single", "double"):
        b = bench_native(model, steps=1_000_000)
        print(f"native {FMU_NAMES[model]} from a C host: {b['steps_per_second'] / 1e6:.1f} M steps/s")

    print("\n== Closed loop: build/closed_loop.ssp run by fmpy and by libcosim ==")
    from .cli import main as cli_main
    cli_main(["cosim", "--ssp", str(out / "closed_loop.ssp"), "--stop-time", "120"])

    from .validate import run_validation
    print("\n== Validation suite (peterfmu validate): the FMUs through fmpy vs the analytic model ==")
    rep = run_validation(out, "validation/report", quick=False, build=False)
    for r in rep.failures:
        print(f"  FAIL {r.case}: {r.quantity}: expected {r.expected:.10g}, measured {r.measured:.10g}")
    print(f"  {len(rep.rows) - len(rep.failures)} of {len(rep.rows)} rows pass; report: validation/report/report.md")

    from .story import DATA, replay
    print(f"\n== The paper's 1-DoF story on bundled data ({DATA.name}, see peterfmu.story) ==")
    story = replay(DATA, "validation/report/story")
    failures += sum(not ok for _, ok in story["checks"])
    return 1 if failures or rep.failures else 0
