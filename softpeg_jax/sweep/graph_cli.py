"""``softpeg graph --run DIR``: the learned skill graph of a run folder's policies.

Writes graph.json (``{"config", "graph": {variant: summary}}``), graph.md,
graph.png and graph.gif into the run folder (all or nothing) and prints the
table. With ``--vary NAME=V1,V2,...`` (transfer evaluation,
:mod:`softpeg_jax.sweep.transfer`) it runs the graph in every cell of that grid
instead and writes transfer.json and transfer.md. Light to import: the work's
imports are in :func:`run`.
"""

from __future__ import annotations

import argparse
import os
import sys

def add_parser(sub: argparse._SubParsersAction) -> None:
    from softpeg_jax.cli import DefaultsHelpFormatter, nonnegative_int, positive_int
    from softpeg_jax.sweep.cli import vary_arg

    p = sub.add_parser("graph", help="run the learned skill graph of a run folder's policies",
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("--run", required=True, metavar="DIR", help="a run folder of softpeg sweep")
    p.add_argument("--runs", type=positive_int,
                   help="graph runs per session (default: the run's graph_runs, else 10)")
    p.add_argument("--retries", type=nonnegative_int,
                   help="failed attempts retried from the pre-condition (default: the run's graph_retries)")
    p.add_argument("--no-clip", action="store_true", help="do not render graph.gif")
    p.add_argument("--vary", action="append", type=vary_arg, metavar="NAME=V1,V2,...",
                   help="transfer evaluation: run the graph with these model parameters instead of the "
                        "trained-on ones, every cell of the grid of the --vary lists (names as softpeg "
                        "sweep --vary); writes transfer.json and transfer.md (not graph.*)")


def run(args: argparse.Namespace) -> int:
    """``softpeg graph``: writes graph.json, graph.md, graph.png (and graph.gif) into the run folder."""
    import jax

    from softpeg_jax.checkpoint import CheckpointError, RunFolder, json_text
    from softpeg_jax.design_grid import check_design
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
        transfer = check_design(args.vary or (), config.control_hz)  # refused before anything runs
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
        if transfer:
            return _transfer(args, run_folder, config, policies, transfer, runs)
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


def _transfer(args: argparse.Namespace, run_folder, config, policies, transfer, runs: int) -> int:
    """``softpeg graph --vary``: the graph in every cell of the checked transfer grid;
    writes transfer.json and transfer.md (all or nothing)."""
    from softpeg_jax.checkpoint import json_text
    from softpeg_jax.fileio import atomic_write_files
    from softpeg_jax.sweep.transfer import transfer_graphs, transfer_markdown

    doc = dict(transfer_graphs(config, policies, transfer, runs, args.retries), config=config.to_json())
    text = transfer_markdown(doc)
    atomic_write_files({os.path.join(run_folder.path, "transfer.json"): json_text(doc).encode(),
                        os.path.join(run_folder.path, "transfer.md"): text.encode()})
    print(text)
    print(f"wrote {args.run}/transfer.json, transfer.md")
    return 0
