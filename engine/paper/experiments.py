"""The paper's four experiments on the simulated MPL session (or a recorded CSV: a real robot).

``hordewatch reproduce [--tiny | --quick | --full] [--data FILE.csv] --out DIR`` runs

1. the TD sweep over Table 1's grid (prototypes ``n`` x ratio ``eta`` x 11 step sizes
   ``alpha = k / (n eta)``) and TIDBD's sweep over ``n`` x ``eta``; the best setting of
   each; per-GVF TD step sizes (the best ``k`` of each GVF at TD's best setting); then
   independent trials of both learners, RMSE per rest/movement period (the paper's and
   a normalised one) and TIDBD's step-size distributions at four snapshots;
2. the four elbow sensors stuck from the start (the paper's ``N(1, 0.5)``, and beside it a
   stuck reading defined relative to each sensor's range: nearly constant, mid-range):
   step-size distributions of the elbow GVFs against the other 104;
3. the same four broken (``N(0, 10)``): step sizes, and RMSE on the 104 working sensors
   for TD and TIDBD;

(on a recording, "the elbow" is its fault group, :func:`engine.paper.streams.fault_group`: a
UR arm's joint J2, its current, speed and temperature; "the other 104" are its other sensors)
4. sensitivity: accumulated RMSE against the initial step size for TD and for TIDBD with
   ``theta`` in {0.005, 0.01, 0.02, 0.04, 0.08, 0.16};

and writes ``report.html``, ``report.md`` and ``results.json`` (see :mod:`engine.paper.report`).

This module builds the experiments' tasks and summarises their results; a task's runs are
learned by :mod:`engine.paper.runs` (through :class:`engine.pipeline.HordePipeline`'s
normaliser and coder; what it cannot express for the paper is listed there), its stream
comes from :mod:`engine.paper.streams`, and the command line is :mod:`engine.paper.cli`.

Protocol
--------
Cumulants are the raw readings (108 GVFs on the MPL, one per sensor of a recording; gamma 0.9 per
reading, lambda 0: a horizon of 10 readings, 2.65 s on the MPL and 10 s on a 1 Hz recording). The Kanerva coder sees
the readings min-max normalised with fixed ranges, each sensor's minimum and maximum over
the healthy session of the same seed, faulty readings outside them clipped and counted
(``--normalisation healthy-range``, the default: as a deployed system normalises); with
``--normalisation per-stream`` each stream over its own values, faulty ones included (the
reproduction before issue 16, under which the paper's stuck and broken elbows are the same
coder input). The faulty experiments are also run under the other normalisation
(``results["comparison"]``), so that the report shows both; a healthy stream is the same
under both (its ranges are its own), so experiments 1 and 4 are run once. Predictions are made at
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
Runs go to a ``ProcessPoolExecutor`` (:class:`engine.paper.runs.Scheduler`); progress and an
ETA are printed on stderr.

Examples
--------
>>> TINY.n_steps, len(TINY.prototypes) * len(TINY.etas)
(679, 2)
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from engine.mpl import STEP_SECONDS
from engine.paper.runs import Scheduler
from engine.datasets import read_csv
from engine.paper.runs import GAMMA
from engine.paper.streams import (NORMALISATIONS, clipped_counts, fault_group, load_stream, recording_gaps,
                                  snapshot_labels)
from engine.paper.verdicts import block_means

__all__ = ["Config", "TINY", "QUICK", "FULL", "CONFIGS", "run_all", "source", "other_normalisation"]

PAPER_ALPHA_FACTORS = (0.001, 0.002, 0.004, 0.008, 0.016, 0.032, 0.064, 0.128, 0.256, 0.512, 1.024)
PAPER_THETAS = (0.005, 0.01, 0.02, 0.04, 0.08, 0.16)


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
    variant_trials
        Trials of the stuck variant relative to the range and of experiments 2 and 3 under the
        other normalisation (None: ``fault_trials``).
    sensitivity_factors, thetas
        Experiment 4's initial step sizes ``k / (n eta)`` and meta step sizes.
    workers
        Processes.
    recording_step_s
        With ``--data``: the readings are thinned to at least this step in device time
        (``--tiny``: its coarse 2.65 s step, as the simulated session's); None: every reading.
    fault_sensors
        With ``--data``: the sensors the faults go into (``--fault-sensors``); None: the
        recording's fault group (:func:`engine.paper.streams.fault_group`).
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
    variant_trials: int | None = None
    recording_step_s: float | None = None
    fault_sensors: tuple[str, ...] | None = None

    @property
    def n_variant_trials(self) -> int:
        return self.fault_trials if self.variant_trials is None else self.variant_trials

    @property
    def n_steps(self) -> int:
        return int(math.floor(self.duration_s / self.step_s + 1e-9))


TINY = Config("tiny", 1800.0, 10 * STEP_SECONDS, (200, 400), (0.05,), (0.016, 0.128, 1.024), 2, 1,
              (0.016, 0.256), (0.01, 0.16), workers=1, recording_step_s=10 * STEP_SECONDS)
QUICK = Config("quick", 1800.0, STEP_SECONDS, (2500, 5000, 10000, 20000), (0.008, 0.032), PAPER_ALPHA_FACTORS, 5, 3,
               PAPER_ALPHA_FACTORS[::2])
FULL = Config("full", 1800.0, STEP_SECONDS, (10000, 20000, 30000, 40000), (0.001, 0.002, 0.004, 0.008, 0.016, 0.032),
              PAPER_ALPHA_FACTORS, 30, 30, PAPER_ALPHA_FACTORS, variant_trials=10)
CONFIGS = {config.name: config for config in (TINY, QUICK, FULL)}


# --------------------------------------------------------------------------- experiments
def source(config: Config, data: str | None, trial: int, fault: str | None = None,
           normalisation: str = "healthy-range") -> dict:
    """The source description of trial ``trial``'s stream (see :mod:`engine.paper.streams`).

    Only a faulty stream normalised otherwise than per stream carries ``"normalisation"`` (a
    healthy stream's ranges are its own under both), so the cache keys of the runs of before
    the option stay valid. A recording's source says ``"gaps": "episodes"`` (its runs start a
    new episode at each gap and cut the returns there: not the runs of before, which learned
    across), its thinning (``min_step_s``, :attr:`Config.recording_step_s`) and, if named,
    ``fault_sensors`` (:attr:`Config.fault_sensors`).
    """
    fault_sensors = config.fault_sensors
    if data:
        described = {"kind": "csv", "path": str(Path(data).resolve()), "seed": trial, "fault": fault,
                     "gaps": "episodes"}
        if config.recording_step_s:
            described["min_step_s"] = float(config.recording_step_s)
        if fault_sensors:
            described["fault_sensors"] = list(fault_sensors)
    else:
        if fault_sensors:
            raise ValueError("--fault-sensors is for a recording (--data); the simulated session's faults go into "
                             "the elbow, as the paper's")
        described = {"kind": "mpl", "duration_s": config.duration_s, "step_s": config.step_s, "seed": trial,
                     "fault": fault}
    if normalisation not in NORMALISATIONS:
        raise ValueError(f"unknown normalisation {normalisation!r}; one of {NORMALISATIONS}")
    if fault and normalisation != "per-stream":
        described["normalisation"] = normalisation
    return described


def other_normalisation(normalisation: str) -> str:
    """The normalisation the faulty experiments are compared under."""
    return "per-stream" if normalisation != "per-stream" else "healthy-range"


def _coder(n: int, eta: float, trial: int) -> dict:
    return {"n": int(n), "eta": float(eta), "seed": int(trial)}


def _tidbd_run(factor: float = 1.0, theta: float = 0.01, snapshots: bool = True) -> dict:
    return {"learner": "tidbd", "alpha_factors": [factor], "theta": theta, "snapshots": snapshots}


def sweep_tasks(config: Config, data: str | None) -> list[dict]:
    """Experiment 1, step 1: every (n, eta) with TD at every step size and TIDBD, trial 0."""
    td = {"learner": "td", "alpha_factors": list(config.alpha_factors)}
    return [{"source": source(config, data, 0), "coder": _coder(n, eta, 0), "runs": [td, _tidbd_run(snapshots=False)]}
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
            # Block means of the per-step RMSE over time (the verdicts' intervals of a single sweep).
            "td_paper_blocks": [block_means(b["all"]["paper_per_step"]) for b in td["blocks"]],
            "td_normalised_blocks": [block_means(b["all"]["normalised_per_step"]) for b in td["blocks"]],
            "tidbd_paper_blocks": block_means(tidbd["blocks"][0]["all"]["paper_per_step"]),
            "tidbd_normalised_blocks": block_means(tidbd["blocks"][0]["all"]["normalised_per_step"]),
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


def trial_tasks(config: Config, data, sweep: dict, fault: str | None, n_trials: int,
                normalisation: str = "healthy-range") -> list[dict]:
    """Both learners at their best settings (TD with per-GVF step sizes), one task per trial and learner setting."""
    td_run = {"learner": "td", "alpha_factors": sweep["td_alpha_factor_per_gvf"], "per_gvf": True}
    tasks = []
    for trial in range(n_trials):
        td_coder = _coder(sweep["best_td"]["n"], sweep["best_td"]["eta"], trial)
        tidbd_coder = _coder(sweep["best_tidbd"]["n"], sweep["best_tidbd"]["eta"], trial)
        trial_source = source(config, data, trial, fault, normalisation)
        if td_coder == tidbd_coder:
            tasks.append({"source": trial_source, "coder": td_coder, "runs": [td_run, _tidbd_run()]})
        else:
            tasks += [{"source": trial_source, "coder": td_coder, "runs": [td_run]},
                      {"source": trial_source, "coder": tidbd_coder, "runs": [_tidbd_run()]}]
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
            learner["episodes_at_gaps"].append(int(result.get("episodes_at_gaps", 0)))
            for kind in ("paper", "normalised"):
                learner["per_step"].setdefault(kind, []).append(result["blocks"][0]["all"][f"{kind}_per_step"])
            if result["snapshots"]:
                learner["snapshots"].append(result["snapshots"])
                learner["snapshot_steps"] = result["snapshot_steps"]
                learner["bins"] = result["bins"]
    for learner in out.values():
        if not learner["working"]["paper_mean"]:
            del learner["working"]
        # Figure 3's distributions: the per-step RMSE averaged over trials (the paper's "average over 30 runs").
        with warnings.catch_warnings():  # a step where every trial's error is NaN stays NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            learner["per_step_mean"] = {kind: np.nanmean(np.array(steps), axis=0)
                                        for kind, steps in learner["per_step"].items()}
        del learner["per_step"]
    return out


def _empty_learner() -> dict:
    errors = lambda: {"paper_mean": [], "normalised_mean": [], "paper_per_period": {}, "normalised_per_period": {}}  # noqa: E731
    return {"all": errors(), "working": errors(), "seconds_per_step": [], "snapshots": [], "per_step": {},
            "episodes_at_gaps": []}


def sensitivity_tasks(config: Config, data, sweep: dict) -> list[dict]:
    """Experiment 4: initial step size x theta at TIDBD's best setting, trial 0 (TD beside it)."""
    coder = _coder(sweep["best_tidbd"]["n"], sweep["best_tidbd"]["eta"], 0)
    factors = list(config.sensitivity_factors)
    runs = [{"learner": "td", "alpha_factors": factors}]
    runs += [{"learner": "tidbd", "alpha_factors": factors, "theta": theta} for theta in config.thetas]
    return [{"source": source(config, data, 0), "coder": coder, "runs": [run]} for run in runs]


