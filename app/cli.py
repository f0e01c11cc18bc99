"""The ``hordewatch`` command."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def engine_demo(args: argparse.Namespace) -> None:
    """Learn a Horde on a synthetic moving/resting stream and print what it learned."""
    from engine import Horde, SelectiveKanervaCoder

    rng = np.random.default_rng(args.seed)
    n_sensors, n_steps = 16, args.steps
    t = np.arange(n_steps) * 0.265
    moving = (t // 30) % 2 == 1  # 30 s of rest, 30 s of movement, ...
    phase = rng.random(n_sensors) * 2 * np.pi
    frequency = 0.05 + 0.1 * rng.random(n_sensors)
    motion = np.where(moving[:, None], np.sin(2 * np.pi * frequency * t[:, None] + phase), 0.0)
    readings = 0.5 + 0.4 * motion + rng.normal(0, 0.002, (n_steps, n_sensors))
    coder = SelectiveKanervaCoder(n_sensors, args.prototypes, max(1, round(args.prototypes * 0.032)), seed=args.seed)
    horde = Horde(n_sensors, coder.n_features, alpha=1 / coder.n_active)
    print(f"hordewatch engine demo: {n_sensors} sensors, {n_steps} steps, "
          f"{coder.n_prototypes} prototypes ({coder.n_active} active), TIDBD, backend {horde.backend}")
    started = time.perf_counter()
    active = coder.encode(readings[0])
    errors = np.empty((n_steps - 1, n_sensors))
    for step in range(1, n_steps):
        next_active = coder.encode(readings[step])
        errors[step - 1] = horde.update(active, next_active, readings[step])
        active = next_active
    elapsed = time.perf_counter() - started
    tenth = max(1, len(errors) // 10)
    print(f"learned {n_steps - 1} transitions in {elapsed:.2f} s ({(n_steps - 1) / elapsed:.0f} steps/s)")
    print(f"mean |TD error|: first tenth {np.abs(errors[:tenth]).mean():.4f}, "
          f"last tenth {np.abs(errors[-tenth:]).mean():.4f}")
    step_sizes = horde.step_sizes()[:, horde.updated_features()]
    print(f"step sizes of features learned from: min {step_sizes.min():.2e}, "
          f"median {np.median(step_sizes):.2e}, max {step_sizes.max():.2e} (initial {1 / coder.n_active:.2e})")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hordewatch", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser("demo", help="run the engine on a synthetic stream and print what it learned")
    demo.add_argument("--steps", type=int, default=2000)
    demo.add_argument("--prototypes", type=int, default=2000)
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(run=engine_demo)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    args.run(args)


if __name__ == "__main__":
    main(sys.argv[1:])
