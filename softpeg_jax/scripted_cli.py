"""``softpeg scripted``: the hand-written reference controller over randomised resets."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    from softpeg_jax.cli import nonnegative_float, positive_int, seed_int

    p = sub.add_parser(
        "scripted",
        help="run the scripted reference controller (no learning) over randomised resets",
    )
    p.add_argument("--episodes", type=positive_int, default=200,
                   help="randomised resets, all run in one vmapped call")
    p.add_argument("--seed", type=seed_int, default=0, help="PRNG seed of the resets and the jitter")
    p.add_argument(
        "--jitter-mm", type=nonnegative_float, default=3.0, help="hole position jitter, uniform +- (mm)"
    )


def run(args: argparse.Namespace) -> int:
    from softpeg_jax.envs.scripted import scripted_cli

    return scripted_cli(args)
