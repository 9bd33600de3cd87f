"""The wrist design study: how the compliant wrist's rotational stiffness and the hole's
clearance change what PILCO learns, on fit and align, for the dimensional variants.

    python -m sweeps.wrist_design --out runs/wrist_design [--preset quick]
                                  [--rot-stiffness 0.1,0.2,0.4,0.8,1.6] [--clearance 1e-4,2.5e-4,5e-4,1e-3]
                                  [--seeds 4] [--master-seeds 0] [--variants low,full]
                                  [--precompile]

One sweep over the grid rotational stiffness × clearance (``softpeg sweep
--vary``): every cell's sessions of every variant train together, each cell
with the same session seeds. The README's study (8 × 8 cells, 30 sessions,
both variants; 205 s on one H100):

    python -m sweeps.wrist_design --out DIR --seeds 30 --precompile \
        --rot-stiffness 0.1,0.15,0.2,0.3,0.4,0.8,1.6,3.2 \
        --clearance 5e-5,1e-4,1.5e-4,2.5e-4,3.5e-4,5e-4,7.5e-4,1e-3

Writes ``OUT/design.png`` (heat maps of the final error, the last-trial
success rate and the trials to converge, one panel per variant), ``OUT/table.md`` (a table per cell, the best cell with its
intervals) and ``OUT/results.json`` (``"cells"``); prints the best cells.
A run folder that holds a run of the same study is resumed.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys


def _values(name: str):
    """argparse type: a comma list of values of design parameter ``name``."""
    def parse(text: str) -> tuple[float, ...]:
        from softpeg_jax.design_grid import check_design, parse_vary

        try:
            return check_design((parse_vary(f"{name}={text}"),))[0][1]
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    return parse


def parse_args(argv=None) -> argparse.Namespace:
    from softpeg_jax.cli import DefaultsHelpFormatter, positive_int
    from softpeg_jax.sweep.cli import PRESET_NAMES, VARIANTS, choice_list, seed_list

    ap = argparse.ArgumentParser(prog="python -m sweeps.wrist_design",
                                 description=" ".join(__doc__.split("\n\n")[0].split()),
                                 formatter_class=DefaultsHelpFormatter)
    ap.add_argument("--out", required=True, help="run folder (resumed if it holds one)")
    ap.add_argument("--preset", choices=PRESET_NAMES, default="quick",
                    help="sweep preset (trials, budgets, rate); its primitives become fit, align")
    ap.add_argument("--rot-stiffness", type=_values("wrist_rot_stiffness"), default=(0.1, 0.2, 0.4, 0.8, 1.6),
                    metavar="K1,K2,...", help="wrist rotational stiffness values, N·m/rad (default model: 0.4)")
    ap.add_argument("--clearance", type=_values("clearance"), default=(1e-4, 2.5e-4, 5e-4, 1e-3),
                    metavar="C1,C2,...", help="clearance values, m (default model: 1e-4)")
    ap.add_argument("--seeds", type=positive_int, help="sessions per variant and cell (default: the preset's)")
    ap.add_argument("--master-seeds", type=seed_list, default=(0,), metavar="S1,S2,...",
                    help="master seeds, each with --seeds sessions per cell")
    ap.add_argument("--variants", type=choice_list(VARIANTS), metavar="V1,V2,...",
                    help="dimensional variants (default: the preset's)")
    ap.add_argument("--precompile", action="store_true", help="compile ahead in background threads")
    return ap.parse_args(argv)


def study_config(args: argparse.Namespace):
    """The study's SweepConfig: the preset (its variants unless ``--variants``, its
    protocol) with fit and align and the grid rotational stiffness × clearance."""
    from softpeg_jax.sweep import PRESETS

    config = dataclasses.replace(
        PRESETS[args.preset], primitives=("fit", "align"), seeds=args.master_seeds,
        design=(("wrist_rot_stiffness", args.rot_stiffness), ("clearance", args.clearance)))
    if args.variants is not None:
        config = dataclasses.replace(config, variants=args.variants)
    return config if args.seeds is None else dataclasses.replace(config, n_seeds=args.seeds)


def best_lines(results: dict) -> list[str]:
    """One line per primitive and variant: its best cell with the Wilson interval."""
    from softpeg_jax.design_grid import cell_label
    from softpeg_jax.sweep.design_report import best_cells

    return [f"- {p} / {v}: {cell_label(b['params'])}: success {b['successes'][0]}/{b['successes'][1]} "
            f"(95 % CI {b['ci95'][0]:.0%}–{b['ci95'][1]:.0%})"
            for p, per in best_cells(results).items() for v, b in per.items()]


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from softpeg_jax.checkpoint import CheckpointError
    from softpeg_jax.sweep import run_sweep
    from softpeg_jax.sweep.report import markdown_table

    try:
        config = study_config(args)
        results = run_sweep(config, args.out, resume=os.path.isfile(os.path.join(args.out, "config.json")),
                            precompile=args.precompile)
    except (ValueError, CheckpointError, OSError) as e:
        print(f"sweeps.wrist_design: error: {e}", file=sys.stderr)
        return 2
    print(markdown_table(results))
    print("## Best cells\n")
    print("\n".join(best_lines(results)) + "\n")
    print(f"Heat maps: {os.path.join(args.out, 'design.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
