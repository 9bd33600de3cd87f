"""``softpeg graph --run DIR``: the learned skill graph of a run folder's policies.

Writes graph.json (``{"config", "graph": {variant: summary}}``), graph.md,
graph.png and graph.gif into the run folder (all or nothing) and prints the
table. Light to import: the work's imports are in :func:`run`.
"""

from __future__ import annotations

import argparse
import os
import sys

def add_parser(sub: argparse._SubParsersAction) -> None:
    from softpeg_jax.cli import DefaultsHelpFormatter, nonnegative_int, positive_int

    p = sub.add_parser("graph", help="run the learned skill graph of a run folder's policies",
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("--run", required=True, metavar="DIR", help="a run folder of softpeg sweep")
    p.add_argument("--runs", type=positive_int,
                   help="graph runs per session (default: the run's graph_runs, else 10)")
    p.add_argument("--retries", type=nonnegative_int,
                   help="failed attempts retried from the pre-condition (default: the run's graph_retries)")
    p.add_argument("--no-clip", action="store_true", help="do not render graph.gif")


def run(args: argparse.Namespace) -> int:
    """``softpeg graph``: writes graph.json, graph.md, graph.png (and graph.gif) into the run folder."""
    import jax

    from softpeg_jax.checkpoint import CheckpointError, RunFolder, json_text
    from softpeg_jax.fileio import atomic_write_files
    from softpeg_jax.sweep.graph import evaluate_graph, has_graph
    from softpeg_jax.names import LEARNED
    from softpeg_jax.sweep.report import clip_gif, graph_png, graph_section
    from softpeg_jax.sweep.state import policies_from_tree
    from softpeg_jax.sweep_config import read_sweep_config

    try:
        run_folder = RunFolder(args.run)
        config = read_sweep_config(run_folder)
        jax.config.update("jax_enable_x64", config.float64)
        if not has_graph(config):
            raise ValueError(f"run {args.run} did not learn every primitive of the graph "
                             f"({', '.join(LEARNED)}); it learned {', '.join(config.primitives)}")
        try:
            state = run_folder.restore_latest()
        finally:
            run_folder.close()
        if state is None:
            raise CheckpointError(f"run folder {args.run} has no checkpoint yet")
        missing = [p for p in LEARNED if p not in state["policies"]]
        if missing:
            raise ValueError(f"run {args.run} has not finished {', '.join(missing)} yet")
        policies = policies_from_tree(state["policies"], config)
        runs = args.runs or config.graph_runs or 10
        graph, clips = evaluate_graph(config, policies, runs, args.retries)
        doc = {"config": config.to_json(), "graph": graph}
        files = {os.path.join(run_folder.path, "graph.png"): graph_png(graph),
                 os.path.join(run_folder.path, "graph.md"): graph_section(doc).encode(),
                 os.path.join(run_folder.path, "graph.json"): json_text(doc).encode()}
        if not args.no_clip:
            v = config.variants[0]
            files[os.path.join(run_folder.path, "graph.gif")] = clip_gif(config, clips[v], v)
        atomic_write_files(files)
    except (ValueError, CheckpointError, OSError) as e:
        print(f"softpeg graph: error: {e}", file=sys.stderr)
        return 2
    print(graph_section(doc))
    print(f"wrote {args.run}/graph.json, graph.md, graph.png" + ("" if args.no_clip else ", graph.gif"))
    return 0
