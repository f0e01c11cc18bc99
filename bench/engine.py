"""Engine speed and memory at the paper's size, against a naive reference in the same run.

The naive reference is what a research script writes: one object per GVF holding dense
numpy vectors of every feature (as the GVF-Toolkit's AutoTDBD), updated in a Python
loop over the GVFs, and a coder that sorts all distances. Run on one core:

    python bench/engine.py            # the paper's size: 108 GVFs, 30,000 prototypes, 960 active
    python bench/engine.py --quick    # a smaller stream, same sizes

Prints steps/s for each part, the ratio to the naive reference, and bytes of learner
state per Horde; then a roofline: this machine's memory bandwidth (a streaming copy of
a 256 MB array), and for each stage the bytes it must move per step, the time that
bandwidth allows, and measured time over that limit; then the batched encoding of 64
devices' readings (one matrix product) against encoding them one at a time.

The fast variants are timed ``--repeats`` times (best of, default 3: the machine is
shared, and the best run is the least disturbed), in CPU time of the benchmark's thread
(wall time on a loaded machine measures the waits for a core); every ratio is measured
in this run. The load average is printed at the start and the end.
"""

from __future__ import annotations

import os

# One core, as the acceptance asks: pin BLAS before numpy loads, and the process after.
for variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[variable] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from engine import kernels  # noqa: E402
from engine.coding import SelectiveKanervaCoder  # noqa: E402
from engine.detection import log_step_size_means  # noqa: E402
from engine.horde import Horde  # noqa: E402


class NaiveAutoTIDBD:
    """One GVF, dense vectors, Algorithm 1 with the errata: the research-script way."""

    def __init__(self, n_features, alpha, gamma=0.9, lam=0.0, theta=0.01, tau=1e4):
        self.gamma, self.lam, self.theta, self.tau = gamma, lam, theta, tau
        self.w = np.zeros(n_features)
        self.h = np.zeros(n_features)
        self.z = np.zeros(n_features)
        self.xi = np.zeros(n_features)
        self.beta = np.full(n_features, np.log(alpha))

    def update(self, x, x_next, cumulant):
        delta = cumulant + self.gamma * self.w @ x_next - self.w @ x
        self.z = self.gamma * self.lam * self.z + x
        change = self.gamma * x_next - x
        meta_gradient = delta * change * self.h
        self.xi = np.maximum(
            np.abs(meta_gradient),
            self.xi - (1 / self.tau) * np.exp(self.beta) * change * self.z * (np.abs(meta_gradient) - self.xi),
        )
        self.beta -= self.theta * np.divide(
            meta_gradient, self.xi, out=np.zeros_like(self.xi), where=self.xi > 0
        )
        overshoot = max(-np.exp(self.beta) @ (change * self.z), 1.0)
        self.beta -= np.log(overshoot)
        alpha = np.exp(self.beta)
        self.w += alpha * delta * self.z
        self.h = self.h * np.maximum(1 + alpha * self.z * change, 0) + alpha * delta * self.z
        return delta


class NaiveTD:
    """One GVF, dense vectors, TD(lambda) with accumulating traces."""

    def __init__(self, n_features, alpha, gamma=0.9, lam=0.0):
        self.alpha, self.gamma, self.lam = alpha, gamma, lam
        self.w = np.zeros(n_features)
        self.z = np.zeros(n_features)

    def update(self, x, x_next, cumulant):
        delta = cumulant + self.gamma * self.w @ x_next - self.w @ x
        self.z = self.gamma * self.lam * self.z + x
        self.w += self.alpha * delta * self.z
        return delta


def naive_encode(prototypes, observation, n_active):
    distances = np.linalg.norm(prototypes - observation, axis=1)
    return np.sort(np.argsort(distances)[:n_active])


def dense(active, n_features):
    x = np.zeros(n_features)
    x[active] = 1.0
    return x