def summarise_sensitivity(config: Config, tasks, results) -> dict:
    curves = {}
    for task, (result,) in zip(tasks, results):
        run = task["runs"][0]
        label = "td" if run["learner"] == "td" else f"tidbd theta={run['theta']:g}"
        curves[label] = {kind: [b["all"][f"{kind}_mean"] for b in result["blocks"]] for kind in ("paper", "normalised")}
        for kind in ("paper", "normalised"):
            # The paper's Figure 6: the per-step RMSE summed over the session; and its block means (verdicts).
            curves[label][f"{kind}_accumulated"] = [float(np.nansum(b["all"][f"{kind}_per_step"])) for b in result["blocks"]]
            curves[label][f"{kind}_blocks"] = [block_means(b["all"][f"{kind}_per_step"]) for b in result["blocks"]]
    return {"alpha_factors": list(config.sensitivity_factors), "thetas": list(config.thetas), "curves": curves}


def _normalisation_summary(config: Config, data, normalisation: str, other: str) -> dict:
    """Which normalisation, and how many faulty readings each clips (trial 0, elbow sensors, all steps)."""
    stream = load_stream(source(config, data, 0))
    elbow = fault_group(stream.sensor_names, config.fault_sensors)["indices"]
    clipped = {fault: {name: [int(clipped_counts(source(config, data, 0, fault, name))[i]) for i in elbow]
                       for name in (normalisation, other)}
               for fault in ("stuck", "broken", "stuck-relative")}
    return {"name": normalisation, "comparison": other, "n_steps": stream.n_steps,
            "elbow_names": [stream.sensor_names[i] for i in elbow],
            "healthy_low": [float(stream.values[:, i].min()) for i in elbow],
            "healthy_high": [float(stream.values[:, i].max()) for i in elbow],
            "units": [stream.units[i] if stream.units else "" for i in elbow],
            "clipped": clipped}


