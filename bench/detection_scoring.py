"""The detection benchmark's judging and scoring: from a method's conditions to the report.

:func:`alert_runs` runs a method's conditions through an AlertBook per run (branched where the
learning branched); :func:`judge_fault` makes one :class:`Outcome` of a fault run's alerts;
:func:`evaluate` and the ``summarise*`` functions turn the alerts into false alarms per hour,
detection rates, delays and attribution; :func:`markdown` writes the report's tables.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from bench.detection_streams import FAULT_KINDS, PLACES, BenchConfig, firing_keys
from engine.alerting import AlertBook
from engine.monitoring import DETECTOR_KINDS
from engine.mpl import SENSOR_GROUPS, SENSOR_NAMES

#: The alert kind each fault should raise.
EXPECTED_KIND = {"stuck": "rising", "broken": "falling"}


def alert_runs(config: BenchConfig, sessions: list[dict], method) -> list[dict]:
    """Run ``method``'s conditions through an AlertBook per run: per session, the snapshots at
    which alerts started firing in the healthy run and in each branch (branched, with the
    method's state and the AlertBook deep-copied, where the learning branched)."""
    pending = 0.0 if method.name == "adwin" else config.pending_s
    runs = []
    for session in sessions:
        healthy = session["healthy"]
        onsets = sorted((branch["fault"]["onset"], b) for b, branch in enumerate(session["branches"]))
        book, state, saved, next_onset = AlertBook(pending, config.resolve_s), method.start(session), {}, 0
        fired_healthy = []
        for position, index in enumerate(healthy["snapshot_index"]):
            while next_onset < len(onsets) and onsets[next_onset][0] <= index:
                saved[onsets[next_onset][1]] = (copy.deepcopy(book), method.save(state), position)
                next_onset += 1
            fired_healthy += _judge(method, book, state, session, healthy, position, position)
        branches = []
        for b, branch in enumerate(session["branches"]):
            book, branch_state, position = saved[b]
            branches.append([fired for k in range(len(branch["snapshot_index"]))
                             for fired in _judge(method, book, branch_state, session, branch, k, position)])
        runs.append({"healthy": fired_healthy, "branches": branches})
    return runs


def _judge(method, book, state, session, records, k, position) -> list:
    conditions = method.conditions(state, session, records, k, position)
    if conditions is None:
        return []
    keys = firing_keys(book.observe(conditions, DETECTOR_KINDS, float(records["snapshot_t"][k])))
    return [(int(records["snapshot_index"][k]), keys)] if keys else []


def live_runs(sessions: list[dict]) -> list[dict]:
    """The alerts the live runs (learned with the shipped settings) fired."""
    return [{"healthy": list(s["healthy"]["fired"]), "branches": [list(b["fired"]) for b in s["branches"]]}
            for s in sessions]


@dataclass
class Outcome:
    """What one method did on one fault run."""

    category: str
    detected: bool
    any_alert: bool
    delay_steps: int | None = None
    kind_correct: bool | None = None
    precision: float | None = None
    recall: float | None = None
    first_alerts: list = field(default_factory=list)
    group: str = ""
    onset: int = 0


def judge_fault(fault: dict, fired_at: list[tuple[int, list[tuple[str, int]]]], config: BenchConfig) -> Outcome:
    """From the alerts that started firing after onset (reading index, keys), one outcome."""
    faulty = set(SENSOR_GROUPS[fault["group"]])
    within = fault["onset"] + config.detect_within_s / config.step_s
    fired_at = [(index, keys) for index, keys in fired_at if index <= within]
    category = f"{fault['kind']}/{fault['place']}"
    if not fired_at:
        return Outcome(category, False, False, group=fault["group"], onset=fault["onset"])
    first_index, first_keys = fired_at[0]
    implicated = {sensor for _, sensor in first_keys}
    hits = implicated & faulty
    outcome = Outcome(category, False, True, precision=len(hits) / len(implicated), recall=len(hits) / len(faulty),
                      first_alerts=[(kind, SENSOR_NAMES[sensor]) for kind, sensor in first_keys],
                      group=fault["group"], onset=fault["onset"])
    for index, keys in fired_at:
        detecting = [kind for kind, sensor in keys if sensor in faulty]
        if detecting:
            outcome.detected = True
            outcome.delay_steps = int(index - fault["onset"])
            outcome.kind_correct = EXPECTED_KIND[fault["kind"]] in detecting
            break
    return outcome


def evaluate(config: BenchConfig, sessions: list[dict], runs: list[dict]) -> dict:
    """Healthy false alarms and fault outcomes from the alerts of :func:`alert_runs`."""
    false_alarms, hours, outcomes, alarms = 0, 0.0, [], []
    for session, run in zip(sessions, runs):
        for index, keys in run["healthy"]:
            false_alarms += len(keys)
            alarms.extend({"seed": session["seed"], "step": int(index), "kind": kind, "sensor": SENSOR_NAMES[sensor]}
                          for kind, sensor in keys)
        hours += post_baseline_hours(config, session)
        outcomes.extend(judge_fault(branch["fault"], fired, config)
                        for branch, fired in zip(session["branches"], run["branches"]))
    summary = summarise(config, false_alarms, hours, outcomes)
    summary["healthy"]["alarms"] = alarms
    # Episodes: alarms of one seed less than resolve_s apart count once (what an operator
    # would see as one incident with several alerts).
    episodes, last = 0, {}
    for alarm in sorted(alarms, key=lambda a: (a["seed"], a["step"])):
        previous = last.get(alarm["seed"])
        if previous is None or (alarm["step"] - previous) * config.step_s > config.resolve_s:
            episodes += 1
        last[alarm["seed"]] = alarm["step"]
    summary["healthy"]["episodes"] = episodes
    summary["healthy"]["episodes_per_8h"] = 8 * episodes / hours if hours else None
    return summary


def run_method(config, sessions, method) -> dict:
    return evaluate(config, sessions, alert_runs(config, sessions, method))


def _rate(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _delays(outcomes, config):
    steps = np.array([o.delay_steps for o in outcomes if o.detected], dtype=np.float64)
    if steps.size == 0:
        return {"delay_median_min": None, "delay_p90_min": None, "delay_median_steps": None, "delay_p90_steps": None}
    median, p90 = np.median(steps), np.quantile(steps, 0.9)
    return {"delay_median_min": median * config.step_s / 60, "delay_p90_min": p90 * config.step_s / 60,
            "delay_median_steps": float(median), "delay_p90_steps": float(p90)}


def summarise_outcomes(config, outcomes) -> dict:
    return {
        "n_faults": len(outcomes),
        "detected": int(sum(o.detected for o in outcomes)),
        "detection_rate": _rate([float(o.detected) for o in outcomes]),
        "any_alert_rate": _rate([float(o.any_alert) for o in outcomes]),
        **_delays(outcomes, config),
        "attribution_precision": _rate([o.precision for o in outcomes]),
        "attribution_recall": _rate([o.recall for o in outcomes]),
        "kind_accuracy": _rate([None if o.kind_correct is None else float(o.kind_correct) for o in outcomes]),
    }


def summarise(config, false_alarms, hours, outcomes) -> dict:
    categories = [f"{kind}/{place}" for kind in FAULT_KINDS for place in PLACES]
    by_category = {c: summarise_outcomes(config, [o for o in outcomes if o.category == c]) for c in categories}
    for kind in FAULT_KINDS:
        by_category[kind] = summarise_outcomes(config, [o for o in outcomes if o.category.startswith(kind + "/")])
    by_category["all"] = summarise_outcomes(config, outcomes)
    return {
        "healthy": {"false_alarms": false_alarms, "hours": hours,
                    "per_hour": false_alarms / hours if hours else None,
                    "per_8h": 8 * false_alarms / hours if hours else None},
        "faults": by_category,
        "first_alerts": [{"category": o.category, "group": o.group, "onset": o.onset, "detected": o.detected,
                          "delay_steps": o.delay_steps, "alerts": o.first_alerts} for o in outcomes],
    }


def post_baseline_hours(config, session) -> float:
    return (session["n_steps"] - config.baseline_steps) * config.step_s / 3600


def _fmt(value, digits=2, percent=False):
    if value is None:
        return "-"
    return f"{100 * value:.0f}%" if percent else f"{value:.{digits}f}"


def markdown(results: dict) -> str:
    cfg = results["config"]
    lines = ["# Detection benchmark", ""]
    timing = results["timing"]
    n_faults = results["methods"]["step_size"]["faults"]["all"]["n_faults"]
    lines.append(f"Eval seeds {cfg['eval_seeds']} ({cfg['healthy_hours']} h healthy each, {n_faults} fault runs of "
                 f"{cfg['fault_minutes']} min), calibration seeds {cfg['calibration_seeds']} "
                 f"({cfg['calibration_hours']} h each); target {cfg['false_alarms_per_hour']:.3f} false alarms/h; "
                 f"pending {cfg['pending_s']} s ({results['pending_snapshots']} snapshot intervals), "
                 f"resolve {cfg['resolve_s']} s; window {cfg['window']}, attribution_ratio {cfg['attribution_ratio']}.")
    lines.append("")
    lines.append("| method | faults | detected | any alert | median delay min (steps) | p90 delay min (steps) "
                 "| attr. precision | attr. recall | kind accuracy | false alarms /8 h (n, hours) |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for name, result in results["methods"].items():
        healthy = result["healthy"]
        for category in ("stuck/elbow", "stuck/other", "broken/elbow", "broken/other", "stuck", "broken", "all"):
            row = result["faults"][category]
            delay = (f"{_fmt(row['delay_median_min'], 1)} ({_fmt(row['delay_median_steps'], 0)})"
                     if row["delay_median_min"] is not None else "-")
            p90 = (f"{_fmt(row['delay_p90_min'], 1)} ({_fmt(row['delay_p90_steps'], 0)})"
                   if row["delay_p90_min"] is not None else "-")
            alarms = (f"{_fmt(healthy['per_8h'])} ({healthy['false_alarms']} alerts in {healthy['episodes']} "
                      f"episodes, {healthy['hours']:.1f} h)" if category == "all" else "")
            lines.append(f"| {name} | {category} | {row['detected']}/{row['n_faults']} "
                         f"({_fmt(row['detection_rate'], percent=True)}) | {_fmt(row['any_alert_rate'], percent=True)} "
                         f"| {delay} | {p90} | {_fmt(row['attribution_precision'])} | "
                         f"{_fmt(row['attribution_recall'])} | {_fmt(row['kind_accuracy'], percent=True)} | {alarms} |")
    lines.append("")
    tail = results["calibration"]["step_size"]
    lines.append("Step-size calibration: " + ", ".join(f"{k}={v:.4g}" for k, v in tail.items()))
    shipped = results["shipped"]
    lines.append(f"Live runs, with the service's shipped threshold {shipped['threshold']:.4g}: "
                 f"{shipped['faults']['all']['detected']}/{shipped['faults']['all']['n_faults']} faults detected, "
                 f"{shipped['healthy']['false_alarms']} false alarms in {shipped['healthy']['hours']:.1f} h healthy")
    variance = results["calibration"]["variance"]
    lines.append(f"Variance rule: margin threshold {variance['threshold']:.4g} healthy spreads beyond the "
                 f"per-sensor {variance['quantiles']} quantiles of the block log std")
    adwin = results["calibration"]["adwin"]
    grid = ", ".join(f"{row['delta']:.0e}: {row['per_hour']:.2f}/h" for row in adwin["grid"])
    lines.append(f"ADWIN: delta {adwin['delta']:.0e} (target reached: {adwin['target_reached']}); "
                 f"calibration false alarms per delta: {grid}")
    lines.append("")
    lines.append("Step-size sweep (each window calibrated on the calibration seeds to the same target):")
    lines.append("")
    lines.append("| window | attribution_ratio | threshold | false alarms /8 h | stuck det. | broken det. "
                 "| median delay min | precision | recall | kind acc. |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for row in results["sweep"]:
        lines.append(f"| {row['window']} | {row['attribution_ratio']} | {row['threshold']:.2f} | {_fmt(row['per_8h'])} "
                     f"| {_fmt(row['stuck:detection_rate'], percent=True)} "
                     f"| {_fmt(row['broken:detection_rate'], percent=True)} | {_fmt(row['all:delay_median_min'], 1)} "
                     f"| {_fmt(row['all:attribution_precision'])} | {_fmt(row['all:attribution_recall'])} "
                     f"| {_fmt(row['all:kind_accuracy'], percent=True)} |")
    lines.append("")
    lines.append(f"Timing: {timing['steps_learned']} steps learned at {timing['steps_per_second_per_process']:.0f} "
                 f"steps/s per process ({timing['jobs']} jobs); learning {timing['learning_wall_seconds']:.1f} s wall, "
                 f"evaluation {timing['evaluation_seconds']:.1f} s, total {timing['total_seconds']:.1f} s.")
    return "\n".join(lines) + "\n"
