"""The ``peterfmu`` command.

Every user mistake (unknown parameter, value out of range, missing file) ends
with one line on stderr that names the thing, its value and what is allowed,
and exit status 2; never a traceback.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

# the model's matrices are tiny: threaded BLAS only makes the parallel candidate fits fight
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402 (after the BLAS settings above)

from .parameters import ParameterError, Values, parse_assignment, table

EXIT_USAGE = 2


class UserError(Exception):
    """A mistake in the command line or the input files (printed without traceback)."""


def _values(args, model=None) -> Values:
    model = model or args.model
    overrides = dict(parse_assignment(s, model) for s in (args.set or []))
    if getattr(args, "paper_eq1", False):
        overrides["paper_eq1"] = True
    return Values(model, overrides)


def _add_model_args(p, models=("single", "double")):
    p.add_argument("--model", choices=models, default="single", help="1 soft DoF (single) or 2 soft DoF (double)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE",
                   help="override a parameter of the table (repeatable), e.g. --set theta0=0.036")
    p.add_argument("--paper-eq1", action="store_true", help="use the seed paper's eq. (1) (default: consistent)")


def _fmt_modes(modes) -> str:
    from .model import OUTPUTS
    head = f"{'f [Hz]':>14}  {'mode':<18} {'tilt':>7}  " + " ".join(f"{o:>6}" for o in OUTPUTS)
    lines = [head, "-" * len(head)]
    for m in modes:
        tilt = f"{m.tilt_deg:7.2f}" if m.tilt_deg is not None else " " * 7
        chans = " ".join(f"{m.channels[o]:6.3f}" for o in OUTPUTS)
        lines.append(f"{m.frequency_hz:14.9g}  {m.name:<18} {tilt}  {chans}")
    return "\n".join(lines)


def cmd_modes(args) -> int:
    """Print the normal modes: frequency, name, swing tilt and relative amplitude per channel."""
    from .model import assemble
    from .modes import closed_forms, normal_modes

    values = _values(args)
    lin = assemble(args.model, values)
    modes = normal_modes(lin)
    if args.json:
        out = {"model": args.model, "convention": "paper_eq1" if values["paper_eq1"] else "consistent",
               "modes": [m.as_dict() for m in modes]}
        if args.model == "single":
            out["closed_forms_hz"] = closed_forms(values.values)
        print(json.dumps(out, indent=1))
        return 0
    conv = "the seed paper's eq. (1)" if values["paper_eq1"] else "consistent linearization"
    print(f"{args.model} model, {conv}; channel columns: amplitude of each observable in the mode, "
          "x, y, z as angles seen from P1, relative to the mode's largest")
    print(_fmt_modes(modes))
    if args.model == "single":
        cf = closed_forms(values.values)
        print("closed forms (ideal pendulum): " + ", ".join(f"{k} {v:.9g} Hz" for k, v in cf.items()))
    return 0


def params_markdown() -> str:
    """The whole parameter table as Markdown (the README's copy is checked against it)."""
    from .parameters import PARAMETERS

    lines = ["| name | default | unit | allowed | models | description | source |",
             "|---|---|---|---|---|---|---|"]
    for p in PARAMETERS.values():
        default = p.derived if p.derived else p.default
        lines.append(f"| `{p.name}` | {default} | {p.unit} | {p.allowed()} | {', '.join(p.models)} | "
                     f"{p.description} | {p.source} |")
    return "\n".join(lines)


def cmd_params(args) -> int:
    """Print the parameter table (all models, as Markdown, with --markdown)."""
    if args.markdown:
        print(params_markdown())
        return 0
    rows = table(args.model)
    for p in rows:
        default = p.derived if p.derived else p.default
        print(f"{p.name:<16} {default!s:<12} {p.unit:<9} {p.allowed():<24} {p.description}")
    return 0


def _build_start(args) -> dict:
    """``build --set``: each NAME=VALUE read against the first model built that has NAME (the
    table's rows and the effects' parameters; build_fmus then checks each model's values)."""
    from .effects import resolve
    extra = tuple(r for e in resolve(args.effect or (), args.effect_file or ()) for r in e.params)
    out = {}
    for text in args.set or []:
        errors = []
        for model in args.models:
            try:
                name, value = parse_assignment(text, model, extra)
            except ParameterError as e:
                errors.append(e)
                continue
            out[name] = value
            break
        else:
            raise errors[0]
    return out


def cmd_build(args) -> int:
    """Build the FMUs into --out."""
    from pathlib import Path

    from .build import build_fmus

    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise UserError(f"--out {args.out!r} is an existing file: allowed a folder (created if missing)")
    if args.native:  # (refused before anything is built)
        from .native import check_native
        try:
            check_native(args.effect or ())
        except ValueError as err:
            raise UserError(f"--native: {err}") from None
    start = _build_start(args)

    for f in build_fmus(args.out, models=args.models, effects=args.effect or (), effect_files=args.effect_file or (),
                        start=start):
        print(f"wrote {f}")
    if args.native:
        from .effects import resolve
        from .native import build_native, build_native3
        try:
            effects = resolve(args.effect or ())
            native = build_native(Path(args.out) / "native", models=args.models, effects=effects, start=start)
            native += build_native3(Path(args.out) / "native" / "fmi3", models=args.models, effects=effects,
                                    start=start)
        except ValueError as err:
            raise UserError(str(err)) from None
        for f in native:
            print(f"wrote {f}")
    return 0


def cmd_fit_crossbar(args) -> int:
    """Refit the crossbar parameters to the paper's 2-DoF peaks and compare with the table."""
    from .crossbar_fit import fit_crossbar
    from .parameters import PARAMETERS

    fit = fit_crossbar()
    if args.json:
        print(json.dumps(fit.as_dict(), indent=1))
        return 0
    print("crossbar fit to the seed paper's 2-DoF peaks (fixed: a_arm, a_l1, a_kappa_b; I11 = I22 = 0.55 I33)")
    for line, f in fit.frequencies_hz.items():
        print(f"  {line:<20} model {f:.6g} Hz  (rel. error {fit.relative_error[line]:+.1e})")
    for name, value in fit.parameters.items():
        print(f"  {name:<10} = {value:.6g} {PARAMETERS[name].unit:<8} (table default {PARAMETERS[name].default:g})")
    return 0


def cmd_validate(args) -> int:
    """Run the validation suite on the FMUs; exit 1 if a case fails its tolerance."""
    from .validate import run_validation

    rep = run_validation(args.fmu_dir, args.report, quick=args.quick, build=not args.no_build)
    for r in rep.rows:
        mark = "ok  " if r.passed else "FAIL"
        print(f"{mark} {r.case}: {r.quantity}: expected {r.expected:.10g}, measured {r.measured:.10g}")
    print(f"{len(rep.rows) - len(rep.failures)} passed, {len(rep.failures)} failed; report: "
          f"{args.report}/report.md and index.html")
    return 1 if rep.failures else 0


def cmd_cosim(args) -> int:
    """Run the closed-loop SSP with fmpy and/or libcosim; compare with each other and with theory."""
    from pathlib import Path

    from .cosim import closed_loop_reference, run_fmpy, run_libcosim

    ssp = Path(args.ssp)
    if not ssp.is_file():
        raise UserError(f"SSP file {str(ssp)!r} does not exist: run 'peterfmu build' first (it writes "
                        "build/closed_loop.ssp and build/closed_loop_double.ssp)")
    if not (args.stop_time > 0 and args.step > 0):
        raise UserError(f"--stop-time {args.stop_time!r} and --step {args.step!r}: allowed positive numbers")
    model = "double" if "double" in ssp.stem else "single"
    runs = {}
    if args.host in ("fmpy", "both"):
        runs["fmpy"] = run_fmpy(ssp, args.stop_time, args.step)
    if args.host in ("libcosim", "both"):
        try:
            runs["libcosim"] = run_libcosim(ssp, args.stop_time, args.step)
        except ImportError:
            raise UserError("libcosim host: libcosimpy is not installed (pip install 'peterfmu[cosim]')") from None
    ref = closed_loop_reference(model, stop_time=args.stop_time, step=args.step)
    for host, (t, rec) in runs.items():
        worst = max(np.max(np.abs(rec[k] - ref[1][k])) / max(np.max(np.abs(ref[1][k])), 1e-300) for k in rec)
        print(f"{host:<9} {len(t)} samples, max deviation from the matrix-and-law reference: {worst:.2e}")
    if len(runs) == 2:
        (t1, a), (t2, b) = runs.values()
        worst = max(np.max(np.abs(a[k] - b[k])) / max(np.max(np.abs(a[k])), 1e-300) for k in a)
        print(f"fmpy vs libcosim: max relative difference {worst:.2e}")
    if args.out:
        t, rec = next(iter(runs.values()))
        names = list(rec)
        np.savetxt(args.out, np.column_stack([t] + [rec[n] for n in names]), delimiter=",",
                   header=",".join(["time"] + names), comments="")
        print(f"wrote {args.out}")
    return 0


def _measurement(args):
    """The record of ``args.data``; what was done to it (gaps segmented) said on stderr."""
    from .measurement import read_measurement
    m = read_measurement(args.data, gaps=args.gaps)
    if not getattr(args, "quiet", False):
        for note in m.notes:
            print(f"peterfmu {args.command}: note: {note}", file=sys.stderr)
    return m


def _overrides(args, effects=None):
    """--set (table rows and the effects' own: of ``effects``, or of every effect known) and
    --paper-eq1 as a dict."""
    from .effects import resolve, user_rows
    extra = user_rows() if effects is None else tuple(r for e in resolve(effects) for r in e.params)
    out = dict(parse_assignment(s, args.model, extra) for s in (args.set or []))
    if getattr(args, "paper_eq1", False):
        out["paper_eq1"] = True
    return out


def _load_effect_files(args):
    from .effects import load_effect_file
    for f in getattr(args, "effect_file", None) or ():
        load_effect_file(f)


def _progress(args):
    if getattr(args, "quiet", False):
        return None
    return lambda line: print(line, file=sys.stderr, flush=True)


def _report_folder(args):
    """A bad --report folder is refused before the work, not after it."""
    if getattr(args, "report", None):
        from .report import _check_folder
        _check_folder(args.report)


def _noise(args, m):
    from .exact import NoiseSpec
    return NoiseSpec.parse(getattr(args, "noise", None), m.fs, m.duration)


def _problem(args, effects=()):
    from .exact import Problem
    m = _measurement(args)
    return Problem(m, args.model, _overrides(args, effects), _noise(args, m), threads=getattr(args, "workers", None),
                   segment_s=args.segment)


def cmd_compare(args) -> int:
    """The model (with --effect ... at their --set values) fitted to a record (its noise levels) and
    compared with it."""
    from .residuals import compare_fit

    _load_effect_files(args)
    _report_folder(args)
    effects = tuple(args.effect or ())
    pb = _problem(args, effects)
    fit = pb.fit(effects)
    cmp = compare_fit(pb, fit)
    if args.report:
        from .report import write_compare_report
        path = write_compare_report(pb, cmp, args.report)
        print(f"wrote {path} and index.html", file=sys.stderr)
    if args.json:
        print(json.dumps({"effects": list(effects), "loglike": fit.loglike,
                          "parameters": {k: float(v) for k, v in fit.parameters.items()},
                          "noise": fit.levels, **cmp.as_json()}))
        return 0
    from .report import lines_table, breakdown
    print(f"error {cmp.error:.4g}  (about 1: the model explains the record to its noise); log L {fit.loglike:.10g}")
    print("\n".join(lines_table(cmp)))
    print("\nerror per channel:")
    print("\n".join(breakdown(cmp)))
    return 0


def cmd_diagnose(args) -> int:
    """Which effects does the record need? (forward selection, see peterfmu.diagnose)"""
    from .diagnose import diagnose, format_diagnosis

    _load_effect_files(args)
    _report_folder(args)
    m = _measurement(args)
    d = diagnose(m, args.model, _overrides(args, None), names=args.candidate, progress=_progress(args),
                 workers=args.workers, noise=_noise(args, m), segment_s=args.segment)
    if args.report:
        from .report import write_diagnosis_report
        path = write_diagnosis_report(d, args.report)
        print(f"wrote {path} and index.html", file=sys.stderr)
    print(json.dumps(d.as_json()) if args.json else format_diagnosis(d))
    return 0


def cmd_fit(args) -> int:
    """Estimates, standard errors and correlations of the chosen effects' parameters."""
    from .fitting import fit

    _load_effect_files(args)
    _report_folder(args)
    effects = tuple(args.effect or ())
    pb = _problem(args, effects)
    res = fit(pb.m, effects, tuple(args.param or ()), args.model, problem=pb)
    if args.report:
        from .report import write_fit_report
        path = write_fit_report(pb, res, res.comparison, args.report)
        print(f"wrote {path} and index.html", file=sys.stderr)
    if args.json:
        print(json.dumps(res.as_json()))
        return 0
    print(f"error {res.error:.4g}; log L {res.loglike:.10g}")
    print(f"{'parameter':<14}{'estimate':>18}{'sigma':>12}{'sandwich':>12}")
    for n in res.names:
        print(f"{n:<14}{res.values[n]:>18.10g}{res.errors[n]:>12.3g}{res.sandwich.get(n, float('nan')):>12.3g}")
    if res.unconstrained:
        print("not constrained by this record: " + ", ".join(res.unconstrained))
    if res.flat:
        from .exact import describe_flat
        print("  " + describe_flat(res.flat))
    if res.held:
        print("at a bound of its range (no sigma): " + ", ".join(res.held))
    if len(res.names) > 1:
        print("correlation:")
        for n, row in zip(res.names, res.correlation):
            print(f"  {n:<12}" + " ".join(f"{c:7.3f}" for c in row))
    print("innovations (white with unit variance where the model explains the record):")
    for c, w in res.whiteness.items():
        print(f"  {c:<6} variance {w['variance']:.4g}  Ljung-Box {w['ljung_box']:.4g}  p {w['p_value']:.3g}")
    return 0


def cmd_synth(args) -> int:
    """A synthetic record of the model with hidden effects (CSV or HDF5 by the suffix)."""
    from .effects import resolve
    from .model import OUTPUTS
    from .synth import synthesize

    _load_effect_files(args)
    effects = tuple(args.effect or ())
    chans = [c.strip() for c in args.channels.split(",")] if args.channels is not None else list(OUTPUTS)
    bad = [c for c in chans if c not in OUTPUTS]
    if bad:
        raise UserError(f"--channels {args.channels!r}: {', '.join(map(repr, bad))} unknown; allowed a comma-separated "
                        "list of " + ", ".join(OUTPUTS))
    twice = sorted({c for c in chans if chans.count(c) > 1})
    if twice:
        raise UserError(f"--channels {', '.join(twice)} given twice: allowed each of " + ", ".join(OUTPUTS) + " once")
    syn = synthesize(args.model, _overrides(args, effects), resolve(effects), duration=args.duration, fs=args.fs,
                     seed=args.seed, **({"force_asd": tuple(args.force_asd)} if args.force_asd else {}),
                     **({"sensor_asd": tuple(args.sensor_asd)} if args.sensor_asd else {}))
    if args.out.endswith((".h5", ".hdf5")):
        syn.to_hdf5(args.out, chans)
    else:
        syn.to_csv(args.out, chans)
    print(f"wrote {args.out}: {len(syn.time)} samples of {', '.join(chans)}", file=sys.stderr)
    return 0


def _campaign_options(args, effects=None):
    from .campaign import Options
    _load_effect_files(args)
    return Options(model=args.model, overrides=tuple(sorted(_overrides(args, effects).items())), noise=args.noise,
                   candidates=tuple(getattr(args, "candidate", None) or ()), max_steps=getattr(args, "max_steps", 4),
                   gaps=args.gaps, segment_s=args.segment,
                   effect_files=tuple(os.path.abspath(f) for f in getattr(args, "effect_file", None) or ()))


def _numbers(text, label):
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"{label} {text!r}: allowed a comma-separated list of numbers") from None
    if not vals:
        raise UserError(f"{label} {text!r}: allowed a comma-separated list of one or more numbers")
    return vals


