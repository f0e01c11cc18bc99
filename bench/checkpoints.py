"""Checkpoint bytes per device per hour, full-only against incremental, and write/restore times.

A simulated MPL session (``engine.mpl.MPLSession`` at 4 readings/s, the MPL's rate) is
learned through the service's pipeline, and at the service's default checkpoint cadence
(``checkpoint_every_steps`` / ``checkpoint_every_seconds`` of ``app.config.Settings``,
whichever comes first, in device time) every checkpoint is encoded by the learner's own
functions (``app.learning.checkpoints.encode_full`` / ``encode_delta``, chosen by
``choose_kind``): nothing is estimated. Both encodings are made at every checkpoint, so
one learning run gives the bytes of every ``checkpoint_full_every`` K compared (K = 1 is
full-only, today's behaviour), and the restore of the longest chain seen (the full
checkpoint and its deltas, applied and digest-checked as a learner restores) is timed.

    python bench/checkpoints.py            # the paper's size (30,000 prototypes) and the default, 1 h each
    python bench/checkpoints.py --quick    # 15 min of readings each

One core (BLAS pinned); times are wall time of this process, best of ``--repeats`` for the
restore. The load average is printed (the machine may be shared).
"""

from __future__ import annotations

import os

for variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[variable] = "1"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.config import Settings  # noqa: E402
from app.learning import checkpoints  # noqa: E402
from app.learning.checkpoints import ChainPosition  # noqa: E402
from engine.mpl import MPL_SENSORS, MPLSession  # noqa: E402
from engine.pipeline import HordePipeline  # noqa: E402

RATE_HZ = 4.0
FULL_EVERY_COMPARED = (1, 2, 5, 10, 20, 50)


def run_size(profile, hours: float, settings: Settings, seed: int, repeats: int) -> dict:
    n_readings = int(round(hours * 3600 * RATE_HZ))
    stream = MPLSession(duration_s=n_readings / RATE_HZ, step_s=1.0 / RATE_HZ, seed=seed).generate()
    pipeline = HordePipeline([s.low for s in MPL_SENSORS], [s.high for s in MPL_SENSORS], profile)
    every_steps, every_seconds = settings.checkpoint_every_steps, settings.checkpoint_every_seconds
    default_k = settings.checkpoint_full_every
    compared = sorted(set(FULL_EVERY_COMPARED) | {default_k})
    positions = {k: None for k in compared}
    written = {k: 0 for k in compared}
    fulls = {k: 0 for k in compared}
    full_sizes, delta_sizes, delta_rows, full_seconds, delta_seconds = [], [], [], [], []
    # The default K's current chain and the longest one seen: (blob, digest of its state).
    chain, longest_chain = [], []
    last_steps, last_t, learn_seconds = 0, float(stream.times[0]), 0.0
    for seq, (t, values) in enumerate(zip(stream.times, stream.values)):
        started = time.perf_counter()
        pipeline.learn(t, values)
        learn_seconds += time.perf_counter() - started
        due = pipeline.steps - last_steps >= every_steps or (t - last_t >= every_seconds and pipeline.steps > last_steps)
        if not due:
            continue
        last_steps, last_t = pipeline.steps, float(t)
        started = time.perf_counter()
        full = checkpoints.encode_full(pipeline, seq)
        full_seconds.append(time.perf_counter() - started)
        full_sizes.append(len(full.blob))
        rows = pipeline.changed_rows()
        delta = None
        if rows is not None:
            started = time.perf_counter()
            delta = checkpoints.encode_delta(pipeline, seq, rows)
            delta_seconds.append(time.perf_counter() - started)
            delta_sizes.append(len(delta.blob))
            delta_rows.append(rows.size)
            assert delta.digest == full.digest
        for k in compared:
            kind, _rows = checkpoints.choose_kind(pipeline, positions[k], k)
            chosen = delta if kind == checkpoints.DELTA else full
            written[k] += len(chosen.blob)
            fulls[k] += kind == checkpoints.FULL
            positions[k] = ChainPosition(len(full_sizes), 0 if kind == checkpoints.FULL
                                         else positions[k].deltas_since_full + 1)
            if k == default_k:
                chain = [(chosen.blob, chosen.digest)] if kind == checkpoints.FULL \
                    else chain + [(chosen.blob, chosen.digest)]
                if len(chain) >= len(longest_chain):
                    longest_chain = list(chain)
        pipeline.mark_saved()
    n_checkpoints = len(full_sizes)
    hours_run = n_readings / RATE_HZ / 3600

    def restore_seconds(links) -> float:
        """Best time to restore a chain as a learner does: decode, apply, load, check the digest."""
        best = float("inf")
        for _ in range(repeats):
            target = HordePipeline([s.low for s in MPL_SENSORS], [s.high for s in MPL_SENSORS], profile)
            started = time.perf_counter()
            checkpoints.restore_chain(target, [blob for blob, _digest in links], links[-1][1])
            best = min(best, time.perf_counter() - started)
        return best

    full_restore = restore_seconds(longest_chain[:1])
    chain_restore = restore_seconds(longest_chain)
    return {"prototypes": profile.prototypes, "n_active": profile.n_active, "readings": n_readings,
            "hours": hours_run, "checkpoints": n_checkpoints, "learn_seconds": learn_seconds,
            "written_per_hour": {k: written[k] / hours_run for k in compared},
            "fulls": fulls, "full_bytes": float(np.mean(full_sizes)),
            "delta_bytes": float(np.mean(delta_sizes)) if delta_sizes else float("nan"),
            "delta_rows_mean": float(np.mean(delta_rows)) if delta_rows else float("nan"),
            "delta_rows_max": int(np.max(delta_rows)) if delta_rows else 0,
            "full_write": float(np.median(full_seconds)),
            "delta_write": float(np.median(delta_seconds)) if delta_seconds else float("nan"),
            "chain_length": len(longest_chain), "full_restore": full_restore, "chain_restore": chain_restore,
            "default_k": default_k}


