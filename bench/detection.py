"""Detection benchmark: step-size divergence against two raw-reading baselines, same streams.

Simulated MPL sessions (:class:`engine.mpl.MPLSession`) are learned by the service's own
code, in memory: each device is an :class:`engine.monitoring.HordeMonitor` (the pipeline with
the MPL's declared ranges, the baseline policy and detector, built by
``app.monitoring.detection.monitor_for`` as ``hordewatch calibrate`` builds them) and an
:class:`engine.alerting.AlertBook` (the lifecycle ``app.alerts.service`` persists).
:class:`~bench.detection_streams.BenchConfig`'s service-side fields default to
:class:`app.config.Settings`' and become a ``Settings`` (``BenchConfig.settings``).
``tests/test_one_pipeline.py`` streams one recording through a real server and through
:class:`~bench.detection_streams.MonitoredStream` and gets the same snapshots, baselines and
alert transitions.

Protocol
--------
* **Calibration** on separate healthy seeds, for 1 false alarm per 8 hours (the step-size
  method and the variance rule with :func:`engine.detection.calibrate_threshold`, ADWIN by
  choosing its ``delta`` from a grid).
* **Evaluation** on other seeds: a healthy run per seed (false alarms per hour after the
  baseline) and fault runs branched from it (the HordeMonitor and AlertBook deep-copied) at
  random times after the baseline, each continuing ``fault_minutes``: stuck and broken, in
  the elbow group and in another random joint group.
* **Learned once, judged many times.** Every run is learned live with the service's shipped
  detector settings and records each snapshot's per-GVF log step-size means. The calibrated
  threshold, the sweep and ``--from-records`` re-run the same policy (``policy_from_settings``)
  and AlertBook over the recorded means (they do not depend on threshold, window or
  attribution); every run checks that re-running the shipped settings gives the live alerts.
* **Faults**, relative to each sensor's declared range: broken = N(centre, 3 x range) (the
  paper's N(0, 10) on sensors of range about 3, clipped by the normaliser); stuck =
  N(low + u x range, 0.005 x range), u ~ U(0.05, 0.95) per fault instance.
* **Alerts**: one condition per (kind, sensor), firing once held for ``pending_s`` of device
  time, resolved once absent for ``resolve_s``. A fault is detected when an alert that
  implicates one of its sensors starts firing within 60 min of onset.

Baselines, on the pipeline's normalised readings (``HordePipeline.normalise``):

* ``variance``: per sensor, the log std of each snapshot interval's readings against that
  sensor's healthy [0.1 %, 99.9 %] quantiles, in units of its healthy spread: too low =
  stuck-like ("rising"), too high = broken-like ("falling"); the margin calibrated as above.
* ``adwin``: River's ADWIN per sensor on the log10 mean absolute increment of each
  ``adwin_block``-step block, mapped to [0, 1]; a drift is an alert at once (no pending
  time); kind from whether the level went down ("rising") or up ("falling").

Layout: ``bench/detection_streams.py`` (the configuration, faults and learning of the
sessions), ``bench/detection_methods.py`` (the three methods and their calibration),
``bench/detection_scoring.py`` (judging, scoring, the markdown report); this file runs them.

Usage::

    python bench/detection.py --quick            # a few minutes on one core
    python bench/detection.py --jobs 2 --out /tmp/detection
    python bench/detection.py --data eval-1.csv eval-2.csv --calibration-data cal-1.csv \\
        [--separator ';' --decimal ',' --time-column Timestamp --time-format iso --ignore label]

``--data``: recorded sessions of the MPL's 108 sensors instead of simulated ones (read with
the CSV dialect flags of ``engine.datasets.add_dialect_arguments``; see
``bench.detection_streams.recorded_sessions``).

Writes ``DIR/results.json``, ``DIR/results.md`` and ``DIR/records.pkl``; prints the markdown table.

The fault suite (issue 12: the nine classes of ``engine.faults.FAULT_SUITE``, one sensor at a time,
on the simulated MPL, the UR3 recording or any ``--data`` recording, against the Horde detector,
RollingRule, PCA, ADWIN and KSWIN) is a subcommand, ``bench/detection_suite.py``::

    python bench/detection.py suite --quick       # a few minutes: 1 MPL seed and the UR3 file
    python bench/detection.py suite --out bench-results/detection-suite
"""

from __future__ import annotations

import os

# One thread per process: the machine's cores are shared; parallelism is --jobs processes.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import multiprocessing  # noqa: E402
import pickle  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.detection_methods import (  # noqa: E402
    AdwinMethod, StepSizeMethod, VarianceMethod, calibrate_adwin, calibrate_step_size, calibrate_variance)
from bench.detection_scoring import alert_runs, evaluate, live_runs, markdown, run_method  # noqa: E402
from bench.detection_streams import (  # noqa: E402
    OTHER_GROUPS, QUICK, SHIPPED_CALIBRATION, BenchConfig, draw_faults, load_recording, recorded_sessions, run_session)
