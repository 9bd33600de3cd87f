"""``softpeg sweep``: the Fig. 4 comparison (low vs full dimensional PILCO)."""

from __future__ import annotations

import argparse
import dataclasses
import sys


def _csv(choices: tuple[str, ...]):
    def parse(text: str) -> tuple[str, ...]:
        items = tuple(t.strip() for t in text.split(",") if t.strip())
        bad = [t for t in items if t not in choices]
        if not items or bad:
            raise argparse.ArgumentTypeError(
                f"expected a comma-separated subset of {','.join(choices)}, got {text!r}")
        return items

    return parse


def add_parser(sub: argparse._SubParsersAction) -> None:
    from softpeg_jax.cli import positive_int

    p = sub.add_parser("sweep", help="train all seeds x variants and write the Fig. 4 plot and table")
    p.add_argument("--preset", choices=("quick", "paper"), default="quick")
    p.add_argument("--out", required=True, help="run folder (new, or existing with --resume)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--seeds", type=positive_int, help="sessions per variant (overrides the preset)")
    p.add_argument("--trials", type=positive_int, help="learning trials (overrides the preset)")
    p.add_argument("--primitives", type=_csv(("fit", "align", "insertion")))
    p.add_argument("--variants", type=_csv(("low", "full", "low_pos", "full_pos")))
    p.add_argument("--protocol", choices=("direct", "sequential"))
    p.add_argument("--checkpoint-every", type=int, help="trials between checkpoints (0: per primitive)")
    p.add_argument("--float32", action="store_true", help="run in float32 (default float64)")


def config_from_args(args: argparse.Namespace):
    from softpeg_jax.sweep import PRESETS

    cfg = PRESETS[args.preset]
    overrides = {
        "n_seeds": args.seeds,
        "n_learning_trials": args.trials,
        "primitives": args.primitives,
        "variants": args.variants,
        "protocol": args.protocol,
        "checkpoint_every": args.checkpoint_every,
        "float64": False if args.float32 else None,
    }
    return dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


def run(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    from softpeg_jax.checkpoint import CheckpointError
    from softpeg_jax.sweep import run_sweep
    from softpeg_jax import report

    try:
        cfg = config_from_args(args)
        results = run_sweep(cfg, args.out, resume=args.resume)
    except (ValueError, CheckpointError) as e:
        print(f"softpeg sweep: error: {e}", file=sys.stderr)
        return 2
    print(report.markdown_table(results))
    print(f"wrote {args.out}/results.json, table.md, fig4.png")
    return 0
