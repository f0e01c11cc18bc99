"""How far the float32 profile drifts from float64 over a long stream.

Two Hordes, float64 and float32, learn the same stream side by side; every 100 steps
the largest deviation of the predictions (relative to max(1, |prediction|)) and of the
step sizes (relative) is recorded. Two streams: a Kanerva-coded moving/resting arm
(16 GVFs, 2,000 prototypes, 64 active) and the random states of tests/test_horde.py
(6 GVFs, 300 features, 12 active). The Horde docstring states the tolerance.

    python bench/float32_drift.py                  # 100,000 steps, both backends
    python bench/float32_drift.py --steps 10000 --backend numba
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from engine import kernels  # noqa: E402
from engine.coding import SelectiveKanervaCoder  # noqa: E402
from engine.horde import Horde  # noqa: E402


def kanerva_stream(n_steps):
    """bench/engine.py's moving/resting arm, 16-d, coded by 2,000 prototypes (64 active)."""
    rng = np.random.default_rng(1)
    n_dims, observations = 16, np.empty((n_steps + 1, 16))
    position = rng.random(n_dims)
    for step in range(n_steps + 1):
        if (step // 100) % 2 == 0:
            position = np.clip(position + rng.normal(0, 0.01, n_dims), 0, 1)
            observations[step] = position
        else:
            observations[step] = np.clip(position + rng.normal(0, 1e-4, n_dims), 0, 1)
    coder = SelectiveKanervaCoder(n_dims, 2000, 64, seed=0)
    return list(coder.encode_batch(observations)), list(observations * 10), 2000, 64, n_dims


def random_states(n_steps):
    rng = np.random.default_rng(17)
    states, cumulants = [], []
    state = np.sort(rng.choice(300, 12, replace=False))
    cumulant = rng.normal(size=3)
    for step in range(n_steps + 1):
        if step % 200 >= 120:
            state = np.sort(rng.choice(300, 12, replace=False))
            cumulant = rng.normal(scale=2.0, size=3)
        states.append(state)
        cumulants.append(np.resize(cumulant, 6) * 3.0)
    return states, cumulants, 300, 12, 6


def drift(states, cumulants, n_features, n_active, n_gvfs, backend):
    exact = Horde(n_gvfs, n_features, gamma=0.9, alpha=1 / n_active, backend=backend)
    compact = Horde(n_gvfs, n_features, gamma=0.9, alpha=1 / n_active, backend=backend, dtype=np.float32)
    worst_prediction = worst_step_size = 0.0
    for t in range(len(states) - 1):
        exact.update(states[t], states[t + 1], cumulants[t])
        compact.update(states[t], states[t + 1], cumulants[t])
        if t % 100 == 99:
            reference = exact.predict(states[t + 1])
            difference = np.abs(compact.predict(states[t + 1]) - reference) / np.maximum(1.0, np.abs(reference))
            worst_prediction = max(worst_prediction, float(difference.max()))
            alphas = exact.step_sizes()
            worst_step_size = max(worst_step_size, float((np.abs(compact.step_sizes() - alphas) / alphas).max()))
    return worst_prediction, worst_step_size


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--backend", choices=["numba", "numpy", "both"], default="both")
    args = parser.parse_args(argv)
    backends = ["numba", "numpy"] if args.backend == "both" else [args.backend]
    if not kernels.AVAILABLE:
        backends = [b for b in backends if b != "numba"] or ["numpy"]
    print(f"float32 against float64 over {args.steps:,} steps (largest deviation seen, sampled every 100 steps)")
    print(f"{'stream':34s} {'backend':8s} {'predictions':>12s} {'step sizes':>11s}")
    for name, make in (("Kanerva moving/resting (16 GVFs)", kanerva_stream), ("random states (6 GVFs)", random_states)):
        stream = make(args.steps)
        for backend in backends:
            prediction, step_size = drift(*stream, backend=backend)
            print(f"{name:34s} {backend:8s} {prediction:12.2e} {step_size:11.2e}")


if __name__ == "__main__":
    main()
