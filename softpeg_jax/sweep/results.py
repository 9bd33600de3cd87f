"""The ``results.json`` document of a sweep."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax

from softpeg_jax.design_grid import grid_cells
from softpeg_jax.sweep.design import session_params_json, split_cells
from softpeg_jax.sweep.state import SweepRecord
from softpeg_jax.sweep_config import SweepConfig


def devices_line(trained_on: dict[str, str]) -> str:
    """'NVIDIA H100' or, for a run resumed on other cards, 'fit: H200; align, insertion: H100'."""
    kinds = list(dict.fromkeys(trained_on.values()))
    if len(kinds) <= 1:
        return kinds[0] if kinds else ""
    return "; ".join(", ".join(p for p, k in trained_on.items() if k == kind) + f": {kind}"
                     for kind in kinds)


def assemble_results(config: SweepConfig, metrics, evaluation, timing, trained_on=None, graph=None) -> dict:
    """The ``results.json`` document (learning trials 1..n_learning on the trial axis).

    ``trained_on``: primitive -> device kind(s) its training ran on (a resumed
    run may span several); ``device`` summarises it. ``graph``: the learned
    skill graph's summary per variant (:func:`softpeg_jax.sweep.graph.evaluate_graph`),
    written under ``"graph"`` when given. With a design grid the session axis of
    ``"results"`` holds every cell's sessions (cell after cell), and ``"cells"``
    each cell's part (:func:`design_cells`). With a randomisation, ``"session_params"``
    holds each session's randomised values (:func:`~softpeg_jax.sweep.design.session_params_json`).
    """
    doc = {
        "config": config.to_json(),
        "results": trial_results(config, metrics),
        "evaluation": _pooled(evaluation),
        "timing": timing,
        "device": devices_line(trained_on or {}) or jax.devices()[0].device_kind,
        "trained_on": dict(trained_on or {}),
        "backend": jax.default_backend(),
    }
    if graph is not None:
        doc["graph"] = {v: {k: x for k, x in g.items() if k != "cells"} for v, g in graph.items()}
    if config.design:
        doc["cells"] = design_cells(config, metrics, evaluation, graph)
    if config.randomise:
        doc["session_params"] = session_params_json(config)
    return doc


def _pooled(evaluation: dict) -> dict:
    """The evaluation document over every session (without its per-cell parts)."""
    return {p: {v: {k: x for k, x in ev.items() if k != "cells"} for v, ev in per.items()}
            for p, per in evaluation.items()}


def design_cells(config: SweepConfig, metrics: dict, evaluation: dict, graph: dict | None) -> list[dict]:
    """results.json's ``"cells"``: per cell of the design grid, in its order,
    ``{"params": {name: value}, "results": ..., "evaluation": ..., "graph": ...}``,
    each as the whole document's (:func:`trial_results`; the evaluation of the
    cell's sessions; the learned skill graph's, where it ran), of the cell's sessions."""
    per_cell = split_cells(config, metrics)
    cells = []
    for c, params in enumerate(grid_cells(config.design)):
        entry = {"params": params, "results": trial_results(config, per_cell[c]),
                 "evaluation": {p: {v: ev["cells"][c] for v, ev in per.items()} for p, per in evaluation.items()}}
        if graph is not None:
            entry["graph"] = {v: g["cells"][c] for v, g in graph.items()}
        cells.append(entry)
    return cells


def trial_results(config: SweepConfig, metrics: dict) -> dict:
    """results.json's ``"results"``: per primitive and variant the learning trials'
    (sessions, trials) lists (and the random trials' errors) of the host ``metrics``."""
    r = config.n_random_trials
    res: dict[str, Any] = {}
    for primitive, per_var in metrics.items():
        res[primitive] = {}
        for v, m in per_var.items():
            res[primitive][v] = {
                "error": m["error"][:, r:].tolist(),
                "success": m["success"][:, r:].astype(bool).tolist(),
                "real_return": m["real_return"][:, r:].tolist(),
                "predicted_return": m["predicted_return"][:, r:].tolist(),
                "nan": m["nan"][:, r:].astype(bool).tolist(),
                "random_error": m["error"][:, :r].tolist(),
                "gp_noise_var": m["noise_var"][:, r:].tolist(),
                "gp_signal_var": m["signal_var"][:, r:].tolist(),
            }
    return res


@dataclasses.dataclass(frozen=True)
class SweepResults:
    """A finished sweep: its record, the evaluation, the learned skill graph, the run's layout.

    ``evaluation``: :func:`~softpeg_jax.sweep.evaluate.evaluate_policies`'s
    document; ``graph``: the learned skill graph's summary (None when the sweep
    does not run it); ``peak_device_memory_bytes``: this process's peak on its
    first device (None where the backend reports none); ``parallel``: the
    mesh's layout (None without one). :meth:`to_json` gives ``results.json``.
    """

    config: SweepConfig
    record: SweepRecord
    evaluation: dict
    graph: dict | None = None
    peak_device_memory_bytes: int | None = None
    parallel: dict | None = None

    def to_json(self) -> dict:
        """The ``results.json`` document (:func:`assemble_results`, then the peak memory
        and the parallel layout where known)."""
        doc = assemble_results(self.config, self.record.metrics, self.evaluation, self.record.timing,
                               self.record.trained_on, self.graph)
        if self.peak_device_memory_bytes is not None:
            doc["peak_device_memory_bytes"] = self.peak_device_memory_bytes
        if self.parallel is not None:
            doc["parallel"] = self.parallel
        return doc
