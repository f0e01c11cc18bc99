"""One task of the reproduction: a stream, its normalisation ranges, and every run (a learner setting) over them.

A *task* is ``{"source": ..., "coder": {"n", "eta", "seed"}, "runs": [run, ...]}`` (the
source: :mod:`engine.paper.streams`); a *run* is ``{"learner": "td" | "tidbd",
"alpha_factors": [k, ...], "theta"?, "per_gvf"?, "snapshots"?}``. The worker
(:func:`execute_task`) builds the stream and its ranges once, then learns each run through its own
:class:`~engine.pipeline.HordePipeline`.

How a run learns: through :class:`engine.pipeline.HordePipeline`
------------------------------------------------------------------
Every run learns its stream with ``HordePipeline.learn_batch(times, values, cumulants)``
(:func:`learn_stream`; in chunks, which ``tests/test_pipeline.py`` proves equal to one
reading at a time): the pipeline normalises each reading, codes it and learns the
transition from the previous one (reading *k* is ``S_{k-1} -> S_k``; then every GVF predicts
for ``S_k``). The pipeline's ranges are the task's (:func:`engine.paper.streams.stream_ranges`:
by default the healthy session's minima and maxima, the paper having normalised offline), its
profile the task's coder (``prototypes = n``, ``active_ratio = eta``, ``seed``).

What the paper needs beyond the service's profile goes through the pipeline's own arguments:

1. **Cumulants** (``learn_batch``'s ``cumulants``): the paper's are the raw readings; the
   pipeline's default, the normalised ones (the GVFs of a device predict its normalised sensors).
2. **A Horde built outside the profile** (``HordePipeline(horde=...)``, :func:`run_horde`),
   built from the task's :class:`engine.profile.EngineProfile` as the pipeline builds its own,
   except in three points:

   a. *Several step sizes in one Horde.* TD's sweep learns the 11 step sizes of Table 1 side by
      side, one block of 108 GVFs per step size over the same features (the cumulants tiled),
      and so do experiment 4's runs (one block per initial step size); TD's trials use one step
      size per GVF. The pipeline's own Horde has one GVF per sensor and one scalar ``alpha``.
   b. *Step sizes above the profile's bound.* Table 1's grid reaches ``alpha = 1.024 / (n
      eta)``; :class:`EngineProfile` refuses ``alpha`` above ``1 / n_active`` (TD: ``(1 - gamma
      lam) / n_active``), which is right for a service whose learner must not diverge; the
      paper's sweep is there to show where TD does.
   c. *Meta step sizes above the profile's bound.* Experiment 4 runs TIDBD with ``theta`` up to
      0.16; the profile's bound on ``theta`` is for a service's learner, float32 too, on a
      stream without end; the paper's runs are float64 and 6,792 readings long.

Before issue 16 a run drove the coder and the Horde itself in the pipeline's order; the
results (``results.json`` and every saved array of ``--tiny``, simulated and CSV) are bit for
bit those of before. ``seconds_per_step`` is now a reading through the whole pipeline
(normalising and coding included), where it was the Horde's update and prediction alone.

Examples
--------
>>> from engine.mpl import MPLSession
>>> stream = MPLSession(duration_s=30.0, seed=1).generate()
>>> ranges = (stream.values.min(axis=0), stream.values.max(axis=0))
>>> coder = {"n": 300, "eta": 0.05, "seed": 1}
>>> pipeline = run_pipeline(ranges, coder, {"learner": "td", "alpha_factors": [0.5, 1.0]}, stream.sensor_names)
>>> predictions, _, _ = learn_stream(pipeline, stream, np.tile(stream.values, (1, 2)), set(), None)
>>> predictions.shape, pipeline.profile.n_active, float(abs(predictions[0]).max())
((113, 216), 15, 0.0)

TD at ``k = 1`` with the pipeline's own (normalised) cumulants is ``HordePipeline.learn``, bit for bit:

>>> reference = task_pipeline(ranges, coder, stream.sensor_names)
>>> learned = [reference.learn(t, values).predictions for t, values in zip(stream.times, stream.values)]
>>> pipeline = run_pipeline(ranges, coder, {"learner": "td", "alpha_factors": [1.0]}, stream.sensor_names)
>>> same, _, _ = learn_stream(pipeline, stream, pipeline.normalise(stream.values), set(), None)
>>> bool(np.array_equal(same, np.array(learned))), pipeline.steps == reference.steps
(True, True)
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import tempfile
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import numpy as np

from engine.coding import SelectiveKanervaCoder
from engine.datasets import SensorStream
from engine.evaluation import normalised_errors, per_period, relative_errors, rms_per_step
from engine.horde import Horde
from engine.paper.streams import (fault_indices, gap_limit_s, load_stream, recording_gaps, segment_returns,
                                  snapshot_steps, stream_ranges)
from engine.pipeline import HordePipeline
from engine.profile import EngineProfile

__all__ = ["GAMMA", "TAU", "THETA", "task_profile", "task_pipeline", "run_horde", "run_pipeline", "learn_stream",
           "execute_task", "load_run", "run_key", "Scheduler"]

GAMMA = 0.9
TAU = 1e4
#: TIDBD's meta step size where a run does not set one (the paper's).
THETA = 0.01
HISTOGRAM_BINS = 48
#: Readings coded per matrix product (memory: chunk x n prototypes float64).
_CODING_CELLS = 2_000_000
#: A run's pipeline takes no snapshots of its own (the paper's are at given steps).
_NO_SNAPSHOTS = 2**62


# --------------------------------------------------------------------------- features and learning
def task_profile(coder: dict) -> EngineProfile:
    """The profile of a task's pipelines: its coder (``n``, ``eta``, ``seed``), gamma, tau, float64."""
    return EngineProfile(prototypes=coder["n"], active_ratio=coder["eta"], learner="td", gamma=GAMMA, lam=0.0,
                         theta=THETA, tau=TAU, dtype="float64", seed=coder["seed"])


