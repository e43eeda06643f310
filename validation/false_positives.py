"""The diagnosis' false-positive rate on null records: nothing hidden, forces on the physical inputs,
varied rates and seeds, single and double pendulum. Prints one line per record and the fraction
with any selection, against the stated family-wise rate of a step (peterfmu.diagnose.ALPHA).

    python validation/false_positives.py [--records N] [--first I] [--duration SECONDS] [--model single|double|both]

Record i has seed 9000 + i, rate RATES[i % 3] and a ringing start where i is odd; ``--first``
continues a run (records first .. first + N - 1).
"""
from __future__ import annotations

import argparse
import json
import math
import time

from peterfmu.diagnose import ALPHA, diagnose
from peterfmu.synth import as_measurement, synthesize

RATES = (1.0, 2.0, 4.0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--records", type=int, default=20, help="null records per model (default 20)")
    p.add_argument("--first", type=int, default=0, help="index of the first record (default 0)")
    p.add_argument("--duration", type=float, default=7200.0, help="record length [s] (default 2 h)")
    p.add_argument("--model", choices=("single", "double", "both"), default="both")
    p.add_argument("--json", help="also write the results to this file")
    args = p.parse_args(argv)
    models = ("single", "double") if args.model == "both" else (args.model,)
    out = {}
    for model in models:
        hits = 0
        rows = []
        for i in range(args.first, args.first + args.records):
            fs = RATES[i % len(RATES)]
            seed = 9000 + i
            start = {"theta_start": 1e-5, "phi_start": 1e-4} if i % 2 else {}
            m = as_measurement(synthesize(model, start, duration=args.duration, fs=fs, seed=seed))
            t0 = time.perf_counter()
            d = diagnose(m, model)
            sel = [s.name for s in d.selected]
            hits += bool(sel)
            rows.append({"seed": seed, "fs": fs, "selected": sel, "seconds": time.perf_counter() - t0,
                         "baseline_error": d.baseline.error})
            print(f"{model} seed {seed} at {fs:g} Hz: selected {', '.join(sel) or 'nothing'} "
                  f"({rows[-1]['seconds']:.1f} s, error {d.baseline.error:.3g})", flush=True)
        n = args.records
        rate = hits / n
        err = math.sqrt(max(ALPHA * (1 - ALPHA), 1e-12) / n)
        print(f"{model}: {hits} of {n} null records with a selection ({rate:.3f}; stated per step {ALPHA}, "
              f"binomial sd of the rate {err:.3f})", flush=True)
        out[model] = {"records": rows, "rate": rate, "stated": ALPHA}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
