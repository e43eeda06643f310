"""Campaigns: many records diagnosed, fitted jointly and calibrated, on Dask.

A campaign's unit of work is one record (or one synthetic record): a task that reads it where it
runs, analyses it on one core and returns a small dictionary. The tasks run on a
``dask.distributed`` cluster (a :class:`distributed.LocalCluster` of one single-threaded worker
process per core by default, or any running scheduler), or serially in this process; each task
does the same arithmetic either way, so the results are the same to the last digit.

* :func:`diagnose_campaign`: every record diagnosed; one row per record, written as each finishes
  (``records/*.json``), so an interrupted campaign keeps what is done and a resumed one skips it.
* :func:`joint_fit`: one maximum-likelihood fit across records: the shared physical parameters are
  common, every record keeps its own noise levels, initial state and any other fitted parameter.
  Each record's log-likelihood is maximised over its own parameters at the shared values (the
  profile likelihood, whose gradient in the shared values is the partial one at the record's
  optimum); the driver takes Newton steps on the sum with the information summed over records.
* :func:`calibrate`: the parametric bootstrap of a diagnosis: records synthesized from the model
  of every step, each diagnosed one step on from that model, give the empirical null distribution
  of every candidate's likelihood ratio, the false-positive rate of the selection rule and an
  empirical p-value for each step the diagnosis took.
* :func:`detectability`: detection probability and fitted sigma of an effect over its size,
  record length and sample rate.
"""
from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .exact import one_blas_thread
from .model import INPUTS, OUTPUTS
from .parameters import ParameterError


class CampaignError(ValueError):
    """A campaign that cannot start (no record matches, a bad option): said before any work."""


# -- options and records ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Options:
    """What every record of a campaign is analysed with (the ``diagnose`` / ``fit`` options).

    Attributes
    ----------
    model : {"single", "double"}
    overrides : tuple of (name, value)
        Fixed parameter values (``--set``, ``--paper-eq1``).
    noise : str
        ``--noise``: white, red, drift or red+drift.
    candidates : tuple of str
        Candidates tried (empty: the whole catalogue).
    max_steps : int
    gaps : {"segment", "refuse"}
    segment_s : float or None
    effect_files : tuple of str
        Effect files loaded in every worker before its task.
    """

    model: str = "single"
    overrides: tuple = ()
    noise: str = "white"
    candidates: tuple = ()
    max_steps: int = 4
    gaps: str = "segment"
    segment_s: float | None = None
    effect_files: tuple = ()

    @property
    def fixed(self) -> dict:
        return dict(self.overrides)


def expand(patterns) -> list[str]:
    """The files the paths or globs ``patterns`` name, sorted and without repeats. A glob that
    matches nothing is refused by name; a plain path that does not exist is kept (its row says so)."""
    out = []
    for pat in patterns:
        if any(ch in pat for ch in "*?["):
            hits = sorted(glob.glob(pat, recursive=True))
            if not hits:
                raise CampaignError(f"no file matches {pat!r}: allowed paths or globs of .csv, .h5 or .hdf5 records")
            out += hits
        else:
            out.append(pat)
    return list(dict.fromkeys(out))


def record_key(path: str) -> str:
    """A file name for a record's result: its stem and a hash of its absolute path."""
    stem = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in Path(path).stem)[:60]
    return f"{stem}-{hashlib.sha1(os.path.abspath(path).encode()).hexdigest()[:10]}"


def one_line(err: BaseException) -> str:
    """An error as one line: its type where the message does not say it, its first line."""
    text = str(err).strip().splitlines()[0] if str(err).strip() else ""
    known = (ParameterError, OSError)
    from .effects import EffectError
    from .exact import FitError
    from .measurement import DataError
    if isinstance(err, (*known, DataError, FitError, EffectError)) and text:
        return text
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


_PROBLEMS: dict = {}
"""Problems built in this process, by (path, options, effects): a joint fit's steps reuse them."""


_MALLOC_TUNED = []


def _tune_malloc():
    """Undo, in a worker process, the fixed trim threshold Dask's nanny gives glibc
    (``MALLOC_TRIM_THRESHOLD_=65536``, to hand memory back to the OS). A fixed threshold also
    switches off glibc's dynamic mmap threshold, so every array above 128 KB (a record's
    innovations, the filter's stores) is a fresh mmap and its pages are faulted in anew: a
    diagnosis of 2 h at 4 Hz ran 20-25 % slower in a worker than in a plain process. The mmap
    threshold is set to the dynamic one's ceiling (32 MiB) and the trim threshold to twice that,
    as glibc's own adjustment would; larger arrays still go back to the OS when freed. Once per
    process, only where that variable is set; nothing where the C library is not glibc."""
    if _MALLOC_TUNED or os.environ.get("MALLOC_TRIM_THRESHOLD_") is None:
        return  # (a plain process keeps glibc's dynamic thresholds)
    _MALLOC_TUNED.append(True)
    try:
        import ctypes
        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
        libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)
        libc.mallopt(M_TRIM_THRESHOLD, 64 << 20)
    except (OSError, AttributeError):
        pass


def _load_effects(opts: Options):
    _tune_malloc()
    from .effects import load_effect_file
    for f in opts.effect_files:
        load_effect_file(f)


def _problem(path: str, opts: Options):
    from .exact import NoiseSpec, Problem
    from .measurement import read_measurement
    key = (os.path.abspath(path), opts)
    if key not in _PROBLEMS:
        _load_effects(opts)
        m = read_measurement(path, gaps=opts.gaps)
        _PROBLEMS.clear()  # (one record at a time per process: a day's record is a few hundred MB)
        _PROBLEMS[key] = Problem(m, opts.model, opts.fixed, NoiseSpec.parse(opts.noise, m.fs, m.duration),
                                 threads=1, segment_s=opts.segment_s)
    return _PROBLEMS[key]


