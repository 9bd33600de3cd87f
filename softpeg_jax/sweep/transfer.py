"""Transfer evaluation: a finished run's learned skill graph under other model
parameters than its sessions trained on (``softpeg graph --run DIR --vary NAME=V1,...``).

A *transfer grid* is a design (:mod:`softpeg_jax.design_grid`): for each of its
cells every session runs the graph (:func:`~softpeg_jax.sweep.graph.evaluate_graph`,
the same keys as the run's own graph) with its own training parameters
(:func:`~softpeg_jax.sweep.design.sweep_params`: its design cell, its randomised
values) but the cell's names set to the cell's values. A cell of the training
values gives the run's own graph.
"""

from __future__ import annotations

from softpeg_jax.design_grid import cell_label, check_design, design_json, grid_cells, set_param
from softpeg_jax.names import LEARNED
from softpeg_jax.sweep.design import sweep_params
from softpeg_jax.sweep.graph import evaluate_graph
from softpeg_jax.sweep_config import SweepConfig


def transfer_params(config: SweepConfig, cell: dict[str, float]):
    """The sweep's per-session parameters (or its one set) with ``cell``'s values set."""
    params = sweep_params(config)
    for name, value in cell.items():
        params = set_param(params, name, value)
    return params


def transfer_graphs(config: SweepConfig, policies: dict, transfer, runs: int | None = None,
                    retries: int | None = None, progress=print) -> dict:
    """The learned skill graph of ``policies`` ({primitive: {variant: TrainedPolicy with a
    leading axis of n_sessions}}) in every cell of the transfer grid ``transfer``
    (``(name, values)`` pairs, checked against the model's bounds and measured limits at
    the run's control rate before anything runs).

    Returns ``{"transfer": design json, "runs", "retries", "cells": [{"params": {name:
    value}, "graph": {variant: summary}}, ...]}`` (summaries as
    :func:`~softpeg_jax.sweep.graph.evaluate_graph`'s, with ``"cells"`` per training
    cell for a run over a design grid)."""
    transfer = check_design(transfer, config.control_hz)
    if not transfer:
        raise ValueError("transfer evaluation needs at least one --vary NAME=V1,V2,...")
    cells = []
    for cell in grid_cells(transfer):
        progress(f"[transfer] {cell_label(cell)}")
        graph, _ = evaluate_graph(config, policies, runs, retries, progress, env_params=transfer_params(config, cell))
        cells.append({"params": cell, "graph": graph})
    first = cells[0]["graph"][config.variants[0]]
    return {"transfer": design_json(transfer), "runs": first["runs"] // config.n_sessions,
            "retries": first["retries"], "cells": cells}


def transfer_markdown(doc: dict) -> str:
    """transfer.md: one row per transfer cell and variant: the graph's success with its
    95 % interval and each learned primitive's success from where the earlier ones left."""
    lines = [f"## Transfer: the learned skill graph under other model parameters "
             f"({doc['runs']} runs per session, {doc['retries']} retries)", "",
             "| parameters | variant | inserted | success (95 % CI) | " + " | ".join(LEARNED) + " |",
             "|---|---|---|---|" + "---|" * len(LEARNED)]
    for cell in doc["cells"]:
        for v, g in cell["graph"].items():
            ps = g["primitive_success"]
            lines.append(f"| {cell_label(cell['params'])} | {v} | {g['inserted']}/{g['runs']} | "
                         f"{g['success_rate']:.2f} ({g['ci95'][0]:.2f}–{g['ci95'][1]:.2f}) | "
                         + " | ".join("—" if ps[p] is None else f"{ps[p]:.2f}" for p in LEARNED) + " |")
    return "\n".join(lines) + "\n"