def _recording_summary(config: Config, data: str | None, stream, described: dict) -> dict:
    """What a run's stream is, in device time: readings, sample period, gaps (each a new episode), missing values,
    the fault group and how it was chosen, the discount's horizon in seconds."""
    group = fault_group(stream.sensor_names, config.fault_sensors)
    period = float(stream.sample_period_s) if stream.n_steps > 1 else float(config.step_s)
    gaps = recording_gaps(described, stream)
    summary = {
        "kind": described["kind"], "n_steps": stream.n_steps, "n_sensors": stream.n_sensors,
        "sample_period_s": period,
        "device_seconds": float(stream.times[-1] - stream.times[0]) if stream.n_steps else 0.0,
        "learned_seconds": float(period * stream.n_steps),
        "gaps": [{"index": g.index, "seconds": g.seconds, "t_before": g.t_before - float(stream.times[0])}
                 for g in gaps],
        "gap_limit_s": float(10 * period) if described["kind"] == "csv" else None,
        "fault_group": {"label": group["label"], "names": group["names"], "indices": group["indices"],
                        "how": group["how"]},
        "units": list(stream.units) if stream.units else None,
        "gamma": GAMMA, "horizon_readings": 1.0 / (1.0 - GAMMA), "horizon_seconds": period / (1.0 - GAMMA),
        "snapshot_labels": list(snapshot_labels(stream)),
        "min_step_s": described.get("min_step_s"),
    }
    if described["kind"] == "csv":
        raw = read_csv(described["path"])
        missing = raw.missing_counts()
        summary.update(raw_readings=raw.n_steps, missing_by_sensor=raw.missing_by_sensor(),
                       missing_values=int(missing.sum()),
                       readings_with_none=int(np.isnan(raw.values).all(axis=1).sum()) if raw.n_steps else 0)
    return summary