from engine.datasets import add_dialect_arguments, dialect_from_args  # noqa: E402
from engine.mpl import SENSOR_GROUPS  # noqa: E402
from engine.profile import EngineProfile  # noqa: E402

METHODS = ("step_size", "variance", "adwin")


def _run_task(task):
    return run_session(*task)


def learn_sessions(config: BenchConfig, jobs: int = 1, log=print, recordings: dict[int, dict] | None = None
                   ) -> list[dict]:
    """Learn every calibration and evaluation session (calibration ones first); ``recordings``:
    the recorded session of each seed (``--data``) instead of the simulated one."""
    recordings = recordings or {}

    def length(seed: int, hours: float) -> tuple[float, int]:
        if seed in recordings:
            n_steps = load_recording(recordings[seed]).n_steps
            return n_steps * config.step_s / 3600, n_steps
        return hours, int(math.floor(hours * 3600 / config.step_s + 1e-9))

    tasks = [(config, seed, length(seed, config.calibration_hours)[0], [], recordings.get(seed))
             for seed in config.calibration_seeds]
    for seed in config.eval_seeds:
        hours, n_healthy = length(seed, config.healthy_hours)
        tasks.append((config, seed, hours, draw_faults(config, seed, n_healthy), recordings.get(seed)))
    # Longest first, so that the pool's last task is a short one.
    order = sorted(range(len(tasks)), key=lambda t: -(tasks[t][2] + sum(f.duration for f in tasks[t][3])
                                                       * config.step_s / 3600))
    results = [None] * len(tasks)
    if jobs > 1:
        with multiprocessing.get_context("fork").Pool(jobs) as pool:
            for t, result in zip(order, pool.imap(_run_task, [tasks[t] for t in order])):
                results[t] = result
                log(f"  seed {result['seed']}: {result['steps_learned']} steps in {result['seconds']:.1f} s")
    else:
        for t in order:
            results[t] = _run_task(tasks[t])
            log(f"  seed {results[t]['seed']}: {results[t]['steps_learned']} steps in {results[t]['seconds']:.1f} s")
    return results