# -- where the tasks run ---------------------------------------------------------------------------
class Serial:
    """Tasks run one after the other in this process."""

    dashboard_link = None

    def run(self, fn, items):
        """Yield (index, result) of ``fn(*item)`` for each item, in order."""
        for i, item in enumerate(items):
            yield i, fn(*item)


class OnDask:
    """Tasks run on a ``distributed.Client``; results are yielded as they finish. A worker that
    dies takes its task with it and the scheduler runs it again elsewhere (up to Dask's
    ``distributed.scheduler.allowed-failures``); a task that keeps killing workers comes back as an
    error of its own item."""

    def __init__(self, client):
        self.client = client
        self.dashboard_link = client.dashboard_link

    def run(self, fn, items):
        from distributed import as_completed
        futures = {}
        for i, item in enumerate(items):
            fut = self.client.submit(fn, *item, pure=False, key=f"{fn.__name__}-{i}-{os.urandom(4).hex()}")
            futures[fut] = i
        for fut in as_completed(list(futures)):
            i = futures[fut]
            try:
                yield i, fut.result()
            except Exception as err:  # noqa: BLE001 (KilledWorker and the like: the item's error)
                yield i, {"failed": f"the task failed on the cluster: {one_line(err)}"}
            fut.release()


@contextlib.contextmanager
def engine(scheduler: str | None = None, workers: int | None = None, serial: bool = False, say=None):
    """Where a campaign's tasks run: ``serial`` in this process; else the Dask scheduler at
    ``scheduler`` (or ``$DASK_SCHEDULER_ADDRESS``); else a LocalCluster of ``workers``
    single-threaded processes (default: the cores available). Says the dashboard's address.

    Worker processes are spawned, so a script that opens a LocalCluster must do it under
    ``if __name__ == "__main__":`` (the spawned workers import the script's main module)."""
    say = say or (lambda s: None)
    if serial:
        yield Serial()
        return
    try:
        from distributed import Client
    except ImportError:
        raise CampaignError("campaigns run on Dask, which is not installed: pip install 'dask[distributed]' "
                            "(or --serial)") from None
    address = scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS")
    if address:
        try:
            client = Client(address, timeout="20s")
        except (OSError, TimeoutError) as err:
            raise CampaignError(f"--scheduler {address!r}: no Dask scheduler answers there ({one_line(err)})") from None
        with client:
            say(f"Dask scheduler {address}, dashboard {client.dashboard_link}")
            yield OnDask(client)
        return
    n = workers or max(1, len(os.sched_getaffinity(0)))
    if n < 1:
        raise CampaignError(f"--workers {workers!r}: allowed 1 or more")
    env = {v: "1" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    # spawned workers take this process's sys.path: where an FMU ran in it (fmpy loads a pythonfmu
    # FMU's bundled copy of the model, without the tools), that copy would shadow the package the
    # workers need, so the package's own folder goes first while the cluster runs (restarts too)
    root = str(Path(__file__).resolve().parents[1])
    sys.path.insert(0, root)
    try:
        yield from _local_cluster(n, env, say)
    finally:
        sys.path.remove(root)


def _local_cluster(n, env, say):
    import dask
    from distributed import Client, LocalCluster
    # (each worker holds only the record it runs: records take minutes, so the last ones go to
    # whichever worker frees first instead of waiting in another's queue)
    with dask.config.set({"distributed.scheduler.worker-saturation": 1.0,
                          "distributed.worker.profile.enabled": False}), \
            LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                         silence_logs=40, env=env) as cluster, Client(cluster) as client:
        say(f"Dask LocalCluster of {n} worker(s), dashboard {client.dashboard_link}")
        yield OnDask(client)


class Progress:
    """A progress bar on stderr (a line per result where stderr is not a terminal)."""

    def __init__(self, total: int, what: str, quiet: bool = False):
        self.total, self.what, self.done, self.quiet = total, what, 0, quiet
        self.t0 = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def step(self, label: str = ""):
        self.done += 1
        if self.quiet:
            return
        dt = time.perf_counter() - self.t0
        if self.tty:
            width = 30
            k = int(width * self.done / max(self.total, 1))
            print(f"\r[{'#' * k}{'.' * (width - k)}] {self.done}/{self.total} {self.what} {dt:6.0f} s",
                  end="" if self.done < self.total else "\n", file=sys.stderr, flush=True)
        else:
            print(f"[{self.done}/{self.total}] {label} ({dt:.0f} s)", file=sys.stderr, flush=True)


def _write_json(path: Path, obj):
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=_jsonable))
    os.replace(tmp, path)


