"""``peterfmu bench``: how fast the FMUs step, the diagnosis runs and records load,
each as a ratio to a floor measured in the same process and run (absolute times on a shared
machine are noise; ratios to a same-run baseline are not).

Sections
--------
step_cost
    Time per communication step (fmi2DoStep + fmi2GetReal of the six outputs, fmpy's FMU2Slave)
    of each FMU divided by that of an *empty* pythonfmu FMU with the same six outputs: the floor
    pythonfmu and fmpy set. Goal <= 1.3.
large_steps
    Three days of the DoublePendulum at 1 s and at 0.04 s communication steps (quick: one hour),
    both exact ZOH: steps per second, wall time, and how far the two runs differ at common times.
likelihood
    One evaluation of the exact likelihood (:func:`peterfmu.kalman.loglike`, the C loop) of a 1-day,
    25 Hz, 6-channel record (quick: 2 h) under the single and the double pendulum: seconds, the best
    of three, with and without the channel offsets, and the samples at which the start was folded in
    and the steady gain taken; and the adjoint gradient of log L by every noise level
    (:func:`peterfmu.kalman.gradient`), in seconds and in evaluations.
diagnosis
    ``diagnose`` on a 2 h, 25 Hz, 6-channel record (quick: 20 min) and a 1-day record (not in
    quick): wall time, peak memory, and the ratio to one ``scipy.signal.welch`` pass over the
    same data with the same segments (the floor of any spectral method).
campaign
    ``peterfmu campaign diagnose`` of 24 records of 2 h at 4 Hz (quick: 4 of 20 min at 2 Hz) on a
    Dask LocalCluster of one worker per core, against the same records one after the other in
    this process (each on one core, as a worker runs it) and against ``diagnose`` one record
    after the other with its own threads (what a user without campaigns does): wall times, their
    ratios, and whether the cluster's rows equal the serial ones.
loading
    Reading a 1-day CSV (quick: 2 h) with :func:`peterfmu.measurement.read_csv`, against
    ``numpy.loadtxt`` and pandas' C parser on the same file, and the same record from HDF5.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .model import OUTPUTS

SECTIONS = ("step_cost", "large_steps", "likelihood", "diagnosis", "campaign", "loading")

_EMPTY_SLAVE = '''"""An FMU that does nothing, with six outputs: the step-cost floor of pythonfmu + fmpy."""
import builtins

from pythonfmu import Fmi2Causality, Fmi2Slave, Real

# pythonfmu 0.7.0 decrefs this module's dict once per instantiation (see peterfmu.build._LOADER)
builtins.__dict__.setdefault("_peterfmu_bench_keep", []).append(globals())


class EmptySix(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for name in ("x", "y", "z", "theta", "eta", "phi"):
            setattr(self, name, 0.0)
            self.register_variable(Real(name, causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        return True
'''


def machine() -> dict:
    """Where the figures come from."""
    import numpy
    import scipy
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": len(os.sched_getaffinity(0)), "python": platform.python_version(),
            "numpy": numpy.__version__, "scipy": scipy.__version__, "platform": platform.platform()}


# -- step cost ------------------------------------------------------------------------------------
def build_empty_fmu(out) -> Path:
    """Build the empty six-output pythonfmu FMU into ``out``."""
    from pythonfmu.builder import FmuBuilder
    out = Path(out)
    with tempfile.TemporaryDirectory(prefix="peterfmu_empty_") as tmp:
        script = Path(tmp) / "EmptySix.py"
        script.write_text(_EMPTY_SLAVE)
        return Path(FmuBuilder.build_FMU(script, dest=out))


def time_steps(path, steps: int, h: float = 0.04, start=None, repeats: int = 3) -> float:
    """Seconds per communication step of the FMU at ``path`` under fmpy (doStep + getReal of the
    six outputs), the best of ``repeats`` runs of ``steps`` steps."""
    from .fmusim import slave
    s, vr = slave(path, f"bench{time.perf_counter_ns()}")
    try:
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        for k, v in (start or {}).items():
            s.setReal([vr[k]], [v])
        s.exitInitializationMode()
        out = [vr[o] for o in OUTPUTS]
        best, t = np.inf, 0.0
        do_step, get = s.doStep, s.getReal
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _k in range(steps):
                do_step(t, h)
                get(out)
                t += h
            best = min(best, (time.perf_counter() - t0) / steps)
        return best
    finally:
        s.terminate()
        s.freeInstance()


def step_cost(quick: bool, workdir: Path, progress=print) -> dict:
    """Per-step time of every FMU over the empty pythonfmu FMU's (see the module docstring)."""
    from .build import build_fmus
    steps = 3000 if quick else 30000
    fmus = {p.stem: p for p in build_fmus(workdir / "fmus", companions=False)}
    try:
        from .native import build_native
        for p in build_native(workdir / "native"):
            fmus[f"native {p.stem}"] = p
    except Exception as err:  # no gcc: the Python FMUs alone
        progress(f"  (native FMUs not built: {err})")
    empty = build_empty_fmu(workdir / "empty")
    floor = time_steps(empty, steps)
    rows = {}
    for name, path in fmus.items():
        per = time_steps(path, steps)
        rows[name] = {"us_per_step": per * 1e6, "ratio_to_empty_pythonfmu": per / floor}
        progress(f"  {name}: {per * 1e6:.1f} us/step, {per / floor:.2f} x the empty pythonfmu FMU")
    return {"steps": steps, "empty_pythonfmu_us_per_step": floor * 1e6, "fmus": rows, "goal_ratio": 1.3}


