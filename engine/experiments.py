"""The paper's four experiments on the simulated MPL session (or a recorded CSV).

``hordewatch reproduce [--tiny | --quick | --full] [--data FILE.csv] --out DIR`` runs

1. the TD sweep over Table 1's grid (prototypes ``n`` x ratio ``eta`` x 11 step sizes
   ``alpha = k / (n eta)``) and TIDBD's sweep over ``n`` x ``eta``; the best setting of
   each; per-GVF TD step sizes (the best ``k`` of each GVF at TD's best setting); then
   independent trials of both learners, RMSE per rest/movement period (the paper's and
   a normalised one) and TIDBD's step-size distributions at four snapshots;
2. the four elbow sensors stuck from the start (``N(1, 0.5)``): step-size
   distributions of the elbow GVFs against the other 104;
3. the same four broken (``N(0, 10)``): step sizes, and RMSE on the 104 working sensors
   for TD and TIDBD;
4. sensitivity: accumulated RMSE against the initial step size for TD and for TIDBD with
   ``theta`` in {0.005, 0.01, 0.02, 0.04, 0.08, 0.16};

and writes ``report.html``, ``report.md`` and ``results.json`` (see :mod:`engine.report`).

Protocol
--------
Cumulants are the raw readings (108 GVFs, gamma 0.9, lambda 0). The Kanerva coder sees
the readings min-max normalised over the whole stream (the paper computed offline; a
faulty stream is normalised over its own, faulty, values). Predictions are made at
``S_t`` before the update of ``S_t -> S_{t+1}``. Trial *k* uses session seed *k* (sensor
noise and pattern jitter), coder seed *k*, and fault seed *k*; the sweep is trial 0.
Settings are ranked by the mean over steps of the per-step RMSE, per-GVF TD step sizes by
each GVF's mean squared error, both in the normalised form by default (``--select
paper`` uses the paper's errors divided by ``|G_t|``, as the paper did: on the simulated
session that picks the smallest step size, since a prediction of about 0 has a
relative error of about 1 everywhere, which beats any learned prediction where a return
is near 0).

Every finished run is saved under ``DIR/runs/<key>.npz`` (key: a hash of its
parameters) and skipped when the command is run again, so an interrupted run resumes.
Runs go to a ``ProcessPoolExecutor``; progress and an ETA are printed on stderr.

Examples
--------
>>> TINY.n_steps, len(TINY.prototypes) * len(TINY.etas)
(679, 2)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import tempfile
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from engine.datasets import MinMaxNormaliser, Period, SensorStream, read_csv
from engine.evaluation import discounted_returns, normalised_errors, per_period, relative_errors, rms_per_step
from engine.faults import Broken, Stuck
from engine.mpl import SENSOR_GROUPS, SENSOR_NAMES, STEP_SECONDS, MPLSession, session_periods

__all__ = ["Config", "TINY", "QUICK", "FULL", "run_all", "main", "load_stream"]

GAMMA = 0.9
PAPER_ALPHA_FACTORS = (0.001, 0.002, 0.004, 0.008, 0.016, 0.032, 0.064, 0.128, 0.256, 0.512, 1.024)
PAPER_THETAS = (0.005, 0.01, 0.02, 0.04, 0.08, 0.16)
SNAPSHOT_LABELS = ("initialisation", "after movement 1", "after movement 2", "end")
HISTOGRAM_BINS = 48


@dataclass(frozen=True)
class Config:
    """One size of the reproduction: grid, trials and session length.

    Parameters
    ----------
    name
        ``tiny``, ``quick`` or ``full``.
    duration_s, step_s
        The simulated session (ignored with ``--data``).
    prototypes, etas, alpha_factors
        Table 1's grid: ``n``, ``eta`` and ``k`` of ``alpha = k / (n eta)``.
    n_trials
        Independent trials of both learners at their best settings (experiment 1).
    fault_trials
        Trials of experiments 2 and 3.
    sensitivity_factors, thetas
        Experiment 4's initial step sizes ``k / (n eta)`` and meta step sizes.
    workers
        Processes.
    """

    name: str
    duration_s: float
    step_s: float
    prototypes: tuple[int, ...]
    etas: tuple[float, ...]
    alpha_factors: tuple[float, ...]
    n_trials: int
    fault_trials: int
    sensitivity_factors: tuple[float, ...]
    thetas: tuple[float, ...] = PAPER_THETAS
    workers: int = 2

    @property
    def n_steps(self) -> int:
        return int(math.floor(self.duration_s / self.step_s + 1e-9))


TINY = Config("tiny", 1800.0, 10 * STEP_SECONDS, (200, 400), (0.05,), (0.016, 0.128, 1.024), 2, 1,
              (0.016, 0.256), (0.01, 0.16), workers=1)
QUICK = Config("quick", 1800.0, STEP_SECONDS, (2500, 5000, 10000, 20000), (0.008, 0.032), PAPER_ALPHA_FACTORS, 5, 3,
               PAPER_ALPHA_FACTORS[::2])
FULL = Config("full", 1800.0, STEP_SECONDS, (10000, 20000, 30000, 40000), (0.001, 0.002, 0.004, 0.008, 0.016, 0.032),
              PAPER_ALPHA_FACTORS, 30, 30, PAPER_ALPHA_FACTORS)
CONFIGS = {config.name: config for config in (TINY, QUICK, FULL)}


# --------------------------------------------------------------------------- data
def load_stream(source: dict) -> SensorStream:
    """The healthy or faulty stream of one run, from its source description."""
    if source["kind"] == "csv":
        stream = read_csv(source["path"])
        if not stream.periods:
            stream.periods = _default_periods(stream)
    else:
        stream = MPLSession(duration_s=source["duration_s"], step_s=source["step_s"], seed=source["seed"]).generate()
    fault = source.get("fault")
    if fault:
        fault_class = {"stuck": Stuck, "broken": Broken}[fault]
        injected = fault_class(elbow_indices(stream.sensor_names), start=0, seed=source["seed"])
        stream = stream.with_values(injected.apply(stream.values))
    return stream


def _default_periods(stream: SensorStream) -> list[Period]:
    """The paper's schedule where the recording has its step length, else thirds."""
    step = float(np.median(np.diff(stream.times))) if stream.n_steps > 1 else STEP_SECONDS
    periods = session_periods(stream.n_steps, step)
    if len(periods) >= 4:
        return periods
    third = stream.n_steps // 3
    return [Period("part 1", 0, third), Period("part 2", third, 2 * third), Period("part 3", 2 * third, stream.n_steps)]