def task_pipeline(ranges, coder: dict, sensor_names=None, horde: Horde | None = None,
                  max_gap_s: float | None = None) -> HordePipeline:
    """A pipeline over the task's ranges ``(low, high)`` and coder (see the module); no snapshots of its own.

    ``max_gap_s``: a recording's gap limit (:func:`engine.paper.streams.gap_limit_s`): a reading more than
    that after the previous one starts a new episode; None (the simulated session): never.
    """
    return HordePipeline(ranges[0], ranges[1], task_profile(coder), sensor_names, snapshot_every=_NO_SNAPSHOTS,
                         horde=horde, max_gap_s=max_gap_s)


def run_horde(profile: EngineProfile, n_features: int, run: dict, n_sensors: int) -> Horde:
    """The run's Horde: built from the task's profile as ``HordePipeline`` builds its own, with the
    run's learner and ``theta``, and one block of ``n_sensors`` GVFs per step size ``k / n_active``
    (or one ``k`` per GVF)."""
    profile = profile.with_overrides(learner=run["learner"])
    factors = np.asarray(run["alpha_factors"], dtype=np.float64)
    alphas = factors / profile.n_active
    n_gvfs = len(factors) if run.get("per_gvf") else n_sensors * len(factors)
    alpha = alphas if run.get("per_gvf") else np.repeat(alphas, n_sensors)
    return Horde(n_gvfs, n_features, learner=profile.learner, gamma=profile.gamma, lam=profile.lam,
                 alpha=alpha, theta=run.get("theta", THETA), tau=profile.tau, dtype=np.dtype(profile.dtype))


def run_pipeline(ranges, coder: dict, run: dict, sensor_names, max_gap_s: float | None = None) -> HordePipeline:
    """The pipeline one run learns through: the task's coder, the run's Horde (:func:`run_horde`)."""
    profile = task_profile(coder)
    n_features = SelectiveKanervaCoder(n_dims=len(ranges[0]), n_prototypes=profile.prototypes,
                                       n_active=profile.n_active, seed=profile.seed).n_features
    return task_pipeline(ranges, coder, sensor_names, run_horde(profile, n_features, run, len(ranges[0])), max_gap_s)


