"""The paper's real-robot protocol (Sec. V-B) in simulation, and its success rates.

    python -m sweeps.robot_protocol --out runs/robot [--master-seeds 0,1,2]

The ``robot`` preset: 5 Hz control, position-only states, T = 10 / 10 / 15,
1 random + 5 learning trials, 10 sessions, each primitive learned after the
earlier learned ones (sequential protocol). Prints the Fig. 7 analogue
(``OUT/fig4.png``: error per trial, mean ± std over the 10 sessions), each
primitive's success after learning as k/10 sessions beside the paper's
8/10, 9/10, 10/10, and the learned skill graph's end-to-end rate.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys


def main(argv=None) -> int:
    from softpeg_jax.cli import DefaultsHelpFormatter
    from softpeg_jax.sweep.cli import seed_list

    ap = argparse.ArgumentParser(prog="python -m sweeps.robot_protocol", description=" ".join(__doc__.split("\n\n")[0].split()),
                                 formatter_class=DefaultsHelpFormatter)
    ap.add_argument("--out", required=True, help="run folder (resumed if it holds one)")
    ap.add_argument("--master-seeds", type=seed_list, default=(0,), metavar="S1,S2,...",
                    help="master seeds trained together; the report lists what holds in every seed")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from softpeg_jax.checkpoint import CheckpointError
    from softpeg_jax.sweep import PRESETS, run_sweep
    from softpeg_jax.sweep.report import graph_section, rates_beside_paper

    config = dataclasses.replace(PRESETS["robot"], seeds=args.master_seeds)
    try:
        results = run_sweep(config, args.out, resume=os.path.isfile(os.path.join(args.out, "config.json")))
    except (ValueError, CheckpointError, OSError) as e:
        print(f"sweeps.robot_protocol: error: {e}", file=sys.stderr)
        return 2
    print("## Success after 1 random + 5 learning trials (sessions whose last trial succeeded)\n")
    print(rates_beside_paper(results) + "\n")
    if results.get("graph"):
        print(graph_section(results))
    print(f"Fig. 7 analogue: {os.path.join(args.out, 'fig4.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
