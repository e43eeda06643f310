"""The diagnosis on records with one or two effects hidden: is each named first, fitted within
3 sigma of its truth, and does the error fall to about 1? Single and double pendulum, forces on
the physical inputs, a ringing start. Prints one line per record and a summary.

    python validation/hidden_effects.py [--model single|double|both] [--duration S] [--fs HZ]
                                        [--cases NAME,...] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import math
import time

from peterfmu.diagnose import diagnose
from peterfmu.effects import resolve
from peterfmu.parameters import Values
from peterfmu.synth import as_measurement, synthesize

RING = {"theta_start": 1e-5, "eta_start": -5e-6, "phi_start": 1e-4}
"""A ringing start [rad]."""


def cases(model: str) -> dict:
    """name: (effects, hidden values, what must be selected first, parameters checked; the start is
    the TM's ringing, RING, and the values may add to it). What must
    be selected: a set of names all of which make the first steps, or for a re-estimate any one of
    the parameters that set the same line (kappa_t and I33 set the torsion alike)."""
    v = Values(model, {}).values
    out = {
        "swing_anisotropy": (("swing_anisotropy",), {"aniso_eps": 0.02, "aniso_alpha": math.radians(30)},
                             {"swing_anisotropy"}, ("aniso_eps",)),
        "damping": (("damping",), {"loss_swing": 1 / 300}, {"damping"}, ("loss_swing",)),
        "sensor_crosstalk": (("sensor_crosstalk",), {"xtalk_ry": 0.01}, {"sensor_crosstalk"}, ("xtalk_ry",)),
        "lever_coupling": (("lever_coupling",), {"lever_kx": 3.0}, {"lever_coupling"}, ("lever_kx",)),
        "kappa_t": ((), {"kappa_t": 1.2 * v["kappa_t"]}, ("kappa_t", "I33"), ()),
        "anisotropy+lever": (("swing_anisotropy", "lever_coupling"),
                             {"aniso_eps": 0.01, "aniso_alpha": 0.5, "lever_kx": 3.0},
                             {"swing_anisotropy", "lever_coupling"}, ("aniso_eps", "lever_kx")),
    }
    if model == "double":
        out["a_kappa_t"] = ((), {"a_kappa_t": 1.2 * v["a_kappa_t"]}, ("a_kappa_t",), ("a_kappa_t",))
        # (the upper torsion rings only if the crossbar was turned too: from the TM's ringing alone
        # and the forces on the TM its line holds little of the upper fibre)
        out["a_kappa_t+crossbar_ringing"] = ((), {"a_kappa_t": 1.2 * v["a_kappa_t"], "a_phi_start": 1e-4},
                                             ("a_kappa_t",), ("a_kappa_t",))
    return out


def run_case(model, name, case, duration, fs, seed):
    effects, values, expected, checked = case
    m = as_measurement(synthesize(model, {**RING, **values}, resolve(effects), duration=duration, fs=fs,
                                  seed=seed))
    t0 = time.perf_counter()
    d = diagnose(m, model)
    sel = [s.name for s in d.selected]
    last = d.selected[-1] if d.selected else None
    pulls = {}
    for p in checked:
        if last is not None and p in last.parameters and last.sigmas.get(p):
            pulls[p] = (last.parameters[p] - values[p]) / last.sigmas[p]
    if isinstance(expected, tuple):  # any one of them, first
        found = bool(sel) and sel[0] in expected
    else:
        found = set(sel[:len(expected)]) == expected
    ok = bool(found and all(abs(x) < 3 for x in pulls.values()) and len(pulls) == len(checked)
              and last is not None and last.error < 1.5)
    return {"model": model, "case": name, "selected": sel, "pulls": pulls, "ok": ok,
            "baseline_error": d.baseline.error, "error": last.error if last else d.baseline.error,
            "unexplained": [u["frequency_hz"] for u in d.unexplained], "seconds": time.perf_counter() - t0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", choices=("single", "double", "both"), default="both")
    p.add_argument("--duration", type=float, default=7200.0, help="record length [s] (default 2 h)")
    p.add_argument("--fs", type=float, default=2.0, help="sampling rate [Hz] (default 2)")
    p.add_argument("--seed", type=int, default=600)
    p.add_argument("--cases", help="comma-separated case names (default: all)")
    p.add_argument("--json", help="also write the results to this file")
    args = p.parse_args(argv)
    rows = []
    for model in (("single", "double") if args.model == "both" else (args.model,)):
        table = cases(model)
        names = args.cases.split(",") if args.cases else list(table)
        for name in names:
            if name not in table:
                raise SystemExit(f"--cases {name!r}: allowed {', '.join(table)}")
            r = run_case(model, name, table[name], args.duration, args.fs, args.seed)
            rows.append(r)
            pulls = ", ".join(f"{k} pull {v:+.2f}" for k, v in r["pulls"].items()) or "-"
            print(f"{model} {name}: {'ok' if r['ok'] else 'FAILS'}; selected {', '.join(r['selected']) or 'nothing'}; "
                  f"{pulls}; error {r['baseline_error']:.4g} -> {r['error']:.4g}; unexplained "
                  f"{', '.join(f'{f:.4g}' for f in r['unexplained']) or 'none'} ({r['seconds']:.0f} s)", flush=True)
    print(f"{sum(r['ok'] for r in rows)} of {len(rows)} records: named first, within 3 sigma, error below 1.5")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
