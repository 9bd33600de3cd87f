"""Fig. 4 of the paper (Sec. V-A): PILCO in the lower dimensional systems against the
full state space, on fit, align and insertion, in one or both protocols.

    python -m sweeps.fig4 --out runs/fig4 [--preset paper] [--protocols direct,sequential]
                          [--master-seeds 0,1,2] [--precompile]

One sweep per protocol (every master seed's sessions trained together) into
``OUT/<protocol>/`` (results.json, table.md, fig4.png, graph.png, graph.gif).
Prints each table, then the paper's claims per primitive: the lower
dimensional system converges within a few trials (median trials to converge),
with a final error no larger than the full one's; with several master seeds
the table lists which comparisons hold in every seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys


def claims(results: dict) -> list[str]:
    """One line per primitive: the paper's Fig. 4 claims as this run measured them."""
    from softpeg_jax.sweep.report import summarise

    lines = []
    for primitive, per in summarise(results).items():
        test = per.get("_test")
        if test is None:
            continue
        low, full = test["pair"]
        lo, fu = per[low], per[full]
        lines.append(
            f"- {primitive}: trials to converge (median of the converged) {low} "
            f"{lo['trials_to_converge_median']:g} vs {full} {fu['trials_to_converge_median']:g}; "
            f"converged {lo['converged_fraction']:.0%} vs {fu['converged_fraction']:.0%}; "
            f"final-trial error p = {test['final_error_p']:.3g}")
    return lines


def main(argv=None) -> int:
    from softpeg_jax.cli import DefaultsHelpFormatter
    from softpeg_jax.sweep.cli import PRESET_NAMES, seed_list

    ap = argparse.ArgumentParser(prog="python -m sweeps.fig4", description=" ".join(__doc__.split("\n\n")[0].split()),
                                 formatter_class=DefaultsHelpFormatter)
    ap.add_argument("--out", required=True, help="folder of the run folders (one per protocol)")
    ap.add_argument("--preset", choices=PRESET_NAMES, default="paper", help="sweep preset (sessions, trials, rate)")
    ap.add_argument("--protocols", default="direct,sequential",
                    help="comma list of direct, sequential")
    ap.add_argument("--master-seeds", type=seed_list, default=(0,), metavar="S1,S2,...",
                    help="master seeds trained together; the report lists what holds in every seed")
    ap.add_argument("--precompile", action="store_true", help="compile ahead in background threads")
    args = ap.parse_args(argv)
    protocols = tuple(p.strip() for p in args.protocols.split(",") if p.strip())
    bad = [p for p in protocols if p not in ("direct", "sequential")]
    if bad or not protocols:
        ap.error(f"--protocols must be a comma list of direct, sequential; got {args.protocols!r}")

    import jax

    jax.config.update("jax_enable_x64", True)
    from softpeg_jax.checkpoint import CheckpointError
    from softpeg_jax.sweep import PRESETS, run_sweep
    from softpeg_jax.sweep.report import markdown_table

    for protocol in protocols:
        config = dataclasses.replace(PRESETS[args.preset], protocol=protocol, seeds=args.master_seeds)
        out = os.path.join(args.out, protocol)
        try:
            results = run_sweep(config, out, resume=os.path.isfile(os.path.join(out, "config.json")),
                                precompile=args.precompile)
        except (ValueError, CheckpointError, OSError) as e:
            print(f"sweeps.fig4: error: {e}", file=sys.stderr)
            return 2
        print(markdown_table(results))
        print(f"## The paper's claims, {protocol} protocol\n")
        print("\n".join(claims(results)) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