def run_benchmark(config: BenchConfig, jobs: int = 1, log=print, sessions: list[dict] | None = None,
                  live_config: BenchConfig | None = None, recordings: dict[int, dict] | None = None) -> dict:
    """Learn (or take ``sessions`` from :func:`learn_sessions`, learned under ``live_config``),
    calibrate, evaluate, sweep."""
    started = time.perf_counter()
    results = learn_sessions(config, jobs, log, recordings) if sessions is None else sessions
    learned = time.perf_counter()
    calibration = results[:len(config.calibration_seeds)]
    sessions = results[len(config.calibration_seeds):]

    # The re-run with the shipped settings must give the live runs' alerts, or the figures
    # below would not be the service's.
    live_config = config if live_config is None else live_config
    shipped = alert_runs(live_config, sessions, StepSizeMethod(live_config, live_config.settings()))
    if shipped != live_runs(sessions):
        raise AssertionError("re-judging the recorded snapshots with the shipped settings did not give "
                             "the live runs' alerts")
    tail = calibrate_step_size(config, calibration, config.window)
    rule, variance_tail = calibrate_variance(config, calibration)
    delta_index, adwin_calibration = calibrate_adwin(config, calibration)
    methods = {
        "step_size": run_method(config, sessions, StepSizeMethod(config, config.settings(tail=tail))),
        "variance": run_method(config, sessions, VarianceMethod(config, rule)),
        "adwin": run_method(config, sessions, AdwinMethod(config, delta_index)),
    }
    sweep = []
    for window in config.sweep_windows:
        window_tail = tail if window == config.window else calibrate_step_size(config, calibration, window)
        for ratio in config.sweep_ratios:
            settings = config.settings(window=window, attribution_ratio=ratio, tail=window_tail)
            summary = run_method(config, sessions, StepSizeMethod(config, settings))
            sweep.append({"window": window, "attribution_ratio": ratio, "threshold": window_tail.threshold,
                          "per_8h": summary["healthy"]["per_8h"],
                          **{f"{c}:{key}": summary["faults"][c][key]
                             for c in ("stuck", "broken", "all")
                             for key in ("detection_rate", "delay_median_min", "attribution_precision",
                                         "attribution_recall", "kind_accuracy")}})
    evaluated = time.perf_counter()
    steps = sum(r["steps_learned"] for r in results)
    worker_seconds = sum(r["seconds"] for r in results)
    shipped_summary = evaluate(live_config, sessions, shipped)
    return {
        "config": {k: (list(v) if isinstance(v, tuple) else v.to_dict() if isinstance(v, EngineProfile) else v)
                   for k, v in ((f, getattr(config, f)) for f in config.__dataclass_fields__)},
        "baseline_steps": config.baseline_steps,
        "pending_snapshots": config.pending_snapshots,
        "fault_definitions": {
            "broken": "N(low + 0.5 x range, 3 x range) per sensor, clipped by the normaliser",
            "stuck": "N(low + u x range, 0.005 x range), u ~ U(0.05, 0.95) per fault instance",
            "groups": {"elbow": list(SENSOR_GROUPS["elbow"]), "other": list(OTHER_GROUPS)},
        },
        "faults": [b["fault"] for s in sessions for b in s["branches"]],
        "calibration": {
            "step_size": tail.state_dict(),
            "variance": {**variance_tail.state_dict(), "quantiles": list(config.variance_quantiles)},
            "adwin": adwin_calibration,
        },
        "methods": methods,
        "shipped": {"threshold": SHIPPED_CALIBRATION["detection_threshold"], **shipped_summary},
        "sweep": sweep,
        "sessions": results,
        "timing": {
            "steps_learned": steps, "worker_seconds": worker_seconds,
            "steps_per_second_per_process": steps / worker_seconds if worker_seconds else None,
            "learning_wall_seconds": learned - started, "evaluation_seconds": evaluated - learned,
            "total_seconds": evaluated - started, "jobs": jobs,
        },
    }


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["suite"]:
        from bench.detection_suite import main as suite_main

        return suite_main(argv[1:])
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer, shorter sessions (a few minutes)")
    parser.add_argument("--seeds", type=int, nargs="+", help="evaluation seeds")
    parser.add_argument("--calibration-seeds", type=int, nargs="+", help="calibration seeds (disjoint)")
    parser.add_argument("--faults-per-category", type=int)
    parser.add_argument("--pending", type=float, help="alert pending time, s of device time")
    parser.add_argument("--resolve", type=float, help="alert resolve time, s of device time")
    parser.add_argument("--window", type=int)
    parser.add_argument("--attribution-ratio", type=float)
    parser.add_argument("--out", type=Path, default=Path("bench-results/detection"))
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--from-records", action="store_true",
                        help="re-evaluate the sessions learned by an earlier run (DIR/records.pkl): "
                             "change --window, --attribution-ratio, --pending, --resolve without re-learning")
    parser.add_argument("--data", nargs="+", metavar="CSV",
                        help="recorded evaluation sessions (the MPL's sensors) instead of simulated ones; "
                             "needs --calibration-data")
    parser.add_argument("--calibration-data", nargs="+", metavar="CSV",
                        help="recorded healthy calibration sessions (with --data)")
    add_dialect_arguments(parser)
    args = parser.parse_args(argv)
    config = BenchConfig(**QUICK) if args.quick else BenchConfig()
    overrides = {"eval_seeds": args.seeds and tuple(args.seeds),
                 "calibration_seeds": args.calibration_seeds and tuple(args.calibration_seeds),
                 "faults_per_category": args.faults_per_category, "pending_s": args.pending,
                 "resolve_s": args.resolve, "window": args.window, "attribution_ratio": args.attribution_ratio}
    config = replace(config, **{k: v for k, v in overrides.items() if v is not None})
    recordings = None
    if bool(args.data) != bool(args.calibration_data):
        parser.error("--data and --calibration-data go together (evaluation and calibration recordings)")
    if args.data:  # also with --from-records: the configuration they were learned under
        try:
            config, recordings = recorded_sessions(config, args.data, args.calibration_data, dialect_from_args(args))
        except (OSError, ValueError) as error:
            parser.error(str(error))
    if set(config.eval_seeds) & set(config.calibration_seeds):
        parser.error("evaluation and calibration seeds must differ")
    sessions, live_config = None, None
    if args.from_records:
        with open(args.out / "records.pkl", "rb") as file:
            saved = pickle.load(file)
        live_config = saved["config"]
        if live_config != replace(config, window=live_config.window, attribution_ratio=live_config.attribution_ratio,
                                  pending_s=live_config.pending_s, resolve_s=live_config.resolve_s):
            parser.error("records.pkl was learned with another configuration")
        sessions = saved["sessions"]
    else:
        print(f"learning {len(config.calibration_seeds)} calibration + {len(config.eval_seeds)} evaluation sessions "
              f"with {args.jobs} job(s)", flush=True)
    results = run_benchmark(config, jobs=args.jobs, log=lambda message: print(message, flush=True),
                            sessions=sessions, live_config=live_config, recordings=recordings)
    sessions = results.pop("sessions")
    text = markdown(results)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.from_records:
        with open(args.out / "records.pkl", "wb") as file:
            pickle.dump({"config": config, "sessions": sessions}, file)
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=float))
    (args.out / "results.md").write_text(text)
    print(f"wrote {args.out / 'results.json'} and {args.out / 'results.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