def cmd_campaign(args) -> int:
    """Many records (or synthetic ones) on Dask: diagnose, a joint fit, calibrate, detectability."""
    from pathlib import Path

    from . import campaign as cp
    say = _progress(args) or (lambda s: None)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(f"--out {args.out!r}: cannot create the folder ({err.strerror})") from None
    if getattr(args, "workers", None) is not None and args.workers < 1:
        raise UserError(f"--workers {args.workers}: allowed 1 or more")
    try:
        what = args.campaign_command
        if what == "diagnose":
            opts = _campaign_options(args)
            with cp.engine(args.scheduler, args.workers, args.serial, say) as run:
                res = cp.diagnose_campaign(args.records, out, opts, run, args.resume, say, args.quiet)
            if args.json:
                print(json.dumps({"rows": res.rows, "files": [str(f) for f in res.files]}, default=cp._jsonable))
                return 0
            print(f"{'record':<28} {'status':<7} {'selected':<30} error")
            for r in res.rows:
                if r["status"] == "ok":
                    print(f"{r['record'][-28:]:<28} {'ok':<7} {r['selected'] or '-':<30} "
                          f"{r['baseline_error']:.4g} -> {r['final_error']:.4g}")
                else:
                    print(f"{r['record'][-28:]:<28} failed  {r['message']}")
            print("wrote " + ", ".join(str(f) for f in res.files) + f" and {out / 'records'}/"
                  + (f" ({res.resumed} records resumed)" if res.resumed else ""))
            return 0
        if what == "fit":
            shared = tuple(n.strip() for n in args.shared.split(",") if n.strip())
            opts = _campaign_options(args, tuple(args.effect or ()) or None)
            with cp.engine(args.scheduler, args.workers, args.serial, say) as run:
                jf = cp.joint_fit(args.joint, shared, opts, tuple(args.effect or ()), run, say, quiet=args.quiet)
            (out / "joint_fit.json").write_text(json.dumps(jf.as_json(), indent=1, default=cp._jsonable))
            files = cp.write_table(jf.records, out, "joint_fit_records")
            if args.json:
                print(json.dumps(jf.as_json(), default=cp._jsonable))
                return 0
            ok = sum(r["status"] == "ok" for r in jf.records)
            print(f"joint fit over {ok} of {len(jf.records)} records ({jf.iterations} Newton iterations); "
                  f"sum log L {jf.loglike:.10g}")
            print(f"{'parameter':<14}{'joint estimate':>18}{'sigma':>12}")
            for n in jf.names:
                print(f"{n:<14}{jf.values[n]:>18.10g}{jf.sigmas[n]:>12.3g}")
            print(f"one value for all records against one per record: LR {jf.lr_consistency:.4g} on {jf.dof} "
                  f"degrees of freedom, p = {jf.p_consistency:.3g}")
            for r in jf.records:
                if r["status"] != "ok":
                    print(f"  {r['record']}: failed: {r['message']}")
            print(f"wrote {out / 'joint_fit.json'}, " + ", ".join(str(f) for f in files))
            return 0
        if what == "calibrate":
            opts = _campaign_options(args)
            with cp.engine(args.scheduler, args.workers, args.serial, say) as run:
                cal = cp.calibrate(args.record, args.n, opts, run, args.seed, say, args.quiet)
            (out / "calibration.json").write_text(json.dumps(cal.as_json(), indent=1, default=cp._jsonable))
            png = cp.plot_calibration(cal, out)
            if args.json:
                print(json.dumps(cal.as_json(), default=cp._jsonable))
                return 0
            print(f"{'step':>4} {'candidate':<20} {'LR':>10} {'threshold':>10} {'p (bootstrap)':>14}")
            for s in cal.steps:
                print(f"{s['step']:>4} {s['name']:<20} {s['lr']:>10.4g} {s['threshold']:>10.4g} {s['p_value']:>14.3g}"
                      f"  {'selected' if s['selected'] else 'not selected'}")
            print(f"false-positive rate of the rule under the fitted model: {cal.false_positive_rate:.3g} "
                  f"(stated {cal.stated_rate:g} +- {cal.binomial_sigma:.2g} binomial over {cal.n} records)")
            print(f"{'candidate':<20} {'threshold':>10} {'median LR':>10} {'90 %':>8} {'99 %':>8} {'above':>6}")
            for name, v in cal.null.items():
                f = lambda x: f"{x:.3g}" if x is not None else "-"  # noqa: E731
                print(f"{name:<20} {v['threshold']:>10.4g} {f(v['median']):>10} {f(v['q90']):>8} {f(v['q99']):>8} "
                      f"{f(v['above_threshold']):>6}")
            if cal.failed:
                print(f"{len(cal.failed)} bootstrap records failed: " + "; ".join(f"seed {x['seed']}: {x['message']}"
                                                                            for x in cal.failed[:3]))
            print(f"wrote {out / 'calibration.json'}, {png}")
            return 0
        if what == "detectability":
            opts = _campaign_options(args, (args.effect,))
            sizes = _numbers(args.sizes, "--sizes")
            durs = _numbers(args.durations, "--durations")
            rates = _numbers(args.rates, "--rates")
            with cp.engine(args.scheduler, args.workers, args.serial, say) as run:
                rows = cp.detectability(args.effect, sizes, durs, rates, args.seeds, opts, args.param, run, say,
                                        args.quiet)
            files = cp.write_table(rows, out, "detectability") + [cp.plot_detectability(rows, out)]
            if args.json:
                print(json.dumps(rows, default=cp._jsonable))
                return 0
            print(f"{rows[0]['param']:>12} {'length [s]':>11} {'rate [Hz]':>9} {'P(detect)':>9} {'sigma':>10} "
                  f"{'rms error':>10}")
            for r in rows:
                print(f"{r['size']:>12.4g} {r['duration_s']:>11.6g} {r['fs_hz']:>9.4g} {r['detection_probability']:>9.3g} "
                      f"{r['sigma_median']:>10.3g} {r['rms_error']:>10.3g}" + (f"  ({r['failed']} failed)" if r["failed"] else ""))
            print("wrote " + ", ".join(str(f) for f in files))
            return 0
    except cp.CampaignError as err:
        raise UserError(str(err)) from None
    raise UserError(f"campaign {args.campaign_command!r}: allowed diagnose, fit, calibrate, detectability")


