"""Engine speed and memory at the paper's size, against a naive reference in the same run.

The naive reference is what a research script writes: one object per GVF holding dense
numpy vectors of every feature (as the GVF-Toolkit's AutoTDBD), updated in a Python
loop over the GVFs, and a coder that sorts all distances. Run on one core:

    python bench/engine.py            # the paper's size: 108 GVFs, 30,000 prototypes, 960 active
    python bench/engine.py --quick    # a smaller stream, same sizes

Prints steps/s for each part, the ratio to the naive reference, and bytes of learner
state per Horde.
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


def rate(n_steps, run):
    start = time.perf_counter()
    run()
    return n_steps / (time.perf_counter() - start)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--gvfs", type=int, default=108)
    parser.add_argument("--prototypes", type=int, default=30_000)
    parser.add_argument("--active", type=int, default=960)
    parser.add_argument("--steps", type=int, default=1_000, help="steps timed per fast variant")
    parser.add_argument("--naive-steps", type=int, default=12, help="steps timed per naive variant")
    parser.add_argument("--quick", action="store_true", help="300 steps, 4 naive steps")
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.naive_steps = 300, 4
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    n_dims = n_gvfs = args.gvfs
    coder = SelectiveKanervaCoder(n_dims, args.prototypes, args.active, seed=0)
    observations = observation_stream(args.steps + 1, n_dims)
    cumulants = observations * 10.0
    alpha = 1.0 / args.active
    print(f"hordewatch engine benchmark: {n_gvfs} GVFs, {args.prototypes} prototypes, "
          f"{args.active} active, {n_dims}-d input, {args.steps} steps, one core, "
          f"numba {'available' if kernels.AVAILABLE else 'not installed'}")

    coder.encode(observations[0])  # warm the caches and any compiled kernel
    encode_rate = rate(args.steps, lambda: [coder.encode(o) for o in observations[: args.steps]])
    active = [coder.encode(o) for o in observations]

    def horde_rate(learner, lam, backend, with_encode=False):
        horde = Horde(n_gvfs, coder.n_features, learner=learner, lam=lam, alpha=alpha, backend=backend)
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
    for backend in backends:
        rows.append((f"TIDBD update, lambda=0.9 [{backend}]", horde_rate("tidbd", 0.9, backend), None))
    for backend in backends:
        rows.append((f"full step: encode + TIDBD lambda=0 [{backend}]",
                     horde_rate("tidbd", 0.0, backend, with_encode=True), None))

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

    print(f"\n{'what':46s} {'steps/s':>10s} {'naive steps/s':>14s} {'ratio':>8s}")
    for name, fast_rate, _ in rows:
        base = naive[name.split(" [")[0]]
        print(f"{name:46s} {fast_rate:10.1f} {base:14.2f} {fast_rate / base:7.1f}x")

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