def elbow_indices(sensor_names) -> list[int]:
    """The elbow sensors by MPL name, or the first four columns of other data."""
    names = list(sensor_names)
    elbow = [SENSOR_NAMES[i] for i in SENSOR_GROUPS["elbow"]]
    if all(name in names for name in elbow):
        return [names.index(name) for name in elbow]
    return list(range(min(4, len(names))))


def snapshot_steps(stream: SensorStream) -> list[int]:
    """Steps (number of updates done) of the four step-size snapshots."""
    names = {period.name: period for period in stream.periods}
    ends = [names[f"movement {k}"].stop if f"movement {k}" in names else stream.n_steps * k // 3 for k in (1, 2)]
    return [0, *ends, stream.n_steps - 1]


# --------------------------------------------------------------------------- a run
def run_key(task: dict, run: dict) -> str:
    """A stable key of one run's parameters (its file name under ``runs/``)."""
    text = json.dumps({"source": task["source"], "coder": task["coder"], "run": run}, sort_keys=True)
    label = f"{run['learner']}-{task['coder']['n']}-{task['coder']['eta']}-{task['source'].get('fault') or 'healthy'}"
    return f"{label}-{hashlib.sha1(text.encode()).hexdigest()[:12]}"


def _encode(stream: SensorStream, coder_spec: dict) -> np.ndarray:
    from engine.coding import SelectiveKanervaCoder

    observations = MinMaxNormaliser.from_calibration(stream.values).transform(stream.values, count_clipped=False)
    n_active = max(1, int(round(coder_spec["n"] * coder_spec["eta"])))
    coder = SelectiveKanervaCoder(stream.n_sensors, coder_spec["n"], n_active, seed=coder_spec["seed"])
    chunk = max(1, 2_000_000 // coder_spec["n"])
    return np.vstack([coder.encode_batch(observations[i : i + chunk]) for i in range(0, stream.n_steps, chunk)])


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


def _learn(active, values, horde, snapshots, summarise) -> tuple[np.ndarray, list, float]:
    """Run a Horde over the stream; predictions at S_t before each update."""
    n_steps, n_blocks = values.shape[0], horde.n_gvfs // values.shape[1]
    cumulants = np.tile(values, (1, n_blocks)) if n_blocks > 1 else values
    predictions = np.empty((n_steps, horde.n_gvfs))
    taken = []
    started = time.perf_counter()
    for t in range(n_steps - 1):
        if t in snapshots:
            taken.append(summarise(horde))
        predictions[t] = horde.predict(active[t])
        horde.update(active[t], active[t + 1], cumulants[t + 1])
    predictions[-1] = horde.predict(active[-1])
    if n_steps - 1 in snapshots:
        taken.append(summarise(horde))
    return predictions, taken, (time.perf_counter() - started) / max(1, n_steps - 1)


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


def _execute_run(task: dict, run: dict, stream: SensorStream, active: np.ndarray, returns: np.ndarray) -> dict:
    from engine.horde import Horde

    n_sensors, n_active = stream.n_sensors, active.shape[1]
    factors = np.asarray(run["alpha_factors"], dtype=np.float64)  # one per block, or one per GVF
    alphas = factors / n_active
    n_blocks = 1 if run.get("per_gvf") else len(factors)
    alpha = alphas if run.get("per_gvf") else np.repeat(alphas, n_sensors)
    horde = Horde(n_sensors * n_blocks, task["coder"]["n"], learner=run["learner"], gamma=GAMMA,
                  alpha=alpha, theta=run.get("theta", 0.01), tau=1e4)
    elbow = elbow_indices(stream.sensor_names)
    snapshots = set(snapshot_steps(stream)) if run.get("snapshots") else set()
    bins = np.logspace(math.log10(alphas.min()) - 3, math.log10(alphas.max()) + 1.5, HISTOGRAM_BINS + 1)
    summarise = lambda h: _step_size_summary(h.step_sizes(), h.updated_features(), elbow, bins)  # noqa: E731
    predictions, taken, seconds_per_step = _learn(active, stream.values, horde, snapshots, summarise)
    working = [i for i in range(n_sensors) if i not in set(elbow)]
    blocks = []
    for b in range(n_blocks):
        block_predictions = predictions[:, b * n_sensors : (b + 1) * n_sensors]
        block = {"all": _errors(returns, block_predictions, stream.periods)}
        if task["source"].get("fault"):
            block["working"] = _errors(returns[:, working], block_predictions[:, working], stream.periods)
        blocks.append(block)
    return {"blocks": blocks, "snapshots": taken, "snapshot_steps": sorted(snapshots),
            "bins": bins.tolist(), "seconds_per_step": seconds_per_step, "n_active": n_active}


def execute_task(task: dict, runs_dir: str) -> list[str]:
    """Worker: build the stream and the features once, then do every missing run of the task."""
    stream = load_stream(task["source"])
    active = _encode(stream, task["coder"])
    returns = discounted_returns(stream.values, GAMMA)
    done = []
    for run in task["runs"]:
        key = run_key(task, run)
        path = Path(runs_dir) / f"{key}.npz"
        if not path.exists():
            _save(path, _execute_run(task, run, stream, active, returns))
        done.append(key)
    return done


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


# --------------------------------------------------------------------------- experiments
def _source(config: Config, data: str | None, trial: int, fault: str | None = None) -> dict:
    if data:
        return {"kind": "csv", "path": str(Path(data).resolve()), "seed": trial, "fault": fault}
    return {"kind": "mpl", "duration_s": config.duration_s, "step_s": config.step_s, "seed": trial, "fault": fault}


def _coder(n: int, eta: float, trial: int) -> dict:
    return {"n": int(n), "eta": float(eta), "seed": int(trial)}


def _tidbd_run(factor: float = 1.0, theta: float = 0.01, snapshots: bool = True) -> dict:
    return {"learner": "tidbd", "alpha_factors": [factor], "theta": theta, "snapshots": snapshots}


def sweep_tasks(config: Config, data: str | None) -> list[dict]:
    """Experiment 1, step 1: every (n, eta) with TD at every step size and TIDBD, trial 0."""
    td = {"learner": "td", "alpha_factors": list(config.alpha_factors)}
    return [{"source": _source(config, data, 0), "coder": _coder(n, eta, 0), "runs": [td, _tidbd_run(snapshots=False)]}
            for n in config.prototypes for eta in config.etas]


def summarise_sweep(config: Config, tasks: list[dict], results: list[list[dict]], criterion: str = "normalised") -> dict:
    """Best settings, per-GVF TD step sizes and the spread of the RMSE over the sweep.

    ``criterion`` (``"normalised"`` or ``"paper"``) is the error that ranks the settings and
    the per-GVF step sizes; the spreads (sigma) are of the paper's RMSE, as in the paper.
    """
    settings = []
    for task, (td, tidbd) in zip(tasks, results):
        settings.append({
            "n": task["coder"]["n"], "eta": task["coder"]["eta"], "n_active": td["n_active"],
            "td_paper": [b["all"]["paper_mean"] for b in td["blocks"]],
            "td_normalised": [b["all"]["normalised_mean"] for b in td["blocks"]],
            "td_per_gvf": np.array([b["all"][f"{criterion}_per_gvf"] for b in td["blocks"]]),
            "tidbd_paper": tidbd["blocks"][0]["all"]["paper_mean"],
            "tidbd_normalised": tidbd["blocks"][0]["all"]["normalised_mean"],
        })
    best_td = min(range(len(settings)), key=lambda i: np.nanmin(settings[i][f"td_{criterion}"]))
    best_tidbd = min(range(len(settings)), key=lambda i: settings[i][f"tidbd_{criterion}"])
    per_gvf = settings[best_td]["td_per_gvf"]
    per_gvf = np.where(np.isnan(per_gvf), np.inf, per_gvf)
    factors = np.asarray(config.alpha_factors)[np.argmin(per_gvf, axis=0)]
    td_all = [v for s in settings for v in s["td_paper"]]
    td_best = [np.nanmin(s["td_paper"]) for s in settings]
    for s in settings:
        del s["td_per_gvf"]
    return {
        "criterion": criterion,
        "alpha_factors": list(config.alpha_factors),
        "settings": settings,
        "best_td": {k: settings[best_td][k] for k in ("n", "eta", "n_active")},
        "best_tidbd": {k: settings[best_tidbd][k] for k in ("n", "eta", "n_active")},
        "td_alpha_factor_per_gvf": factors.tolist(),
        "sigma": {"td_all": float(np.nanstd(td_all)), "td_best_alpha": float(np.nanstd(td_best)),
                  "tidbd": float(np.nanstd([s["tidbd_paper"] for s in settings]))},
    }


def trial_tasks(config: Config, data, sweep: dict, fault: str | None, n_trials: int) -> list[dict]:
    """Both learners at their best settings (TD with per-GVF step sizes), one task per trial and learner setting."""
    td_run = {"learner": "td", "alpha_factors": sweep["td_alpha_factor_per_gvf"], "per_gvf": True}
    tasks = []
    for trial in range(n_trials):
        td_coder = _coder(sweep["best_td"]["n"], sweep["best_td"]["eta"], trial)
        tidbd_coder = _coder(sweep["best_tidbd"]["n"], sweep["best_tidbd"]["eta"], trial)
        source = _source(config, data, trial, fault)
        if td_coder == tidbd_coder:
            tasks.append({"source": source, "coder": td_coder, "runs": [td_run, _tidbd_run()]})
        else:
            tasks += [{"source": source, "coder": td_coder, "runs": [td_run]},
                      {"source": source, "coder": tidbd_coder, "runs": [_tidbd_run()]}]
    return tasks


def summarise_trials(tasks: list[dict], results: list[list[dict]]) -> dict:
    """Per-learner lists over trials: mean RMSEs, per-period RMSEs, step-size snapshots, cost."""
    out = {"td": _empty_learner(), "tidbd": _empty_learner()}
    for task, runs in zip(tasks, results):
        for run_spec, result in zip(task["runs"], runs):
            learner = out[run_spec["learner"]]
            for subset, errors in result["blocks"][0].items():
                for kind in ("paper", "normalised"):
                    learner[subset][f"{kind}_mean"].append(errors[f"{kind}_mean"])
                    for name, value in errors[f"{kind}_per_period"].items():
                        learner[subset][f"{kind}_per_period"].setdefault(name, []).append(value)
            learner["seconds_per_step"].append(result["seconds_per_step"])
            if result["snapshots"]:
                learner["snapshots"].append(result["snapshots"])
                learner["snapshot_steps"] = result["snapshot_steps"]
                learner["bins"] = result["bins"]
    for learner in out.values():
        if not learner["working"]["paper_mean"]:
            del learner["working"]
    return out


def _empty_learner() -> dict:
    errors = lambda: {"paper_mean": [], "normalised_mean": [], "paper_per_period": {}, "normalised_per_period": {}}  # noqa: E731
    return {"all": errors(), "working": errors(), "seconds_per_step": [], "snapshots": []}


def sensitivity_tasks(config: Config, data, sweep: dict) -> list[dict]:
    """Experiment 4: initial step size x theta at TIDBD's best setting, trial 0 (TD beside it)."""
    coder = _coder(sweep["best_tidbd"]["n"], sweep["best_tidbd"]["eta"], 0)
    factors = list(config.sensitivity_factors)
    runs = [{"learner": "td", "alpha_factors": factors}]
    runs += [{"learner": "tidbd", "alpha_factors": factors, "theta": theta} for theta in config.thetas]
    return [{"source": _source(config, data, 0), "coder": coder, "runs": [run]} for run in runs]


def summarise_sensitivity(config: Config, tasks, results) -> dict:
    curves = {}
    for task, (result,) in zip(tasks, results):
        run = task["runs"][0]
        label = "td" if run["learner"] == "td" else f"tidbd theta={run['theta']:g}"
        curves[label] = {kind: [b["all"][f"{kind}_mean"] for b in result["blocks"]] for kind in ("paper", "normalised")}
    return {"alpha_factors": list(config.sensitivity_factors), "thetas": list(config.thetas), "curves": curves}


def run_all(config: Config, out_dir: Path, data: str | None = None, workers: int | None = None, log=sys.stderr,
            criterion: str = "normalised") -> dict:
    """All four experiments; returns the results dict (no report written).

    ``criterion``: the error that picks the best settings and TD's per-GVF step sizes.
    """
    started = time.perf_counter()
    config = replace(config, workers=workers or config.workers)
    stream = load_stream(_source(config, data, 0))
    scheduler = Scheduler(out_dir, config.workers, stream.n_steps, log)
    tasks = sweep_tasks(config, data)
    sweep = summarise_sweep(config, tasks, scheduler.run("sweep", tasks), criterion)
    phases = {
        "experiment1": trial_tasks(config, data, sweep, None, config.n_trials),
        "experiment2": trial_tasks(config, data, sweep, "stuck", config.fault_trials),
        "experiment3": trial_tasks(config, data, sweep, "broken", config.fault_trials),
        "experiment4": sensitivity_tasks(config, data, sweep),
    }
    everything = [task for tasks in phases.values() for task in tasks]
    scheduler.run("trials, faults, sensitivity", everything)  # one pool for all, then collect per phase
    results = {name: scheduler.run(name, tasks) for name, tasks in phases.items()}
    return {
        "config": dict(asdict(config), n_steps=stream.n_steps, data=data or "simulated MPL session"),
        "periods": [asdict(p) for p in stream.periods],
        "sensor_names": list(stream.sensor_names),
        "elbow": elbow_indices(stream.sensor_names),
        "sweep": sweep,
        "experiment1": summarise_trials(phases["experiment1"], results["experiment1"]),
        "experiment2": summarise_trials(phases["experiment2"], results["experiment2"]),
        "experiment3": summarise_trials(phases["experiment3"], results["experiment3"]),
        "experiment4": summarise_sensitivity(config, phases["experiment4"], results["experiment4"]),
        "wall_seconds": time.perf_counter() - started,
    }


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="hordewatch reproduce", description=__doc__.split("\n")[0])
    size = parser.add_mutually_exclusive_group()
    for name in ("tiny", "quick", "full"):
        size.add_argument(f"--{name}", dest="size", action="store_const", const=name,
                          help=_SIZE_HELP[name])
    parser.add_argument("--data", metavar="FILE.csv", help="a recorded session (one column per sensor, optional t)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (runs/ inside it is the resume cache)")
    parser.add_argument("--workers", type=int, default=None, help="processes (default 2; 1 for --tiny)")
    parser.add_argument("--select", choices=("normalised", "paper"), default="normalised",
                        help="error that picks the best settings and TD's per-GVF step sizes (default normalised: "
                             "the paper's RMSE favours predicting 0, see the report)")
    parser.set_defaults(size="quick")
    return parser.parse_args(argv)


_SIZE_HELP = {
    "tiny": "seconds: 2 tiny coders, coarse 2.65 s steps, 2 trials (the test suite's)",
    "quick": "default, about 6.5 min on 2 cores: n in {2500,5000,10000,20000} x eta in {0.008,0.032}, "
             "11 TD step sizes, 5 trials (3 with faults), 6 initial step sizes in experiment 4",
    "full": "the paper's grid (n 4 x eta 6 x 11 step sizes), 30 trials; about an hour on 2 cores",
}


def main(argv=None) -> int:
    """``hordewatch reproduce``: run the experiments and write the report into ``--out``."""
    from engine.report import write_report

    args = parse_args(argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    config = CONFIGS[args.size]
    results = run_all(config, out_dir, args.data, args.workers, criterion=args.select)
    stream = load_stream(_source(config, args.data, 0))
    findings = write_report(results, stream, out_dir)
    print(f"report written to {out_dir} in {results['wall_seconds']:.0f} s", file=sys.stderr)
    from engine.report import findings_markdown

    print(findings_markdown(findings))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