def cmd_bench(args) -> int:
    """Benchmarks as ratios to same-run floors (peterfmu.bench); reports, never fails on timing."""
    import json
    from pathlib import Path

    from .bench import SECTIONS, bench

    sections = args.only or list(SECTIONS)
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        raise UserError(f"--only {bad[0]!r}: allowed " + ", ".join(SECTIONS))
    say = (lambda s: print(s, file=sys.stderr)) if args.json else print
    result = bench(quick=args.quick, sections=sections, progress=say)
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    if args.json:
        print(json.dumps(result))
    return 0


def cmd_demo(args) -> int:
    """The main job: build the FMUs, print the eigenfrequency tables, check the FMU against them."""
    from .demo import run_demo

    return run_demo(args.out)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="peterfmu", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("modes", help="eigenfrequencies, mode names and channel amplitudes")
    _add_model_args(p)
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_modes)

    p = sub.add_parser("params", help="the parameter table")
    p.add_argument("--model", choices=("single", "double"), default="single")
    p.add_argument("--markdown", action="store_true")
    p.set_defaults(func=cmd_params)

    p = sub.add_parser("build", help="build SinglePendulum.fmu and DoublePendulum.fmu")
    p.add_argument("--out", default="build", help="destination folder (default build/)")
    p.add_argument("--models", nargs="+", choices=("single", "double"), default=["single", "double"])
    p.add_argument("--effect", action="append", help="effect built into the FMUs (repeatable)")
    p.add_argument("--effect-file", action="append", help="a Python file defining an Effect subclass")
    p.add_argument("--set", action="append", metavar="NAME=VALUE",
                   help="start value of a parameter in the FMUs built (repeatable), e.g. --set kappa_t=2.2e-8")
    p.add_argument("--native", action="store_true",
                   help="also compile native C FMUs into OUT/native/ (FMI 2.0 ME+CS) and OUT/native/fmi3/ (FMI 3.0 CS)")
    p.set_defaults(func=cmd_build)

    p = sub.add_parser("validate", help="the FMUs run by fmpy against the analytic eigenfrequencies")
    p.add_argument("--fmu-dir", default="build", help="where the FMUs are (built there first)")
    p.add_argument("--report", default="validation/report", help="report folder (report.md + PNG, index.html)")
    p.add_argument("--quick", action="store_true", help="shorter records, same cases (CI)")
    p.add_argument("--no-build", action="store_true", help="take the FMUs in --fmu-dir as they are")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("cosim", help="run the closed-loop SSP with fmpy and libcosim")
    p.add_argument("--ssp", default="build/closed_loop.ssp")
    p.add_argument("--host", choices=("fmpy", "libcosim", "both"), default="both")
    p.add_argument("--stop-time", type=float, default=300.0)
    p.add_argument("--step", type=float, default=0.04)
    p.add_argument("--out", help="CSV of the first host's signals")
    p.set_defaults(func=cmd_cosim)

    p = sub.add_parser("fit-crossbar", help="refit the crossbar parameters to the paper's 2-DoF peaks")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_fit_crossbar)

    def data_args(p, effects=True):
        p.add_argument("data", help="measurement: CSV (time + any of x y z theta eta phi) or HDF5")
        _add_model_args(p)
        p.add_argument("--gaps", choices=("segment", "refuse"), default="segment",
                       help="NaN samples: analyse the stretches between them (default) or refuse the file")
        p.add_argument("--segment", type=float, default=None, metavar="SECONDS",
                       help="Welch segment length [s] of the spectra that find the record's lines and score the "
                            "innovations (default: 8 segments over the longest stretch without gaps)")
        p.add_argument("--noise", default="white", metavar="KINDS",
                       help="readout noise of the model: white (default), red (Ornstein-Uhlenbeck states at three "
                            "corners, a 1/f-like floor), drift (a random walk per channel), or red+drift")
        p.add_argument("--effect-file", action="append", help="a Python file defining Effect subclasses")
        if effects:
            p.add_argument("--effect", action="append", help="effect added to the model (repeatable)")

    p = sub.add_parser("compare", help="the model fitted to a measurement: error, where it fails")
    data_args(p)
    p.add_argument("--report", help="folder for report.md, its plots and index.html (interactive)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("diagnose", help="which effects a measurement needs (forward selection)")
    data_args(p, effects=False)
    p.add_argument("--candidate", action="append", help="try only these candidates (default: all)")
    p.add_argument("--workers", type=int, default=None, help="threads for the likelihood's evaluations (default: CPUs)")
    p.add_argument("--report", help="folder for report.md, its plots and index.html (interactive)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_diagnose)

    p = sub.add_parser("fit", help="fit effects' parameters with standard errors and correlations")
    data_args(p)
    p.add_argument("--param", action="append", help="also re-estimate this table parameter (repeatable)")
    p.add_argument("--report", help="folder for report.md, its plots and index.html (interactive)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("synth", help="a synthetic record with hidden effects")
    p.add_argument("out", help="output file: .csv, or .h5/.hdf5")
    _add_model_args(p)
    p.add_argument("--effect", action="append", help="hidden effect (its parameters by --set, repeatable)")
    p.add_argument("--effect-file", action="append", help="a Python file defining Effect subclasses")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--duration", type=float, default=7200.0, help="record length [s]")
    p.add_argument("--fs", type=float, default=25.0, help="sample rate [Hz]")
    p.add_argument("--channels", help="channels written, comma-separated, e.g. x,y,z,eta,phi (default all six)")
    p.add_argument("--force-asd", type=float, nargs=6, metavar="ASD",
                   help="white force/torque noise on F_x F_y F_z tau_x tau_y tau_z [N or N m per sqrt(Hz)] "
                        "(default: peterfmu.synth.DEFAULT_FORCE_ASD, 3e-10 3e-10 3e-9 1e-13 1e-13 1e-13)")
    p.add_argument("--sensor-asd", type=float, nargs=6, metavar="ASD",
                   help="white sensor noise on x y z theta eta phi [m or rad per sqrt(Hz)] "
                        "(default: peterfmu.synth.DEFAULT_SENSOR_ASD, 1e-9 1e-9 1e-9 1e-8 1e-8 1e-8)")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("bench", help="speed of the FMUs, the diagnosis and the readers against same-run floors")
    p.add_argument("--quick", action="store_true", help="small sizes, under a minute (CI)")
    p.add_argument("--only", nargs="+", metavar="SECTION", help="run only these sections")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout (progress on stderr)")
    p.add_argument("--out", help="also write the JSON object to this file")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("campaign", help="many records on Dask: diagnose, a joint fit, calibrate, detectability")
    csub = p.add_subparsers(dest="campaign_command", required=True)

    def campaign_args(q, data=True):
        _add_model_args(q)
        q.add_argument("--out", required=True, help="folder for the tables, plots and per-record results")
        q.add_argument("--scheduler", metavar="ADDRESS",
                       help="a running Dask scheduler (default: $DASK_SCHEDULER_ADDRESS, else a LocalCluster)")
        q.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes (default: the cores)")
        q.add_argument("--serial", action="store_true", help="no Dask: one record after the other in this process")
        q.add_argument("--noise", default="white", metavar="KINDS", help="readout noise of the model (as in diagnose)")
        q.add_argument("--gaps", choices=("segment", "refuse"), default="segment")
        q.add_argument("--segment", type=float, default=None, metavar="SECONDS")
        q.add_argument("--effect-file", action="append", help="a Python file defining Effect subclasses")
        q.add_argument("--json", action="store_true", help="one JSON object on stdout")
        q.add_argument("--quiet", action="store_true", help="no progress on stderr")

    q = csub.add_parser("diagnose", help="every record diagnosed in parallel: one table and plots")
    q.add_argument("records", nargs="+", help="records: paths or globs (quoted) of .csv, .h5, .hdf5")
    campaign_args(q)
    q.add_argument("--candidate", action="append", help="try only these candidates (default: all)")
    q.add_argument("--max-steps", type=int, default=4, help="most effects selected per record")
    q.add_argument("--resume", action="store_true", help="skip the records already done in --out")
    q.set_defaults(func=cmd_campaign)

    q = csub.add_parser("fit", help="one maximum-likelihood fit across records with shared parameters")
    q.add_argument("--joint", nargs="+", required=True, metavar="RECORDS", help="records: paths or globs")
    q.add_argument("--shared", required=True, help="parameters common to all records, e.g. kappa_t,aniso_eps")
    q.add_argument("--effect", action="append", help="effect in the model (also implied by a shared parameter)")
    campaign_args(q)
    q.set_defaults(func=cmd_campaign)

    q = csub.add_parser("calibrate", help="parametric bootstrap of a record's diagnosis")
    q.add_argument("record", help="the record (.csv, .h5, .hdf5)")
    q.add_argument("-n", type=int, default=50, help="bootstrap records per step (default 50)")
    q.add_argument("--seed", type=int, default=1000, help="first seed of the bootstrap records")
    q.add_argument("--candidate", action="append", help="try only these candidates (default: all)")
    q.add_argument("--max-steps", type=int, default=4)
    campaign_args(q)
    q.set_defaults(func=cmd_campaign)

    q = csub.add_parser("detectability", help="detection probability and sigma over effect size x record length")
    q.add_argument("--effect", required=True, help="the effect (a catalogue or --effect-file effect)")
    q.add_argument("--param", help="its parameter the sizes are values of (default: its first)")
    q.add_argument("--sizes", required=True, help="comma-separated values of the parameter")
    q.add_argument("--durations", required=True, help="comma-separated record lengths [s]")
    q.add_argument("--rates", default="2", help="comma-separated sample rates [Hz] (default 2)")
    q.add_argument("--seeds", type=int, default=6, help="records per cell (default 6)")
    campaign_args(q)
    q.set_defaults(func=cmd_campaign)

    p = sub.add_parser("demo", help="main job: build, eigenfrequency tables, FMU check")
    p.add_argument("--out", default="build")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .effects import EffectError
    from .exact import FitError, one_blas_thread
    from .measurement import DataError
    try:
        return one_blas_thread(args.func)(args)
    except (ParameterError, UserError, FileNotFoundError, DataError, EffectError) as err:
        print(f"peterfmu {args.command}: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except FitError as err:  # the record gives the model nothing to start from: said, not a traceback
        print(f"peterfmu {args.command}: error: {err}", file=sys.stderr)
        if os.environ.get("PETERFMU_TRACEBACK"):
            raise
        return 1
    except np.linalg.LinAlgError as err:  # not the user's mistake: ours, said without a traceback
        print(f"peterfmu {args.command}: error: numerical failure ({err}) in the model's matrices or the "
              "likelihood; please report it with the record and the command (PETERFMU_TRACEBACK=1 shows "
              "where)", file=sys.stderr)
        if os.environ.get("PETERFMU_TRACEBACK"):
            raise
        return 1
    except BrokenPipeError:  # output piped into head & co.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