def report(result: dict) -> None:
    mb = 1e6
    k = result["default_k"]
    full_only, incremental = result["written_per_hour"][1], result["written_per_hour"][k]
    print(f"\n{result['prototypes']:,} prototypes ({result['n_active']} active) x 108 sensors: "
          f"{result['readings']:,} readings ({result['hours']:.2f} h at {RATE_HZ:g}/s), "
          f"{result['checkpoints']} checkpoints, learning {result['learn_seconds']:.1f} s")
    print(f"  full checkpoint {result['full_bytes'] / mb:.2f} MB, written in {result['full_write'] * 1e3:.0f} ms "
          f"(median, digest included)")
    print(f"  delta checkpoint {result['delta_bytes'] / mb:.2f} MB on average ({result['delta_rows_mean']:.0f} rows "
          f"changed per checkpoint on average, at most {result['delta_rows_max']} of {result['prototypes']:,}), "
          f"written in {result['delta_write'] * 1e3:.0f} ms")
    print(f"  bytes written per device in this run, per hour: full-only {full_only / mb:.1f} MB, incremental (K = {k}) "
          f"{incremental / mb:.1f} MB, ratio {full_only / incremental:.1f}x")
    per_hour = result["checkpoints"] / result["hours"]
    steady = {key: per_hour * (result["full_bytes"] + (key - 1) * result["delta_bytes"]) / key
              for key in result["written_per_hour"]}
    print(f"  steady state (a full every K checkpoints, the mean sizes measured above): full-only "
          f"{steady[1] / mb:.1f} MB/h, K = {k} {steady[k] / mb:.1f} MB/h, ratio {steady[1] / steady[k]:.1f}x; "
          + ", ".join(f"K={key}: {value / mb:.1f}" for key, value in steady.items()))
    print("  in this run, by checkpoint_full_every K: " + ", ".join(
        f"K={key}: {value / mb:.1f} MB/h ({result['fulls'][key]} full)"
        for key, value in result["written_per_hour"].items()))
    print(f"  restore: one full {result['full_restore'] * 1e3:.0f} ms; the longest chain seen at K = {k} "
          f"(1 full + {result['chain_length'] - 1} deltas) {result['chain_restore'] * 1e3:.0f} ms (digest checked)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="15 min of readings per size instead of 1 h")
    parser.add_argument("--hours", type=float, help="readings per size, in hours at 4/s (default 1, --quick 0.25)")
    parser.add_argument("--sizes", default="30000,default", help="prototype counts, 'default' for the settings'")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--repeats", type=int, default=3, help="restores timed, best of")
    args = parser.parse_args()
    hours = args.hours if args.hours is not None else (0.25 if args.quick else 1.0)
    settings = Settings()
    default_profile = settings.engine_profile()
    print(f"load average {os.getloadavg()[0]:.2f}; cadence: every {settings.checkpoint_every_steps} steps or "
          f"{settings.checkpoint_every_seconds:g} s; checkpoint_full_every K = {settings.checkpoint_full_every}",
          flush=True)
    for size in args.sizes.split(","):
        profile = default_profile if size == "default" else dataclasses.replace(default_profile,
                                                                               prototypes=int(size))
        report(run_size(profile, hours, settings, args.seed, args.repeats))
        sys.stdout.flush()
    print(f"\nload average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