# -- large steps ----------------------------------------------------------------------------------
def large_steps(quick: bool, workdir: Path, progress=print) -> dict:
    """Three days (quick: one hour) of the DoublePendulum FMU at 1 s and 0.04 s steps."""
    from .build import build_fmus
    from .fmusim import slave
    path = next(p for p in build_fmus(workdir / "double", models=("double",), companions=False))
    span = 3600.0 if quick else 3 * 86400.0
    start = {"theta_start": 2e-5, "eta_start": -1e-5, "phi_start": 1e-4, "a_phi_start": 1e-4}
    runs = {}
    samples = {}
    for h in (1.0, 0.04):
        s, vr = slave(path, f"large{h}")
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        for k, v in start.items():
            s.setReal([vr[k]], [v])
        s.exitInitializationMode()
        out = [vr[o] for o in OUTPUTS]
        n = int(round(span / h))
        every = int(round(1.0 / h))
        rec = np.empty((n // every, 6))
        t0 = time.perf_counter()
        for k in range(n):
            s.doStep(k * h, h)
            if (k + 1) % every == 0:
                rec[(k + 1) // every - 1] = s.getReal(out)
        wall = time.perf_counter() - t0
        s.terminate()
        s.freeInstance()
        samples[h] = rec
        runs[f"{h:g} s"] = {"steps": n, "wall_s": wall, "steps_per_s": n / wall}
        progress(f"  {span / 86400:.3g} days at h = {h:g} s: {n} steps in {wall:.1f} s ({n / wall:.3g} steps/s)")
    a, b = samples[1.0], samples[0.04]
    scale = np.max(np.abs(a), axis=0)
    diff = float(np.max(np.abs(a - b) / np.where(scale > 0, scale, 1.0)))
    progress(f"  the two runs agree at every second to {diff:.2g} of each output's amplitude (both exact)")
    return {"model": "double", "span_s": span, "runs": runs, "max_relative_difference": diff}


# -- likelihood -----------------------------------------------------------------------------------
def likelihood(quick: bool, workdir: Path, progress=print) -> dict:
    """Seconds of one exact-likelihood evaluation of a synthetic record of each model."""
    from . import kalman
    from .model import assemble
    from .synth import synthesize
    duration = 7200.0 if quick else 86400.0
    out = {}
    for model in ("single", "double"):
        syn = synthesize(model, {"theta_start": 1e-5},
                         duration=duration, fs=25.0, seed=5)
        sysd = kalman.discretize(assemble(model), kalman.Noise(), 25.0)
        weak = kalman.discretize(assemble(model), kalman.Noise(force_asd=(3e-10, 3e-10, 1e-19, 1e-13, 1e-13, 1e-19)),
                                 25.0)  # bounce and torsion barely driven: their covariance decays as 1/k
        row = {}
        record_runs = kalman.runs(syn.outputs)  # (once per record, as a fit has it)
        for label, s in (("offsets", sysd), ("no offsets", kalman.without_offsets(sysd)), ("barely driven", weak)):
            best = np.inf
            for _ in range(3):
                t0 = time.perf_counter()
                r = kalman.loglike(syn.outputs, s, record_runs=record_runs)
                best = min(best, time.perf_counter() - t0)
            row[label] = {"seconds": best, "fold_at": r.fold_at, "steady_at": r.steady_at}
        # the adjoint gradient by every noise level (log ASDs of the driven inputs and the sensors)
        base = kalman.Noise()
        inputs = [i for i, a in enumerate(base.force_asd) if model == "double" or i not in (3, 4)]
        x = np.log(np.array([base.force_asd[i] for i in inputs] + list(base.sensor_asd)))

        def system(u, inputs=inputs, model=model):
            force = np.zeros(6)
            force[inputs] = np.exp(u[:len(inputs)])
            return kalman.discretize(assemble(model), kalman.Noise(tuple(force), tuple(np.exp(u[len(inputs):]))), 25.0)

        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            g = kalman.gradient(syn.outputs, system, x, np.full(len(x), 1e-4), threads=2)
            best = min(best, time.perf_counter() - t0)
        row["gradient"] = {"seconds": best, "parameters": len(x), "adjoint": g is not None and g.logdet is not None,
                           "evaluations": best / row["offsets"]["seconds"]}
        out[model] = {"samples": len(syn.outputs), **row}
        progress(f"  {model}: {len(syn.outputs)} samples x 6 channels, one evaluation {row['offsets']['seconds']:.3f} s "
                 f"({row['no offsets']['seconds']:.3f} s without offsets, {row['barely driven']['seconds']:.3f} s "
                 f"with the bounce and torsion barely driven), steady gain from sample "
                 f"{row['offsets']['steady_at']} ({row['barely driven']['steady_at']}); the gradient by "
                 f"{len(x)} noise levels {best:.3f} s ({row['gradient']['evaluations']:.1f} evaluations; "
                 f"forward differences: {len(x) + 1})")
    return out


# -- diagnosis ------------------------------------------------------------------------------------
_DIAGNOSE_CHILD = r'''
import json, resource, sys, time
from peterfmu.measurement import read_hdf5
from peterfmu.diagnose import diagnose
m = read_hdf5(sys.argv[1])
t0 = time.perf_counter()
d = diagnose(m, names=None if sys.argv[2] == "all" else sys.argv[2].split(","))
wall = time.perf_counter() - t0
own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
print(json.dumps({"wall_s": wall, "peak_rss_mb": own, "peak_worker_rss_mb": kids,
                  "selected": [s.name for s in d.selected]}))
'''


def welch_time(x, fs: float, nperseg: int, repeats: int = 3) -> float:
    """Seconds of one scipy.signal.welch pass over all channels of ``x`` (N, nc), best of ``repeats``."""
    from scipy.signal import welch
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        welch(x, fs, window="hann", nperseg=nperseg, noverlap=nperseg // 2, axis=0)
        best = min(best, time.perf_counter() - t0)
    return best


def _record(duration, fs, seed=3):
    """A record with a hidden swing anisotropy (so the diagnosis has something to find)."""
    import math

    from .effects import resolve
    from .synth import synthesize
    hidden = dict(theta_start=3e-5, eta_start=-2e-5, phi_start=2e-4, delta_start=1e-8,
                  aniso_eps=0.05, aniso_alpha=math.radians(-13))
    return synthesize("single", hidden, resolve(["swing_anisotropy"]), duration=duration, fs=fs, seed=seed,
                      force_asd=(3e-11, 3e-11, 1e-12, 1e-14, 1e-14, 1e-14))


def diagnosis(quick: bool, workdir: Path, progress=print) -> dict:
    """diagnose on synthetic records in a child process (its own peak memory), against welch."""
    from .spectral import segment_length
    cases = [("2 h, 2 Hz", 7200.0, 2.0, "kappa_t")] if quick else [
        ("2 h, 25 Hz", 7200.0, 25.0, "all"), ("1 day, 25 Hz", 86400.0, 25.0, "all")]
    out = {}
    for label, duration, fs, names in cases:
        syn = _record(duration, fs)
        path = workdir / f"record_{int(duration)}.h5"
        syn.to_hdf5(path)
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        res = subprocess.run([sys.executable, "-c", _DIAGNOSE_CHILD, str(path), names], capture_output=True,
                             text=True, env=env)
        if res.returncode != 0:
            raise RuntimeError(f"diagnose on the {label} record failed:\n{res.stderr[-2000:]}")
        row = json.loads(res.stdout.strip().splitlines()[-1])
        w = welch_time(syn.outputs, fs, segment_length(len(syn.outputs)))
        row.update(samples_per_channel=len(syn.outputs), candidates=names, welch_s=w,
                   ratio_to_welch=row["wall_s"] / w)
        out[label] = row
        progress(f"  {label}: diagnose {row['wall_s']:.1f} s ({row['ratio_to_welch']:.0f} x one welch pass of "
                 f"{w * 1e3:.0f} ms), peak {row['peak_rss_mb']:.0f} MB (+ workers {row['peak_worker_rss_mb']:.0f} MB)"
                 f", selected {', '.join(row['selected']) or 'nothing'}")
    return out


# -- campaign -------------------------------------------------------------------------------------
def campaign(quick: bool, workdir: Path, progress=print) -> dict:
    """A campaign of records on a LocalCluster against the same records serially."""
    import math

    from . import campaign as cp
    from .diagnose import diagnose
    from .effects import resolve
    from .measurement import read_measurement
    from .synth import synthesize
    n, duration, fs = (4, 1200.0, 2.0) if quick else (24, 7200.0, 4.0)
    paths = []
    for i in range(n):  # every other record with a hidden swing anisotropy
        eff = ("swing_anisotropy",) if i % 2 else ()
        ov = dict(aniso_eps=0.01, aniso_alpha=math.radians(-13)) if i % 2 else {}
        path = workdir / f"campaign_{i:02d}.h5"
        synthesize("single", {**ov, "eta_start": 2e-5}, resolve(eff), duration=duration, fs=fs, seed=100 + i).to_hdf5(path)
        paths.append(str(path))
    t0 = time.perf_counter()
    serial = cp.diagnose_campaign(paths, workdir / "serial", quiet=True)
    t_serial = time.perf_counter() - t0
    progress(f"  {n} records of {duration / 60:g} min at {fs:g} Hz, one after the other on one core: {t_serial:.1f} s")
    t0 = time.perf_counter()
    for p in paths:
        diagnose(read_measurement(p))
    t_threads = time.perf_counter() - t0
    progress(f"  the same with diagnose's own threads: {t_threads:.1f} s")
    t0 = time.perf_counter()
    with cp.engine() as run:
        workers = len(run.client.scheduler_info()["workers"])
        par = cp.diagnose_campaign(paths, workdir / "cluster", run=run, quiet=True)
    t_cluster = time.perf_counter() - t0
    same = [{k: v for k, v in r.items() if k != "seconds"} for r in par.rows] == \
           [{k: v for k, v in r.items() if k != "seconds"} for r in serial.rows]
    # (the records' own times summed: whether the excess over serial / workers is in the records or
    # in the scheduling)
    task_serial = sum(r.get("seconds", 0.0) for r in serial.rows)
    task_cluster = sum(r.get("seconds", 0.0) for r in par.rows)
    progress(f"  on a LocalCluster of {workers} workers (its start included): {t_cluster:.1f} s, "
             f"{t_cluster / t_serial:.2f} x the serial time, {t_cluster / t_threads:.2f} x diagnose's own threads; "
             f"rows {'equal' if same else 'DIFFERENT'} to the serial ones; the records' own times summed "
             f"{task_cluster:.1f} s on the cluster, {task_serial:.1f} s serially")
    return {"records": n, "duration_s": duration, "fs_hz": fs, "workers": workers, "serial_s": t_serial,
            "serial_task_sum_s": task_serial, "cluster_task_sum_s": task_cluster,
            "serial_threads_s": t_threads, "cluster_s": t_cluster, "ratio_to_serial": t_cluster / t_serial,
            "ratio_to_serial_threads": t_cluster / t_threads, "rows_equal": same,
            "selected": [r["selected"] for r in par.rows]}


# -- loading --------------------------------------------------------------------------------------
def loading(quick: bool, workdir: Path, progress=print) -> dict:
    """Read times of one record in CSV (three readers) and HDF5."""
    from .measurement import read_csv, read_hdf5
    duration = 7200.0 if quick else 86400.0
    syn = _record(duration, 25.0, seed=4)
    csv, h5 = workdir / "record.csv", workdir / "record.h5"
    syn.to_csv(csv)
    syn.to_hdf5(h5)
    readers = {"peterfmu read_csv": lambda: read_csv(csv),
               "numpy.loadtxt": lambda: np.loadtxt(csv, delimiter=",", skiprows=1)}
    try:
        import pandas as pd
        readers["pandas read_csv (C parser)"] = lambda: pd.read_csv(csv, engine="c", dtype=float).to_numpy()
    except ImportError:
        progress("  (pandas not installed: its parser is not compared)")
    readers["peterfmu read_hdf5"] = lambda: read_hdf5(h5)
    rows = {}
    for name, fn in readers.items():
        t0 = time.perf_counter()
        fn()
        rows[name] = time.perf_counter() - t0
        progress(f"  {name}: {rows[name]:.2f} s")
    return {"samples_per_channel": len(syn.outputs), "csv_mb": csv.stat().st_size / 1e6, "seconds": rows,
            "read_csv_over_best_csv_reader": rows["peterfmu read_csv"] / min(
                v for k, v in rows.items() if "hdf5" not in k)}


def bench(quick: bool = False, sections=SECTIONS, progress=print) -> dict:
    """Run the benchmark sections; returns everything measured (the ``--json`` object)."""
    unknown = [s for s in sections if s not in SECTIONS]
    if unknown:
        from .parameters import ParameterError
        raise ParameterError(f"bench section {unknown[0]!r} is unknown: allowed " + ", ".join(SECTIONS))
    result = {"quick": quick, "machine": machine()}
    with tempfile.TemporaryDirectory(prefix="peterfmu_bench_") as tmp:
        for name in sections:
            progress(f"{name}:")
            t0 = time.perf_counter()
            result[name] = globals()[name](quick, Path(tmp), progress)
            result[name]["section_wall_s"] = time.perf_counter() - t0
    return result