def _jsonable(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(type(v).__name__)


def _clean(v):
    """NaN and inf as None (JSON and Parquet)."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_table(rows: list[dict], out: Path, stem: str) -> list[Path]:
    """``rows`` as ``stem.parquet`` and ``stem.csv`` in ``out`` (columns: the union, in first-seen order)."""
    import pandas as pd
    cols = list(dict.fromkeys(k for r in rows for k in r))
    df = pd.DataFrame([{k: _clean(r.get(k)) for k in cols} for r in rows], columns=cols)
    paths = [out / f"{stem}.csv", out / f"{stem}.parquet"]
    df.to_csv(paths[0], index=False)
    df.to_parquet(paths[1], index=False)
    return paths


# -- 1. every record diagnosed ---------------------------------------------------------------------
@one_blas_thread
def diagnose_record(path: str, opts: Options) -> dict:
    """The diagnosis of one record as {"row": the table's row, "diagnosis": its JSON}; a record that
    cannot be read or diagnosed gives a row with ``status`` "failed" and the one-line reason."""
    from .diagnose import diagnose
    from .exact import NoiseSpec
    from .measurement import read_measurement
    t0 = time.perf_counter()
    try:
        _load_effects(opts)
        m = read_measurement(path, gaps=opts.gaps)
        d = diagnose(m, opts.model, opts.fixed, names=list(opts.candidates) or None, max_steps=opts.max_steps,
                     workers=1, noise=NoiseSpec.parse(opts.noise, m.fs, m.duration), segment_s=opts.segment_s)
    except Exception as err:  # noqa: BLE001 (one record's failure is its row's, the others go on)
        return {"row": {"record": path, "status": "failed", "message": one_line(err),
                        "seconds": time.perf_counter() - t0}}
    final = d.selected[-1] if d.selected else d.baseline
    row = {"record": path, "status": "ok", "message": "", "start_time_s": m.t0, "duration_s": m.duration,
           "fs_hz": m.fs, "channels": ",".join(m.channels), "selected": ",".join(s.name for s in d.selected),
           "baseline_error": d.baseline.error, "final_error": final.error, "loglike": final.loglike,
           "next_candidate": d.rejected.name if d.rejected else "",
           "next_lr": d.rejected.lr if d.rejected else float("nan")}
    for n, v in final.parameters.items():
        row[n] = v
        row[f"{n}_sigma"] = final.sigmas.get(n, float("nan")) if final.sigmas else float("nan")
    for c, w in d.comparisons[-1].whiteness.items():
        row[f"whiteness_p_{c}"] = w["p_value"]
    row["seconds"] = time.perf_counter() - t0
    return {"row": row, "diagnosis": d.as_json()}


@dataclass
class CampaignResult:
    """What a campaign wrote: its rows (one per record), the files, the records skipped as done."""

    rows: list
    files: list = field(default_factory=list)
    resumed: int = 0


def diagnose_campaign(patterns, out, opts: Options = Options(), run=None, resume: bool = False,
                      say=None, quiet: bool = False) -> CampaignResult:
    """Diagnose every record of ``patterns`` (paths or globs) on ``run`` (:func:`engine`), writing
    ``out/records/<record>.json`` as each finishes, then ``out/campaign.parquet``, ``.csv`` and the
    plots. With ``resume``, records whose result is already in ``out/records`` (status ok) are not
    run again."""
    say = say or (lambda s: None)
    paths = expand(patterns)
    out = Path(out)
    (out / "records").mkdir(parents=True, exist_ok=True)
    done, todo = {}, []
    for p in paths:
        f = out / "records" / f"{record_key(p)}.json"
        if resume and f.is_file():
            try:
                got = json.loads(f.read_text())
                if got["row"]["status"] == "ok":
                    done[p] = got["row"]
                    continue
            except (ValueError, KeyError):
                pass  # (a half-written or foreign file: run the record again)
        todo.append(p)
    if done:
        say(f"resuming: {len(done)} of {len(paths)} records already done in {out / 'records'}")
    run = run or Serial()
    bar = Progress(len(todo), "records", quiet)
    for i, res in run.run(diagnose_record, [(p, opts) for p in todo]):
        p = todo[i]
        if "failed" in res:
            res = {"row": {"record": p, "status": "failed", "message": res["failed"]}}
        _write_json(out / "records" / f"{record_key(p)}.json", {"record": p, "options": asdict(opts), **res})
        done[p] = res["row"]
        bar.step(f"{p}: {res['row']['status']} {res['row'].get('message', '')}".rstrip())
    rows = [done[p] for p in paths]
    files = write_table(rows, out, "campaign")
    files += plot_campaign(rows, out)
    return CampaignResult(rows, files, len(paths) - len(todo))


def plot_campaign(rows, out: Path) -> list[Path]:
    """Each fitted parameter against the record's start time (error bars: its sigma), and how often
    each effect was selected."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ok = [r for r in rows if r.get("status") == "ok"]
    files = []
    params = list(dict.fromkeys(k for r in ok for k in r if f"{k}_sigma" in r))
    if params:
        t = np.array([r.get("start_time_s", 0.0) for r in ok], float)
        by_time = len(set(t.tolist())) == len(t)
        xs = t if by_time else np.arange(len(ok))
        fig, axes = plt.subplots(len(params), 1, figsize=(7, 1.8 + 1.6 * len(params)), squeeze=False, sharex=True)
        for ax, n in zip(axes[:, 0], params):
            v = np.array([r.get(n, np.nan) if r.get(n) is not None else np.nan for r in ok], float)
            s = np.array([r.get(f"{n}_sigma") if r.get(f"{n}_sigma") is not None else np.nan for r in ok], float)
            has = np.isfinite(v)
            ax.errorbar(xs[has], v[has], yerr=np.where(np.isfinite(s[has]), s[has], 0.0), fmt="o", ms=3, capsize=2)
            ax.set_ylabel(n)
            ax.grid(alpha=0.3)
        axes[-1, 0].set_xlabel("record start time [s]" if by_time else "record (in path order, from 0)")
        if not by_time:
            from matplotlib.ticker import MaxNLocator
            axes[-1, 0].xaxis.set_major_locator(MaxNLocator(integer=True))
        fig.suptitle("fitted parameters per record (selected effects only; bars: 1 sigma)")
        fig.tight_layout()
        files.append(out / "parameters.png")
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)
    counts = {}
    for r in ok:
        for name in filter(None, r.get("selected", "").split(",")):
            counts[name] = counts.get(name, 0) + 1
    fig, ax = plt.subplots(figsize=(7, 3))
    names = sorted(counts, key=lambda k: -counts[k])
    ax.bar(names or ["(none)"], [counts[k] / max(len(ok), 1) for k in names] or [0.0])
    ax.set_ylabel(f"fraction of {len(ok)} records")
    ax.set_ylim(0, 1)
    ax.set_title("selection frequency per effect")
    ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    files.append(out / "selection.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


# -- 2. one fit across records ---------------------------------------------------------------------
def joint_names(shared, model: str, effects=()) -> tuple[tuple, tuple]:
    """(effects, per-record parameters) of a joint fit of ``shared``: the effects named and those
    whose parameters are shared; every other parameter of those effects is fitted per record. A
    shared name that is neither an effect's parameter nor a parameter the diagnosis re-estimates is
    refused by name."""
    from .candidates import candidates
    from .effects import resolve
    cands = candidates(model)
    known = {n for c in cands for n in c.fit}
    bad = [n for n in shared if n not in known]
    if bad:
        raise CampaignError(f"--shared {', '.join(bad)}: not a parameter a fit can free in the {model} model; allowed "
                            + ", ".join(sorted(known)))
    if len(set(shared)) != len(shared):
        raise CampaignError(f"--shared {','.join(shared)}: a name given twice")
    eff = list(effects)
    for c in cands:
        if c.effects and any(n in c.fit for n in shared):
            eff += [e for e in c.effects if e not in eff]
    eff = tuple(dict.fromkeys(eff))
    own = tuple(n for e in resolve(eff) for n in e.fit_names() if n not in shared)
    return eff, own


def _fit_point(effects, names, params, levels, loglike):
    from .exact import ExactFit
    return ExactFit(tuple(effects), dict(params), tuple(names), dict(levels), float(loglike), len(names))


@one_blas_thread
def record_own_fit(path: str, opts: Options, effects, names) -> dict:
    """One record's own maximum-likelihood fit of ``names`` (and its noise): the values, the
    levels, log L, the covariance of ``names`` (observed information, noise included) and their
    bounds."""
    try:
        pb = _problem(path, opts)
        effects = tuple(effects)
        best = pb.fit_everything(effects, tuple(names))
        if best is None:
            raise ValueError(f"no valid model at any start of the fit of {', '.join(names)}")
        cov = pb.covariance(best, sandwich=False)
        k = len(names)
        return {"parameters": {n: float(best.parameters[n]) for n in names}, "all": dict(best.parameters),
                "levels": dict(best.levels), "loglike": float(best.loglike),
                "cov": cov.observed[:k, :k].tolist(), "bounds": [list(pb.bounds(effects, n)) for n in names]}
    except Exception as err:  # noqa: BLE001
        return {"failed": one_line(err)}


@one_blas_thread
def record_profile(path: str, opts: Options, effects, shared: dict, own, params: dict, levels: dict,
                   steps: dict, want_cov: bool = False) -> dict:
    """One record's profile log-likelihood at the shared values ``shared``: its own parameters
    ``own`` and its noise levels fitted from (``params``, ``levels``); the gradient in the shared
    values by central differences of steps ``steps`` at that optimum (the profile's gradient,
    the record's own optimum being stationary in its own parameters); with ``want_cov`` the
    information of the shared values with the record's own parameters and noise projected out,
    (C_ss)^-1 of the covariance of everything at that point."""
    try:
        pb = _problem(path, opts)
        effects = tuple(effects)
        start = {**params, **shared}
        f = pb.fit(effects, tuple(own), start, levels, free_noise=True)
        p = dict(f.parameters)
        base = pb.profile(effects, p, f.levels)[0]
        grad = []
        for n, h in steps.items():
            up, dn = dict(p), dict(p)
            up[n] += h
            dn[n] -= h
            grad.append((pb.profile(effects, up, f.levels)[0] - pb.profile(effects, dn, f.levels)[0]) / (2 * h))
        out = {"loglike": float(base), "grad": grad, "params": {n: float(p[n]) for n in p},
               "levels": dict(f.levels)}
        if want_cov:
            names = tuple(shared) + tuple(own)
            cov = pb.covariance(_fit_point(effects, names, p, f.levels, f.loglike), sandwich=False)
            k = len(shared)
            block = cov.observed[:k, :k]
            out["info"] = np.linalg.inv(block).tolist() if np.all(np.isfinite(block)) else None
            out["own_sigma"] = {n: cov.sigma(n) for n in own}
        return out
    except Exception as err:  # noqa: BLE001
        return {"failed": one_line(err)}


@dataclass
class JointFit:
    """A joint fit across records.

    Attributes
    ----------
    names : tuple of str
        The shared parameters.
    values, sigmas : dict
        Their joint estimate and 1-sigma standard error [their units].
    correlation : ndarray (k, k)
    loglike : float
        The sum of the records' log L at the joint estimate (each maximised over its own parameters).
    separate_loglike : float
        The sum of the records' own optima (each at least its log L at the joint estimate).
    lr_consistency, dof, p_consistency : float
        The likelihood ratio of separate values against one shared value, its degrees of freedom
        k (R - 1) and its chi-square p-value: small where the records disagree.
    records : list of dict
        Per record: its own estimate and sigma, its log L at the joint estimate, or why it failed.
    iterations : int
    effects, own : tuple of str
        The model's effects; the parameters fitted per record beside the noise.
    """

    names: tuple
    values: dict
    sigmas: dict
    correlation: np.ndarray
    loglike: float
    separate_loglike: float
    lr_consistency: float
    dof: int
    p_consistency: float
    records: list
    iterations: int
    effects: tuple = ()
    own: tuple = ()

    def as_json(self) -> dict:
        return {"shared": {n: {"value": self.values[n], "sigma": _clean(self.sigmas[n])} for n in self.names},
                "correlation": {"names": list(self.names), "matrix": np.asarray(self.correlation).tolist()},
                "loglike": self.loglike, "separate_loglike": self.separate_loglike,
                "consistency": {"lr": self.lr_consistency, "dof": self.dof, "p_value": self.p_consistency},
                "effects": list(self.effects), "per_record_parameters": list(self.own),
                "iterations": self.iterations, "records": self.records}


def joint_fit(patterns, shared, opts: Options = Options(), effects=(), run=None, say=None,
              max_iter: int = 20, quiet: bool = False) -> JointFit:
    """One maximum-likelihood fit of the parameters ``shared`` across the records of ``patterns``.

    1. Every record's own fit of the shared parameters, its own ones and its noise (in parallel):
       its estimate theta_r and its information I_r about the shared ones (noise projected out).
    2. From the information-weighted mean, Newton steps on the sum of the records' profile log L:
       theta += (sum I_r)^-1 sum g_r, g_r the record's gradient at its own optimum for the current
       theta (each record refitted from where it was), halved where the sum does not rise.
    3. At the optimum, the information anew at every record: the covariance is (sum I_r)^-1.

    Records that fail (unreadable, no fit) are left out and listed with their reason.
    """
    from scipy.stats import chi2
    say = say or (lambda s: None)
    run = run or Serial()
    paths = expand(patterns)
    shared = tuple(shared)
    if not shared:
        raise CampaignError("--shared: nothing to fit jointly: allowed a comma-separated list of parameters")
    effects, own = joint_names(shared, opts.model, effects)
    k = len(shared)
    say(f"joint fit of {', '.join(shared)} over {len(paths)} records (effects: {', '.join(effects) or 'none'}; "
        f"per record: {', '.join(own) + ', ' if own else ''}the noise)")
    first = {}
    bar = Progress(len(paths), "records' own fits", quiet)
    for i, res in run.run(record_own_fit, [(p, opts, effects, shared + own) for p in paths]):
        first[paths[i]] = res
        bar.step(f"{paths[i]}: " + ("own fit" if "failed" not in res else res["failed"]))
    good = [p for p in paths if "failed" not in first[p] and np.all(np.isfinite(first[p]["cov"]))]
    if not good:
        raise CampaignError("no record could be fitted: " + "; ".join(f"{p}: {first[p].get('failed', 'no sigma')}"
                                                                      for p in paths))
    bounds = np.array(first[good[0]]["bounds"], float)
    theta_r = {p: np.array([first[p]["parameters"][n] for n in shared]) for p in good}
    info_r = {p: np.linalg.inv(np.array(first[p]["cov"])[:k, :k]) for p in good}
    info = sum(info_r.values())
    theta = np.linalg.solve(info, sum(info_r[p] @ theta_r[p] for p in good))
    theta = np.clip(theta, bounds[:, 0], bounds[:, 1])
    sig0 = np.sqrt(np.diag(np.linalg.inv(info)))
    steps = {n: float(1e-2 * s) for n, s in zip(shared, sig0)}
    state = {p: (first[p]["all"], first[p]["levels"]) for p in good}

    def profile(th, want_cov=False):
        items = [(p, opts, effects, dict(zip(shared, map(float, th))), own, *state[p], steps, want_cov) for p in good]
        out = dict(run.run(record_profile, items))
        return {good[i]: r for i, r in out.items()}

    best = profile(theta)
    failed = [p for p in good if "failed" in best[p]]
    if failed:
        raise CampaignError("the joint fit failed at its start on " + "; ".join(f"{p}: {best[p]['failed']}" for p in failed))
    ll = sum(best[p]["loglike"] for p in good)
    it = 0
    for it in range(1, max_iter + 1):
        for p in good:
            state[p] = (best[p]["params"], best[p]["levels"])
        g = sum(np.array(best[p]["grad"]) for p in good)
        step = np.linalg.solve(info, g)
        decrement = float(g @ step)
        say(f"  iteration {it}: sum log L {ll:.10g}, Newton decrement {decrement:.3g}")
        if decrement < 1e-6:
            break
        for _ in range(8):
            trial = np.clip(theta + step, bounds[:, 0], bounds[:, 1])
            res = profile(trial)
            if all("failed" not in res[p] for p in good):
                ll_t = sum(res[p]["loglike"] for p in good)
                if ll_t >= ll - 1e-9 * abs(ll):
                    theta, best, ll = trial, res, ll_t
                    break
            step = step / 2
        else:
            say("  no step raises the sum: stopped")
            break
    fin = profile(theta, want_cov=True)
    infos = [np.array(fin[p]["info"]) for p in good if "failed" not in fin[p] and fin[p].get("info") is not None]
    cov = np.linalg.inv(sum(infos)) if infos else np.full((k, k), np.nan)
    sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = np.clip(cov / np.outer(sig, sig), -1.0, 1.0)
    np.fill_diagonal(corr, 1.0)
    ll_fin = sum(fin[p]["loglike"] for p in good if "failed" not in fin[p])
    # (a record's own optimum is at least its log L at the joint value: where the profile there is
    # higher, the own fit stopped short of its optimum, and the higher value is the better estimate)
    own_ll = {p: max(first[p]["loglike"], fin[p].get("loglike", -np.inf)) for p in good}
    sep = sum(own_ll.values())
    lr = max(2.0 * (sep - ll_fin), 0.0)
    dof = k * (len(good) - 1)
    records = []
    for p in paths:
        r = first[p]
        if p not in good:
            records.append({"record": p, "status": "failed", "message": r.get("failed", "its own fit has no sigma")})
            continue
        own_sig = np.sqrt(np.clip(np.diag(np.array(r["cov"])), 0.0, None))
        row = {"record": p, "status": "ok", "message": "", "loglike_own": own_ll[p],
               "loglike_joint": fin[p].get("loglike", float("nan"))}
        for n, s in zip(shared, own_sig):
            row[n] = r["parameters"][n]
            row[f"{n}_sigma"] = float(s)
        for n in own:
            row[f"{n}_at_joint"] = fin[p].get("params", {}).get(n, float("nan"))
        records.append(row)
    return JointFit(shared, dict(zip(shared, map(float, theta))), dict(zip(shared, map(float, sig))), corr,
                    float(ll_fin), float(sep), float(lr), dof, float(chi2.sf(lr, dof)) if dof else float("nan"),
                    records, it, effects, own)


# -- 3. the parametric bootstrap of a diagnosis ----------------------------------------------------
def _model_spec(pb, fit, base) -> dict:
    """What a synthetic record of the fitted model ``fit`` needs: its fitted noise levels (the held
    inputs zero), the drifts' and the readout noise states' where the model has them."""
    red_hz = list(pb.noise_spec.red_hz)
    return {"effects": list(fit.effects), "params": {**pb.overrides, **{n: float(fit.parameters[n]) for n in fit.names}},
            "force_asd": [float(fit.levels.get(f"force_{i}", 0.0)) for i in INPUTS],
            "sensor_asd": [float(fit.levels.get(f"sensor_{c}", 1e-9)) for c in OUTPUTS],
            "drift_asd": [float(fit.levels.get(f"drift_{c}", 0.0)) for c in OUTPUTS],
            "red_hz": red_hz,
            "red_asd": [[float(fit.levels.get(f"red{k}_{c}", 0.0)) for c in OUTPUTS] for k in range(len(red_hz))],
            "base": list(base)}


def _margin(d) -> float:
    """The selection rule's statistic of a diagnosis' first step: LR minus its threshold of the best
    candidate (selected where positive), -inf where nothing could be fitted."""
    s = d.selected[0] if d.selected else d.rejected
    return float(s.lr - s.threshold) if s is not None else -math.inf


@one_blas_thread
def calibrate_start(path: str, opts: Options) -> dict:
    """The diagnosis of the record to calibrate, with the model of each of its steps."""
    from .diagnose import diagnose
    from .exact import NoiseSpec
    from .measurement import read_measurement
    try:
        _load_effects(opts)
        m = read_measurement(path, gaps=opts.gaps)
        d = diagnose(m, opts.model, opts.fixed, names=list(opts.candidates) or None, max_steps=opts.max_steps,
                     workers=None, noise=NoiseSpec.parse(opts.noise, m.fs, m.duration), segment_s=opts.segment_s)
    except Exception as err:  # noqa: BLE001
        return {"failed": one_line(err)}
    pb = d.problem
    steps = d.selected + ([d.rejected] if d.rejected is not None else [])
    models = [_model_spec(pb, cmp.fit, [s.name for s in d.selected[:j]]) for j, cmp in enumerate(d.comparisons)]
    return {"diagnosis": d.as_json(), "models": models[:len(steps)],
            "observed": [{"step": j + 1, "name": s.name, "lr": s.lr, "threshold": s.threshold,
                          "margin": s.lr - s.threshold, "selected": j < len(d.selected)} for j, s in enumerate(steps)],
            "duration": m.duration, "fs": m.fs, "channels": list(m.channels)}


@one_blas_thread
def bootstrap_record(spec: dict, opts: Options, duration: float, fs: float, channels, seed: int) -> dict:
    """One synthetic record of the model ``spec`` diagnosed one step on from that model: the
    rule's margin and every candidate's likelihood ratio."""
    from .diagnose import diagnose
    from .effects import resolve
    from .exact import NoiseSpec
    from .synth import as_measurement, synthesize
    try:
        _load_effects(opts)
        syn = synthesize(opts.model, spec["params"], resolve(spec["effects"]), duration=duration, fs=fs, seed=seed,
                         force_asd=tuple(spec["force_asd"]), sensor_asd=tuple(spec["sensor_asd"]),
                         drift_asd=spec.get("drift_asd"), red_hz=spec.get("red_hz", ()), red_asd=spec.get("red_asd", ()))
        m = as_measurement(syn, channels, path=f"<bootstrap seed {seed}>")
        d = diagnose(m, opts.model, opts.fixed, names=list(opts.candidates) or None,
                     max_steps=1, workers=1, base=spec["base"], segment_s=opts.segment_s,
                     noise=NoiseSpec.parse(opts.noise, m.fs, m.duration))
    except Exception as err:  # noqa: BLE001
        return {"failed": one_line(err), "seed": seed}
    return {"seed": seed, "margin": _margin(d), "selected": d.selected[0].name if d.selected else "",
            "lrs": {c.name: (c.lr if math.isfinite(c.lr) else None) for c in d.candidates},
            "thresholds": {c.name: c.threshold for c in d.candidates}}


@dataclass
class Calibration:
    """The parametric bootstrap of a diagnosis (:func:`calibrate`).

    Attributes
    ----------
    diagnosis : dict
        The record's diagnosis (its JSON).
    steps : list of dict
        Per step the diagnosis took (and the one that stopped it): its candidate, LR, threshold and
        the empirical p-value (1 + #{bootstrap margin >= observed}) / (1 + n) under the model before it.
    false_positive_rate, stated_rate, binomial_sigma : float
        Under the final model: the fraction of bootstrap records in which the rule selects
        anything, the rate the threshold states, sqrt(a (1 - a) / n).
    null : dict
        Per candidate under the final model: its LRs, their quantiles, the fraction above its threshold.
    n : int
        Bootstrap records per step.
    failed : list of dict
        Bootstrap records that could not be diagnosed (seed, reason).
    """

    diagnosis: dict
    steps: list
    false_positive_rate: float
    stated_rate: float
    binomial_sigma: float
    null: dict
    n: int
    failed: list = field(default_factory=list)

    def as_json(self) -> dict:
        return {"steps": self.steps, "false_positive_rate": self.false_positive_rate, "stated_rate": self.stated_rate,
                "binomial_sigma": self.binomial_sigma, "null": self.null, "n": self.n, "failed": self.failed,
                "diagnosis": self.diagnosis}


def calibrate(path: str, n: int = 50, opts: Options = Options(), run=None, seed: int = 1000, say=None,
              quiet: bool = False) -> Calibration:
    """Diagnose ``path``, then for the model of every step (the baseline, each selected model) ``n``
    records synthesized from it (its fitted parameters and noise levels, the drifts and the red
    readout noise of ``--noise`` included; seeds ``seed``, ``seed + 1``, ...), each diagnosed one
    step on from that model with the same noise model."""
    from .diagnose import ALPHA
    say = say or (lambda s: None)
    if not (isinstance(n, int) and n >= 1):
        raise CampaignError(f"-n {n!r}: allowed a whole number of bootstrap records >= 1")
    run = run or Serial()
    say(f"diagnosing {path} ...")
    [(_, start)] = list(run.run(calibrate_start, [(path, opts)]))
    if "failed" in start:
        raise CampaignError(f"{path}: {start['failed']}")
    obs = start["observed"]
    say(f"{path}: diagnosed ({', '.join(o['name'] + (' selected' if o['selected'] else ' rejected') for o in obs)}); "
        f"{n} bootstrap records per step, {n * len(obs)} in all")
    items = [(spec, opts, start["duration"], start["fs"], start["channels"], seed + 10_000 * j + i)
             for j, spec in enumerate(start["models"]) for i in range(n)]
    bar = Progress(len(items), "bootstrap records", quiet)
    results = [None] * len(items)
    for i, res in run.run(bootstrap_record, items):
        results[i] = res
        bar.step(f"seed {items[i][-1]}: " + (res.get("failed") or res["selected"] or "nothing selected"))
    failed = [r for r in results if "failed" in r]
    steps = []
    for j, o in enumerate(obs):
        margins = np.array([r["margin"] for r in results[j * n:(j + 1) * n] if "failed" not in r], float)
        p = (1 + int(np.sum(margins >= o["margin"]))) / (1 + len(margins))
        steps.append({**o, "p_value": p, "bootstrap": len(margins),
                      "bootstrap_selected_fraction": float(np.mean(margins > 0)) if len(margins) else float("nan")})
    last = [r for r in results[(len(obs) - 1) * n:] if "failed" not in r]
    fpr = float(np.mean([r["margin"] > 0 for r in last])) if last else float("nan")
    null = {}
    for name in dict.fromkeys(k for r in last for k in r["lrs"]):
        lrs = np.array([r["lrs"].get(name) if r["lrs"].get(name) is not None else np.nan for r in last], float)
        thr = next(r["thresholds"][name] for r in last if name in r["thresholds"])
        fin = lrs[np.isfinite(lrs)]
        null[name] = {"threshold": thr, "lrs": [_clean(float(v)) for v in lrs],
                      "median": float(np.median(fin)) if len(fin) else None,
                      "q90": float(np.quantile(fin, 0.9)) if len(fin) else None,
                      "q99": float(np.quantile(fin, 0.99)) if len(fin) else None,
                      "above_threshold": float(np.mean(fin > thr)) if len(fin) else None}
    return Calibration(start["diagnosis"], steps, fpr, ALPHA, math.sqrt(ALPHA * (1 - ALPHA) / max(len(last), 1)),
                       null, n, [{"seed": r["seed"], "message": r["failed"]} for r in failed])


def plot_calibration(cal: Calibration, out: Path) -> Path:
    """Each candidate's bootstrap LRs under the final model against its threshold."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(cal.null)
    fig, ax = plt.subplots(figsize=(7, 0.5 + 0.35 * max(len(names), 1)))
    for i, name in enumerate(names):
        v = np.array([x for x in cal.null[name]["lrs"] if x is not None], float)
        ax.plot(np.clip(v, 1e-3, None), np.full(len(v), i), "|", ms=10, alpha=0.6)
        ax.plot([cal.null[name]["threshold"]], [i], "r>", ms=6)
    ax.set_yticks(range(len(names)), names)
    ax.set_xscale("log")
    ax.set_xlabel("likelihood ratio under the fitted model (red: threshold)")
    ax.set_title(f"bootstrap null, {cal.n} records: false-positive rate {cal.false_positive_rate:.3g} "
                 f"(stated {cal.stated_rate:g})")
    fig.tight_layout()
    path = out / "calibration.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# -- 4. how large, how long ------------------------------------------------------------------------
@one_blas_thread
def detect_record(opts: Options, effect: str, param: str, size: float, duration: float, fs: float,
                  seed: int, n_candidates: int) -> dict:
    """One synthetic record with ``effect`` at ``param = size``: the likelihood-ratio test of the
    effect against the model without it (at the diagnosis' first-step threshold for
    ``n_candidates``), the fitted value and its sigma."""
    from .diagnose import threshold
    from .effects import resolve
    from .exact import Problem
    from .fitting import fit
    from .synth import as_measurement, synthesize
    try:
        _load_effects(opts)
        syn = synthesize(opts.model, {**opts.fixed, param: size}, resolve([effect]), duration=duration, fs=fs,
                         seed=seed)
        m = as_measurement(syn, path=f"<{effect} {param}={size:g}, {duration:g} s at {fs:g} Hz, seed {seed}>")
        pb = Problem(m, opts.model, {k: v for k, v in opts.fixed.items() if k != param}, threads=1)
        null = pb.fit()
        res = fit(m, (effect,), model=opts.model, problem=pb)
    except Exception as err:  # noqa: BLE001
        return {"size": size, "duration_s": duration, "fs_hz": fs, "seed": seed, "failed": one_line(err)}
    lr = 2.0 * (res.loglike - null.loglike)
    thr = threshold(len(res.names), n_candidates)
    return {"size": size, "duration_s": duration, "fs_hz": fs, "seed": seed, "lr": lr, "threshold": thr,
            "detected": bool(lr > thr), "value": res.values[param], "sigma": res.errors[param]}


def detectability(effect: str, sizes, durations, rates=(2.0,), seeds: int = 6, opts: Options = Options(),
                  param: str | None = None, run=None, say=None, quiet: bool = False) -> list[dict]:
    """Detection probability and fitted sigma of ``effect`` over ``sizes`` x ``durations`` x
    ``rates``, ``seeds`` records per cell (noise-driven from rest, the synthetic defaults'
    forcing and readout noise): one row per cell."""
    from .candidates import candidates
    from .effects import resolve
    say = say or (lambda s: None)
    run = run or Serial()
    _load_effects(opts)
    eff = resolve([effect])[0]
    names = eff.fit_names()
    if not names:
        raise CampaignError(f"--effect {effect}: it has no parameter to size")
    param = param or names[0]
    if param not in names:
        raise CampaignError(f"--param {param!r}: not a parameter of {effect}: allowed " + ", ".join(names))
    for label, vals in (("--sizes", sizes), ("--durations", durations), ("--rates", rates)):
        if not len(vals):
            raise CampaignError(f"{label}: allowed a comma-separated list of one or more numbers")
    for label, vals in (("--durations", durations), ("--rates", rates)):
        bad = [v for v in vals if not (v > 0 and math.isfinite(v))]
        if bad:
            raise CampaignError(f"{label} {bad[0]!r}: allowed positive numbers")
    if not (isinstance(seeds, int) and seeds >= 1):
        raise CampaignError(f"--seeds {seeds!r}: allowed a whole number >= 1")
    nc = len(candidates(opts.model))
    items = [(opts, effect, param, float(s), float(d), float(r), 1 + i, nc)
             for s in sizes for d in durations for r in rates for i in range(seeds)]
    say(f"detectability of {effect} ({param}): {len(sizes)} sizes x {len(durations)} durations x {len(rates)} rates "
        f"x {seeds} seeds = {len(items)} records")
    bar = Progress(len(items), "records", quiet)
    results = [None] * len(items)
    for i, res in run.run(detect_record, items):
        results[i] = res
        bar.step(f"{param}={items[i][3]:g}, {items[i][4]:g} s at {items[i][5]:g} Hz, seed {items[i][6]}")
    rows = []
    for s in sizes:
        for d in durations:
            for r in rates:
                cell = [x for x in results if x["size"] == s and x["duration_s"] == d and x["fs_hz"] == r]
                ok = [x for x in cell if "failed" not in x]
                sig = np.array([x["sigma"] for x in ok], float)
                val = np.array([x["value"] for x in ok], float)
                rows.append({"effect": effect, "param": param, "size": s, "duration_s": d, "fs_hz": r,
                             "records": len(cell), "failed": len(cell) - len(ok),
                             "detection_probability": float(np.mean([x["detected"] for x in ok])) if ok else float("nan"),
                             "sigma_median": float(np.nanmedian(sig)) if np.isfinite(sig).any() else float("nan"),
                             "no_sigma": int(np.sum(~np.isfinite(sig))),
                             "rms_error": float(np.sqrt(np.mean((val - s) ** 2))) if ok else float("nan"),
                             "lr_median": float(np.median([x["lr"] for x in ok])) if ok else float("nan")})
    return rows


def plot_detectability(rows, out: Path) -> Path:
    """Heat maps of the detection probability (and the median fitted sigma) over size x duration,
    one row of panels per sample rate."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    sizes = sorted({r["size"] for r in rows})
    durs = sorted({r["duration_s"] for r in rows})
    rates = sorted({r["fs_hz"] for r in rows})
    fig, axes = plt.subplots(len(rates), 2, figsize=(10, 3.2 * len(rates)), squeeze=False)
    for k, fs in enumerate(rates):
        P = np.full((len(sizes), len(durs)), np.nan)
        S = np.full_like(P, np.nan)
        for r in rows:
            if r["fs_hz"] == fs:
                P[sizes.index(r["size"]), durs.index(r["duration_s"])] = r["detection_probability"]
                S[sizes.index(r["size"]), durs.index(r["duration_s"])] = r["sigma_median"]
        for ax, M, title, kw in ((axes[k, 0], P, "detection probability", {"vmin": 0, "vmax": 1}),
                                 (axes[k, 1], S, "median fitted sigma", {})):
            im = ax.imshow(M, origin="lower", aspect="auto", cmap="viridis", **kw)
            ax.set_xticks(range(len(durs)), [f"{d:g}" for d in durs])
            ax.set_yticks(range(len(sizes)), [f"{s:g}" for s in sizes])
            ax.set_xlabel("record length [s]")
            ax.set_ylabel(rows[0]["param"])
            ax.set_title(f"{title}, {fs:g} Hz")
            for (i, j), v in np.ndenumerate(M):
                if np.isfinite(v):  # (dark text on the bright end of the map)
                    ax.text(j, i, f"{v:.2g}", ha="center", va="center", fontsize=8,
                            color="k" if im.norm(v) > 0.6 else "w")
            fig.colorbar(im, ax=ax)
    fig.suptitle(f"{rows[0]['effect']}: where detectability ends")
    fig.tight_layout()
    path = out / "detectability.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