def run_all(config: Config, out_dir: Path, data: str | None = None, workers: int | None = None, log=sys.stderr,
            criterion: str = "normalised", normalisation: str = "healthy-range") -> dict:
    """All four experiments; returns the results dict (no report written).

    ``criterion``: the error that picks the best settings and TD's per-GVF step sizes;
    ``normalisation``: the coder's for the faulty streams (see :mod:`engine.paper.streams`);
    experiments 2 and 3 are also run under :func:`other_normalisation` (``results["comparison"]``).
    """
    other = other_normalisation(normalisation)
    started = time.perf_counter()
    config = replace(config, workers=workers or config.workers)
    if data is None:
        config = replace(config, recording_step_s=None)  # thinning is for a recording; the session has its step_s
    described = source(config, data, 0)
    stream = load_stream(described)
    recording = _recording_summary(config, data, stream, described)
    scheduler = Scheduler(out_dir, config.workers, stream.n_steps, log)
    tasks = sweep_tasks(config, data)
    sweep = summarise_sweep(config, tasks, scheduler.run("sweep", tasks), criterion)
    variants = config.n_variant_trials
    phases = {  # in the pool's order: the paper's experiments first, the variants last
        "experiment1": trial_tasks(config, data, sweep, None, config.n_trials),
        "experiment4": sensitivity_tasks(config, data, sweep),
        "experiment2": trial_tasks(config, data, sweep, "stuck", config.fault_trials, normalisation),
        "experiment3": trial_tasks(config, data, sweep, "broken", config.fault_trials, normalisation),
        "comparison2": trial_tasks(config, data, sweep, "stuck", variants, other),
        "comparison3": trial_tasks(config, data, sweep, "broken", variants, other),
        "experiment2_relative": trial_tasks(config, data, sweep, "stuck-relative", variants, normalisation),
    }
    everything = [task for tasks in phases.values() for task in tasks]
    scheduler.run("trials, faults, sensitivity", everything)  # one pool for all, then collect per phase
    results = {name: scheduler.run(name, tasks) for name, tasks in phases.items()}
    return {
        "config": dict(asdict(config), n_steps=stream.n_steps, data=data or "simulated MPL session",
                       **({"step_s": recording["sample_period_s"]} if data else {})),
        "recording": recording,
        "periods": [asdict(p) for p in stream.periods],
        "sensor_names": list(stream.sensor_names),
        "elbow": recording["fault_group"]["indices"],
        "sweep": sweep,
        "experiment1": summarise_trials(phases["experiment1"], results["experiment1"]),
        "experiment2": summarise_trials(phases["experiment2"], results["experiment2"]),
        "experiment3": summarise_trials(phases["experiment3"], results["experiment3"]),
        "experiment2_relative": summarise_trials(phases["experiment2_relative"], results["experiment2_relative"]),
        "comparison": {"normalisation": other,
                       "experiment2": summarise_trials(phases["comparison2"], results["comparison2"]),
                       "experiment3": summarise_trials(phases["comparison3"], results["comparison3"])},
        "normalisation": _normalisation_summary(config, data, normalisation, other),
        "experiment4": summarise_sensitivity(config, phases["experiment4"], results["experiment4"]),
        "wall_seconds": time.perf_counter() - started,
    }