def learn_stream(pipeline: HordePipeline, stream: SensorStream, cumulants: np.ndarray, snapshot_at: set, summarise):
    """Learn a stream with ``pipeline.learn_batch``; returns (predictions, snapshots, seconds per reading).

    Reading *k* (k >= 1) is the transition ``S_{k-1} -> S_k`` with cumulants ``C_k``; then every
    GVF predicts for ``S_k`` (the prediction at ``S_k`` before ``S_k -> S_{k+1}``, the paper's).
    After reading *k* (so after *k* updates), ``summarise(horde)`` is taken if ``k`` is in ``snapshot_at``.
    The stream goes in chunks of at most ``_CODING_CELLS / n`` readings (the coder's distance
    matrix), cut after every snapshot step.
    """
    n_steps = stream.n_steps
    predictions = np.empty((n_steps, pipeline.horde.n_gvfs))
    chunk = max(1, _CODING_CELLS // pipeline.profile.prototypes)
    cuts = sorted({0, n_steps} | set(range(0, n_steps, chunk)) | {k + 1 for k in snapshot_at if k < n_steps})
    taken = []
    started = time.perf_counter()
    for a, b in zip(cuts, cuts[1:]):
        learned = pipeline.learn_batch(stream.times[a:b], stream.values[a:b], cumulants[a:b])
        predictions[a:b] = [reading.predictions for reading in learned]
        if b - 1 in snapshot_at:
            taken.append(summarise(pipeline.horde))
    return predictions, taken, (time.perf_counter() - started) / max(1, n_steps - 1)


def _step_size_summary(step_sizes: np.ndarray, updated: np.ndarray, elbow: list[int], bins: np.ndarray) -> dict:
    """Histograms (updated / never-updated features) and statistics, all, elbow and other GVFs."""
    other = [i for i in range(step_sizes.shape[0]) if i not in set(elbow)]
    summary = {}
    for group, rows in (("all", list(range(step_sizes.shape[0]))), ("elbow", elbow), ("other", other)):
        block = step_sizes[rows]
        learned, never = block[:, updated].ravel(), block[:, ~updated].ravel()
        clipped = lambda values: np.clip(values, bins[0], bins[-1])  # noqa: E731 - edge bins hold the tails
        summary[group] = {
            "hist_updated": np.histogram(clipped(learned), bins)[0].tolist(),
            "hist_never": np.histogram(clipped(never), bins)[0].tolist(),
            "min": float(block.min()),
            "max": float(block.max()),
            "mean": float(block.mean()),
            "mean_updated": float(learned.mean()) if learned.size else float("nan"),
            "max_updated": float(learned.max()) if learned.size else float("nan"),
            "min_updated": float(learned.min()) if learned.size else float("nan"),
            "log_std_updated": float(np.log(learned).std()) if learned.size else float("nan"),
        }
    summary["n_updated_features"] = int(updated.sum())
    return summary


def _errors(returns: np.ndarray, predictions: np.ndarray, periods) -> dict:
    """Per-step, per-period and per-GVF errors of one block of predictions (same columns as returns)."""
    out = {}
    for kind, errors in (("paper", relative_errors(returns, predictions)),
                         ("normalised", normalised_errors(returns, predictions))):
        per_step = rms_per_step(errors)
        out[f"{kind}_per_step"] = per_step
        out[f"{kind}_mean"] = float(np.nanmean(per_step))
        out[f"{kind}_per_period"] = per_period(per_step, periods)
        out[f"{kind}_per_gvf"] = np.nanmean(errors**2, axis=0)
    return out


def _execute_run(task: dict, run: dict, stream: SensorStream, ranges, returns: np.ndarray) -> dict:
    n_sensors = stream.n_sensors
    pipeline = run_pipeline(ranges, task["coder"], run, stream.sensor_names, gap_limit_s(task["source"], stream))
    n_blocks = pipeline.horde.n_gvfs // n_sensors
    alphas = np.asarray(run["alpha_factors"], dtype=np.float64) / pipeline.profile.n_active
    elbow = fault_indices(task["source"], stream.sensor_names)
    snapshots = set(snapshot_steps(stream)) if run.get("snapshots") else set()
    bins = np.logspace(math.log10(alphas.min()) - 3, math.log10(alphas.max()) + 1.5, HISTOGRAM_BINS + 1)
    summarise = lambda h: _step_size_summary(h.step_sizes(), h.updated_features(), elbow, bins)  # noqa: E731
    cumulants = np.tile(stream.values, (1, n_blocks)) if n_blocks > 1 else stream.values
    predictions, taken, seconds_per_step = learn_stream(pipeline, stream, cumulants, snapshots, summarise)
    gaps = recording_gaps(task["source"], stream)
    if pipeline.gaps != len(gaps):  # the returns are cut at exactly these gaps: the episodes must be the same
        raise RuntimeError(f"the pipeline started {pipeline.gaps} episode(s) at gaps, the returns are cut at "
                           f"{len(gaps)} gap(s)")
    working = [i for i in range(n_sensors) if i not in set(elbow)]
    blocks = []
    for b in range(n_blocks):
        block_predictions = predictions[:, b * n_sensors : (b + 1) * n_sensors]
        block = {"all": _errors(returns, block_predictions, stream.periods)}
        if task["source"].get("fault"):
            block["working"] = _errors(returns[:, working], block_predictions[:, working], stream.periods)
        blocks.append(block)
    return {"blocks": blocks, "snapshots": taken, "snapshot_steps": sorted(snapshots),
            "bins": bins.tolist(), "seconds_per_step": seconds_per_step, "n_active": pipeline.profile.n_active,
            "episodes_at_gaps": int(pipeline.gaps), "gap_steps": [gap.index for gap in gaps]}


def execute_task(task: dict, runs_dir: str) -> list[str]:
    """Worker: build the stream and its ranges once, then do every missing run of the task."""
    stream = load_stream(task["source"])
    ranges = stream_ranges(task["source"], stream)
    returns = segment_returns(task["source"], stream, GAMMA)  # never across a gap
    done = []
    for run in task["runs"]:
        key = run_key(task, run)
        path = Path(runs_dir) / f"{key}.npz"
        if not path.exists():
            _save(path, _execute_run(task, run, stream, ranges, returns))
        done.append(key)
    return done


# --------------------------------------------------------------------------- the runs cache
def run_key(task: dict, run: dict) -> str:
    """A stable key of one run's parameters (its file name under ``runs/``)."""
    text = json.dumps({"source": task["source"], "coder": task["coder"], "run": run}, sort_keys=True)
    label = f"{run['learner']}-{task['coder']['n']}-{task['coder']['eta']}-{task['source'].get('fault') or 'healthy'}"
    return f"{label}-{hashlib.sha1(text.encode()).hexdigest()[:12]}"


def _save(path: Path, result: dict) -> None:
    """Arrays into the npz, everything else as JSON beside them; atomic rename."""
    arrays: dict[str, np.ndarray] = {}
    meta = _strip_arrays(result, arrays, "")
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as handle:
        np.savez_compressed(handle, __meta__=np.array(json.dumps(meta)), **arrays)
    os.replace(handle.name, path)


def _strip_arrays(value, arrays: dict, prefix: str):
    if isinstance(value, np.ndarray):
        arrays[prefix] = value
        return {"__array__": prefix}
    if isinstance(value, dict):
        return {k: _strip_arrays(v, arrays, f"{prefix}/{k}") for k, v in value.items()}
    if isinstance(value, list):
        return [_strip_arrays(v, arrays, f"{prefix}/{i}") for i, v in enumerate(value)]
    return value


def load_run(path: Path) -> dict:
    """A run saved by :func:`execute_task`."""
    with np.load(path) as data:
        return _restore(json.loads(str(data["__meta__"])), data)


def _restore(value, data):
    if isinstance(value, dict):
        if set(value) == {"__array__"}:
            return data[value["__array__"]]
        return {k: _restore(v, data) for k, v in value.items()}
    if isinstance(value, list):
        return [_restore(v, data) for v in value]
    return value


# --------------------------------------------------------------------------- scheduling
def _task_cost(task: dict, n_steps: int) -> float:
    """Relative cost for the ETA: steps x (active features x GVFs, plus coding)."""
    n_active = task["coder"]["n"] * task["coder"]["eta"]
    gvfs = sum((1 if run.get("per_gvf") else len(run["alpha_factors"])) * (3 if run["learner"] == "tidbd" else 1)
               for run in task["runs"])
    return n_steps * (n_active * gvfs + task["coder"]["n"] / 10)


class Scheduler:
    """Runs tasks on a process pool, skipping finished runs, with progress and ETA on stderr."""

    def __init__(self, out_dir: Path, workers: int, n_steps: int, log=sys.stderr):
        self.runs_dir = out_dir / "runs"
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.workers = workers
        self.n_steps = n_steps
        self.log = log

    def missing(self, task: dict) -> dict | None:
        runs = [run for run in task["runs"] if not (self.runs_dir / f"{run_key(task, run)}.npz").exists()]
        return dict(task, runs=runs) if runs else None

    def run(self, phase: str, tasks: list[dict]) -> list[list[dict]]:
        """Execute ``tasks`` (skipping what is done); return each task's run results in order."""
        todo = [t for t in (self.missing(task) for task in tasks) if t is not None]
        total = sum(_task_cost(t, self.n_steps) for t in todo)
        print(f"[{phase}] {len(tasks)} tasks, {len(tasks) - len(todo)} already done", file=self.log, flush=True)
        if todo:
            self._execute(phase, todo, total)
        return [[load_run(self.runs_dir / f"{run_key(task, run)}.npz") for run in task["runs"]] for task in tasks]

    def _execute(self, phase: str, todo: list[dict], total: float) -> None:
        started, done_cost = time.perf_counter(), 0.0
        if self.workers <= 1:
            for i, task in enumerate(todo, 1):
                execute_task(task, str(self.runs_dir))
                done_cost += _task_cost(task, self.n_steps)
                self._progress(phase, i, len(todo), done_cost, total, started)
            return
        with ProcessPoolExecutor(max_workers=self.workers) as pool:
            pending = {pool.submit(execute_task, task, str(self.runs_dir)): task for task in todo}
            finished = 0
            while pending:
                completed, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in completed:
                    future.result()
                    finished += 1
                    done_cost += _task_cost(pending.pop(future), self.n_steps)
                    self._progress(phase, finished, len(todo), done_cost, total, started)

    def _progress(self, phase, finished, count, done_cost, total, started) -> None:
        elapsed = time.perf_counter() - started
        eta = elapsed * (total - done_cost) / done_cost if done_cost else float("nan")
        print(f"[{phase}] {finished}/{count} tasks, {elapsed:6.0f} s elapsed, ETA {eta:6.0f} s",
              file=self.log, flush=True)
