"""Command-line entry point: ``softpeg <command> ...`` (also ``python -m softpeg_jax``).

Each sub-command lives in the module that owns the work. Such a module exposes
``add_parser(subparsers)`` (registers its flags; keeps its imports light) and
``run(args) -> int`` (does the work; heavy imports go here). This file only
collects them and dispatches.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys

# sub-command name -> module providing add_parser(subparsers) and run(args)
COMMANDS: dict[str, str] = {
    "scripted": "softpeg_jax.scripted_cli",
    "sweep": "softpeg_jax.sweep.cli",
    "graph": "softpeg_jax.sweep.graph_cli",
    "robot": "softpeg_jax.robot.cli",
    "baseline": "softpeg_jax.baseline.cli",
}


def positive_int(text: str) -> int:
    """argparse type: an integer > 0, with a message naming the bad value."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0, with a message naming the bad value."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Help with each flag's default: skipped where the help text names its own
    default or there is none (None, a switch); tuples and axis maps as typed."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if "default" in text or d is None or d is False or d is argparse.SUPPRESS or action.nargs == 0:
            return text
        if isinstance(d, dict):
            shown = ",".join(f"{k}={v}" for k, v in d.items())
        elif isinstance(d, tuple):
            shown = ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in d)
        elif isinstance(d, list) and not d:
            return text
        else:
            shown = str(d)
        return f"{text} (default: {shown})"


# PRNG seeds: jax.random.PRNGKey keeps only the low 32 bits without x64, and the
# sweep derives further seeds by small offsets; below 2**31 every seed is its own.
MAX_SEED = 2**31


def seed_int(text: str) -> int:
    """argparse type: a PRNG seed, an integer in [0, 2**31)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r}") from None
    if not 0 <= value < MAX_SEED:
        raise argparse.ArgumentTypeError(f"expected a seed in [0, 2**31), got {value}")
    return value


def finite_float(text: str) -> float:
    """argparse type: a finite number (no nan, no inf)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite positive number, got {text!r}")
    return value


def nonnegative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


class OneLineErrorParser(argparse.ArgumentParser):
    """A parser whose errors are one line on stderr (``PROG: error: MESSAGE (see --help)``),
    exit code 2; the usage block is printed only by ``--help``. Sub-command parsers
    inherit the class."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(prog="softpeg", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module in COMMANDS.items():
        importlib.import_module(module).add_parser(sub)
    return parser


def join_negative_lists(argv: list[str]) -> list[str]:
    """``--hole -0.3,0.2,0.1`` as ``--hole=-0.3,0.2,0.1``: argparse takes a value that
    starts with '-' and is not a plain number for an option, so a comma list of
    numbers starting with a negative one was refused ("expected one argument")."""
    out: list[str] = []
    for a in argv:
        if (out and out[-1].startswith("--") and "=" not in out[-1] and "," in a
                and len(a) > 1 and a[0] == "-" and (a[1].isdigit() or a[1] == ".")):
            out[-1] = f"{out[-1]}={a}"
        else:
            out.append(a)
    return out


def main(argv: list[str] | None = None) -> int:
    from softpeg_jax.xla_cpu import configure_xla_cpu

    configure_xla_cpu()
    args = build_parser().parse_args(join_negative_lists(sys.argv[1:] if argv is None else list(argv)))
    return int(importlib.import_module(COMMANDS[args.command]).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
