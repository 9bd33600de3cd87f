"""Model-free baselines against PILCO on one primitive: the comparison figure and table.

    python -m sweeps.baseline_comparison --pilco RUN --baseline DIR [--baseline DIR ...]
                                         --out FIG.png [--after-trial 5]

RUN is a ``softpeg sweep`` run folder (its results.json) that learned the
baselines' primitive; each DIR a ``softpeg baseline`` folder of that primitive
and control rate. Writes FIG.png (success and error at the episode end against
environment steps and wall-clock, PILCO's trials marked, every PILCO variant of
the run) and FIG.md (the steps each method needs to reach the success rate
PILCO's baselines' variant reaches after ``--after-trial`` learning trials, and
that in robot time at 20 Hz and 5 Hz), and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def label(doc: dict) -> str:
    """'PPO, low, 16 envs' (', shaped reward' where it is not PILCO's)."""
    c = doc["config"]
    shaped = ", shaped reward" if c.get("reward", "saturating") != "saturating" else ""
    return f"{c['algo'].upper()}, {c['variant']}, {c['num_envs']} envs{shaped}"


def build(pilco_results: dict, baselines: dict[str, dict], after_trial: int, target_variant: str = "low"):
    """(figure PNG bytes, table markdown) of one comparison: every baseline against the
    success rate PILCO's ``target_variant`` sessions reach after ``after_trial`` trials."""
    from softpeg_jax.baseline.compare import comparison_rows, comparison_table, pilco_marks
    from softpeg_jax.baseline.plot import curves_png

    configs = [d["config"] for d in baselines.values()]
    primitive = configs[0]["primitive"]
    if any(c["primitive"] != primitive for c in configs):
        raise ValueError(f"the baselines learned different primitives: {sorted({c['primitive'] for c in configs})}")
    if primitive not in pilco_results.get("results", {}):
        raise ValueError(f"the PILCO run did not learn {primitive}")
    marks = {f"PILCO, {v}": pilco_marks(pilco_results, primitive, v) for v in pilco_results["results"][primitive]}
    hz = {c["control_hz"] for c in configs} | {m["control_hz"] for m in marks.values()}
    if len(hz) != 1:
        raise ValueError(f"the runs control at different rates {sorted(hz)} Hz")
    key = f"PILCO, {target_variant}"
    if key not in marks:
        raise ValueError(f"the PILCO run has no {target_variant} variant of {primitive}")
    rows = comparison_rows(baselines, marks[key], after_trial)
    return curves_png(baselines, marks), comparison_table(rows)


def main(argv=None) -> int:
    from softpeg_jax.baseline.cli import read_baseline_results
    from softpeg_jax.cli import DefaultsHelpFormatter, positive_int
    from softpeg_jax.fileio import atomic_write_files

    ap = argparse.ArgumentParser(prog="python -m sweeps.baseline_comparison",
                                 description=" ".join(__doc__.split("\n\n")[0].split()),
                                 formatter_class=DefaultsHelpFormatter)
    ap.add_argument("--pilco", required=True, metavar="RUN", help="a softpeg sweep run folder")
    ap.add_argument("--baseline", required=True, action="append", metavar="DIR",
                    help="a softpeg baseline folder (repeat for several)")
    ap.add_argument("--out", required=True, metavar="FIG.png", help="figure path (the table goes beside it, .md)")
    ap.add_argument("--after-trial", type=positive_int, default=5,
                    help="PILCO learning trial whose success rate the baselines must reach")
    ap.add_argument("--target-variant", default="low",
                    help="PILCO variant whose success rate the baselines must reach")
    args = ap.parse_args(argv)
    try:
        path = os.path.join(args.pilco, "results.json")
        try:
            with open(path) as f:
                pilco = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read the PILCO run's {path}: {e}") from e
        docs = [read_baseline_results(d) for d in args.baseline]
        baselines = {}
        for d in docs:
            name, n = label(d), 2
            while name in baselines:
                name, n = f"{label(d)} ({n})", n + 1
            baselines[name] = d
        png, table = build(pilco, baselines, args.after_trial, args.target_variant)
        md = os.path.splitext(args.out)[0] + ".md"
        atomic_write_files({args.out: png, md: table.encode()})
    except ValueError as e:
        print(f"baseline_comparison: error: {e}", file=sys.stderr)
        return 2
    print(table)
    print(f"wrote {args.out} and {md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