def observation_stream(n_steps, n_dims, seed=0, block=100):
    """Alternating blocks of a moving arm (a random walk) and a resting one (tiny noise)."""
    rng = np.random.default_rng(seed)
    observations = np.empty((n_steps, n_dims))
    position = rng.random(n_dims)
    for step in range(n_steps):
        if (step // block) % 2 == 0:
            position = np.clip(position + rng.normal(0, 0.01, n_dims), 0, 1)
            observations[step] = position
        else:
            observations[step] = np.clip(position + rng.normal(0, 1e-4, n_dims), 0, 1)
    return observations


REPEATS = 3


def rate(n_steps, run, repeats=None):
    """Steps per CPU-second of ``run`` (which does ``n_steps``), best of ``repeats`` runs.

    CPU time of this thread (``time.thread_time``), not wall time: on a shared machine
    with more runnable processes than cores, wall time mostly measures the waits for a
    core. On an idle core the two agree.
    """
    best = float("inf")
    for _ in range(repeats or REPEATS):
        start = time.thread_time()
        run()
        best = min(best, time.thread_time() - start)
    return n_steps / best


def memory_bandwidth(megabytes=256, repeats=5):
    """Bytes per second of a streaming copy (read + write counted) of a ``megabytes`` array."""
    source = np.ones(megabytes * 2**20 // 8)
    target = np.empty_like(source)
    np.copyto(target, source)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        np.copyto(target, source)
        best = min(best, time.perf_counter() - start)
    return 2 * source.nbytes / best


def encode_bytes(coder, observations, scanned_fraction=1.0):
    """Bytes the single-reading encode must read from memory: the uint8 scan of every
    prototype (for the readings that make a new scan: a reading close to the last one reuses
    its scores, ``engine.coding``), and the float64 rows of the prototypes ranked exactly
    (their mean count: the band of scores within two bounds, and a bin, of the threshold)."""
    blocks, _, centring = coder._quantisation()
    counts = []
    for observation in observations[:50]:
        products = blocks.transpose(0, 2, 1).reshape(-1, coder.n_dims)[: coder.n_prototypes] @ observation
        approx = coder._half_squared_norms - products / 255 - observation.mean() * centring
        bound = float(coder._bounds(observation, quantised=True))
        pivot = np.partition(approx, coder.n_active - 1)[coder.n_active - 1]
        bin_width = (approx.max() - approx.min()) / 4096
        band = (approx <= pivot + 2 * bin_width + 2 * bound) & (approx >= pivot - bin_width - 2 * bound)
        counts.append(int(band.sum()))
    candidates = float(np.mean(counts))
    return blocks.nbytes * scanned_fraction + candidates * coder.n_dims * 8, candidates


def tidbd_bytes(active, n_gvfs, itemsize):
    """Bytes one TIDBD(0) step must move: every support row's weights, step sizes,
    normalisers and update traces read, step sizes and normalisers written, and the
    weights and update traces of the rows of S_t written."""
    rows = np.mean([np.union1d(a, b).size for a, b in zip(active[:-1], active[1:])])
    written = np.mean([a.size for a in active[:-1]])
    return (rows * 6 + written * 2) * n_gvfs * itemsize, rows


def whole_matrix_summaries(horde, updated, bins):
    """The baseline: every feature's step sizes built, then each GVF's learned columns gathered
    and summarised one GVF at a time (the snapshot path before it held the learned features only)."""
    # As Horde.step_sizes() built them then (column-ordered, no copy into C order).
    step_sizes = (horde.relative_step_sizes.T * np.exp(horde.log_step_size_scale)[:, None]).astype(horde.dtype)
    selected = np.flatnonzero(updated)
    means = np.empty(step_sizes.shape[0])
    counts = np.empty((step_sizes.shape[0], bins.n_bins + 2), dtype=np.int64)
    scale = bins.n_bins / (bins.log10_max - bins.log10_min)
    for gvf in range(step_sizes.shape[0]):
        row = step_sizes[gvf, selected].astype(np.float64)
        means[gvf] = np.log(row).mean()
        position = np.floor(np.clip((np.log10(row) - bins.log10_min) * scale, -1.0, bins.n_bins))
        counts[gvf] = np.bincount(position.astype(np.int64) + 1, minlength=bins.n_bins + 2)
    return means, counts


def snapshot_costs(n_gvfs, coder, active, cumulants, alpha, steps):
    """What one step-size snapshot costs the learner (every ``snapshot_every`` readings): the step
    sizes of the learned features, the detector's per-GVF log means and the stored histograms."""
    from app.monitoring.histograms import HistogramBins, step_size_histograms

    horde = Horde(n_gvfs, coder.n_features, learner="tidbd", alpha=alpha)
    for t in range(steps):
        horde.update(active[t], active[t + 1], cumulants[t + 1])
    updated = horde.updated_features()
    bins = HistogramBins(-6.0, 0.0, 120)

    def snapshot():
        learned = horde.step_sizes(np.flatnonzero(updated))
        return log_step_size_means(learned), step_size_histograms(learned, bins)

    means, counts = snapshot()
    reference_means, reference_counts = whole_matrix_summaries(horde, updated, bins)
    assert np.array_equal(means, reference_means) and np.array_equal(counts, reference_counts)
    fast, whole = rate(1, snapshot), rate(1, lambda: whole_matrix_summaries(horde, updated, bins))
    print(f"\nstep-size snapshot ({int(updated.sum()):,d} of {coder.n_features:,d} features learned after {steps} "
          f"steps; log means + histograms, the same bits both ways):")
    print(f"  whole matrix, one GVF at a time {1e3 / whole:8.2f} ms")
    print(f"  learned features, every GVF     {1e3 / fast:8.2f} ms   {fast / whole:.1f}x faster")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--gvfs", type=int, default=108)
    parser.add_argument("--prototypes", type=int, default=30_000)
    parser.add_argument("--active", type=int, default=960)
    parser.add_argument("--steps", type=int, default=1_000, help="steps timed per fast variant")
    parser.add_argument("--naive-steps", type=int, default=12, help="steps timed per naive variant")
    parser.add_argument("--quick", action="store_true", help="300 steps, 4 naive steps, 2 repeats")
    parser.add_argument("--repeats", type=int, default=3, help="timings of each fast variant (best of)")
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.naive_steps, args.repeats = 300, 4, 2
    global REPEATS
    REPEATS = args.repeats
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    n_dims = n_gvfs = args.gvfs
    coder = SelectiveKanervaCoder(n_dims, args.prototypes, args.active, seed=0)
    observations = observation_stream(args.steps + 1, n_dims)
    cumulants = observations * 10.0
    alpha = 1.0 / args.active
    print(f"hordewatch engine benchmark: {n_gvfs} GVFs, {args.prototypes} prototypes, "
          f"{args.active} active, {n_dims}-d input, {args.steps} steps, one core, "
          f"numba {'available' if kernels.AVAILABLE else 'not installed'}; times are CPU time, best of "
          f"{REPEATS}; load average {os.getloadavg()[0]:.1f}")

    coder.encode(observations[0])  # warm the caches and any compiled kernel
    reused_before, shortlisted_before = coder.scans_reused, coder.selections_shortlisted
    encode_rate = rate(args.steps, lambda: [coder.encode(o) for o in observations[: args.steps]])
    reused_fraction = (coder.scans_reused - reused_before) / (args.steps * REPEATS)
    shortlisted_fraction = (coder.selections_shortlisted - shortlisted_before) / (args.steps * REPEATS)
    # The stream alternates blocks of 100 moving and 100 resting readings: each kind alone.
    moving = [o for step, o in enumerate(observations[: args.steps]) if (step // 100) % 2 == 0]
    resting = [o for step, o in enumerate(observations[: args.steps]) if (step // 100) % 2 == 1]
    moving_rate = rate(len(moving), lambda: [coder.encode(o) for o in moving])
    resting_rate = rate(len(resting), lambda: [coder.encode(o) for o in resting]) if resting else float("nan")
    active = [coder.encode(o) for o in observations]

    def horde_rate(learner, lam, backend, with_encode=False, dtype=np.float64):
        horde = Horde(n_gvfs, coder.n_features, learner=learner, lam=lam, alpha=alpha, backend=backend,
                      dtype=dtype)
        horde.update(active[0], active[1], cumulants[1])  # compile / warm up

        def run():
            previous = active[0]
            for t in range(args.steps):
                current = coder.encode(observations[t + 1]) if with_encode else active[t + 1]
                horde.update(previous, current, cumulants[t + 1])
                previous = current

        return rate(args.steps, run)

    backends = ["numba", "numpy"] if kernels.AVAILABLE else ["numpy"]
    rows = [("encode", encode_rate, None)]
    rows.append(("TD update, lambda=0", horde_rate("td", 0.0, "numpy"), None))
    for backend in backends:
        rows.append((f"TIDBD update, lambda=0 [{backend}]", horde_rate("tidbd", 0.0, backend), None))
    rows.append(("TIDBD update, lambda=0 [numba float32]" if kernels.AVAILABLE else
                 "TIDBD update, lambda=0 [numpy float32]",
                 horde_rate("tidbd", 0.0, backends[0], dtype=np.float32), None))
    for backend in backends:
        rows.append((f"TIDBD update, lambda=0.9 [{backend}]", horde_rate("tidbd", 0.9, backend), None))
    for backend in backends:
        rows.append((f"full step: encode + TIDBD lambda=0 [{backend}]",
                     horde_rate("tidbd", 0.0, backend, with_encode=True), None))
    rows.append((f"full step: encode + TIDBD lambda=0 [{backends[0]} float32]",
                 horde_rate("tidbd", 0.0, backends[0], with_encode=True, dtype=np.float32), None))

    # The naive reference, same stream, same process.
    n = args.naive_steps
    naive_encode_rate = rate(n, lambda: [naive_encode(coder.prototypes, o, args.active) for o in observations[:n]])
    dense_x = [dense(a, coder.n_features) for a in active[: n + 1]]

    def naive_rate(make, with_encode=False):
        gvfs = [make() for _ in range(n_gvfs)]

        def run():
            for t in range(n):
                x_next = (dense(naive_encode(coder.prototypes, observations[t + 1], args.active), coder.n_features)
                          if with_encode else dense_x[t + 1])
                for gvf, learner in enumerate(gvfs):
                    learner.update(dense_x[t], x_next, cumulants[t + 1, gvf])

        return rate(n, run)

    naive = {
        "encode": naive_encode_rate,
        "TD update, lambda=0": naive_rate(lambda: NaiveTD(coder.n_features, alpha)),
        "TIDBD update, lambda=0": naive_rate(lambda: NaiveAutoTIDBD(coder.n_features, alpha)),
        "TIDBD update, lambda=0.9": naive_rate(lambda: NaiveAutoTIDBD(coder.n_features, alpha, lam=0.9)),
        "full step: encode + TIDBD lambda=0": naive_rate(lambda: NaiveAutoTIDBD(coder.n_features, alpha), True),
    }

    print(f"\n{'what':52s} {'steps/s':>10s} {'naive steps/s':>14s} {'ratio':>8s}")
    for name, fast_rate, _ in rows:
        base = naive[name.split(" [")[0]]
        print(f"{name:52s} {fast_rate:10.1f} {base:14.2f} {fast_rate / base:7.1f}x")

    print(f"\nencode by kind of reading: {reused_fraction:.0%} of the stream's readings reused the last scan "
          f"(resting); moving {1e6 / moving_rate:.0f} us per reading, resting {1e6 / resting_rate:.0f} us; "
          f"{shortlisted_fraction:.0%} of the selections were proven from the scan's shortlist alone")

    # The roofline: bytes each stage must move per step, at this machine's bandwidth.
    bandwidth = memory_bandwidth()
    measured = {name: fast for name, fast, _ in rows}
    encode_moved, candidates = encode_bytes(coder, observations, scanned_fraction=1.0 - reused_fraction)
    tidbd64, support_rows = tidbd_bytes(active, n_gvfs, 8)
    tidbd32, _ = tidbd_bytes(active, n_gvfs, 4)
    main = backends[0]
    stages = [
        ("encode (uint8 scan + exact re-rank)", encode_moved, measured["encode"]),
        (f"TIDBD update, lambda=0 [{main}]", tidbd64, measured[f"TIDBD update, lambda=0 [{main}]"]),
        (f"TIDBD update, lambda=0 [{main} float32]", tidbd32,
         measured[f"TIDBD update, lambda=0 [{main} float32]"]),
        (f"full step [{main}]", encode_moved + tidbd64, measured[f"full step: encode + TIDBD lambda=0 [{main}]"]),
        (f"full step [{main} float32]", encode_moved + tidbd32,
         measured[f"full step: encode + TIDBD lambda=0 [{main} float32]"]),
    ]
    print(f"\nroofline: streaming copy of 256 MB: {bandwidth / 1e9:.1f} GB/s (read + write); "
          f"{candidates:.0f} prototypes ranked exactly per reading, {support_rows:.0f} support rows per step")
    print(f"{'stage':46s} {'MB/step':>8s} {'limit us':>9s} {'measured us':>12s} {'measured/limit':>15s} "
          f"{'vs naive':>9s}")
    for name, moved, fast_rate in stages:
        limit = moved / bandwidth
        naive_name = "encode" if name.startswith("encode") else (
            "TIDBD update, lambda=0" if name.startswith("TIDBD") else "full step: encode + TIDBD lambda=0")
        print(f"{name:46s} {moved / 1e6:8.2f} {limit * 1e6:9.0f} {1e6 / fast_rate:12.0f} "
              f"{1 / fast_rate / limit:14.1f}x {fast_rate / naive[naive_name]:8.1f}x")

    # Cross-device batching: 64 devices' pending readings as one matrix product.
    devices = 64
    pending = observations[:devices]
    one_at_a_time = rate(devices, lambda: [coder.encode(o) for o in pending])
    batched = rate(devices, lambda: coder.encode_pending([row[None, :] for row in pending]))
    assert all(np.array_equal(a, coder.encode(o)) for a, o in
               zip(np.vstack(coder.encode_pending([row[None, :] for row in pending])), pending))
    print(f"\nbatched encoding of {devices} devices' readings (one product, same features as one at a time):")
    print(f"  one at a time {1e6 / one_at_a_time:8.0f} us per reading")
    print(f"  batched       {1e6 / batched:8.0f} us per reading   ratio {batched / one_at_a_time:.2f}x")

    snapshot_costs(n_gvfs, coder, active, cumulants, alpha, args.steps)

    print(f"\nload average at the end: {os.getloadavg()[0]:.1f} (2 cores)")
    print("\nlearner state per Horde (bytes of numpy arrays):")
    for learner, lam in (("tidbd", 0.0), ("tidbd", 0.9), ("td", 0.0)):
        for dtype in (np.float64, np.float32):
            horde = Horde(n_gvfs, coder.n_features, learner=learner, lam=lam, alpha=alpha, dtype=dtype)
            print(f"  {learner:5s} lambda={lam:<3} {np.dtype(dtype).name:8s} {horde.nbytes:>12,d} B "
                  f"= {horde.nbytes / 1e6:7.1f} MB")
    naive_bytes = sum(v.nbytes for v in vars(NaiveAutoTIDBD(coder.n_features, alpha)).values()
                      if isinstance(v, np.ndarray)) * n_gvfs
    print(f"  naive TIDBD float64          {naive_bytes:>12,d} B = {naive_bytes / 1e6:7.1f} MB")
    print(f"  coder prototypes float64     {coder.prototypes.nbytes:>12,d} B "
          f"= {coder.prototypes.nbytes / 1e6:7.1f} MB (shared, seeded: not saved per Horde)")


if __name__ == "__main__":
    main()
