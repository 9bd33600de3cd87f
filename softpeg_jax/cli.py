"""Command-line entry point: ``softpeg <command> ...`` (also ``python -m softpeg_jax``).

Each sub-command lives in the module that owns the work; this file only parses
flags and dispatches, so importing it is cheap.
"""

from __future__ import annotations

import argparse
import sys


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="softpeg", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    scripted = sub.add_parser(
        "scripted",
        help="run the hand-written reference controller over randomised resets",
    )
    scripted.add_argument("--episodes", type=_positive_int, default=200)
    scripted.add_argument("--seed", type=int, default=0)
    scripted.add_argument(
        "--jitter-mm", type=float, default=3.0, help="hole position jitter (uniform +-, mm)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "scripted":
        from softpeg_jax.envs.scripted import scripted_cli

        return scripted_cli(args)
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
