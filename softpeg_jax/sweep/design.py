"""A sweep over a design grid (:attr:`SweepConfig.design`): per-session model parameters
and the results of each cell.

The cells are folded into the session axis: a sweep of C cells with S
sessions per cell trains ``C * S`` sessions of every variant together, session
``c * S + j`` running cell ``c``'s model with the session keys of session
``j`` of a sweep without a grid (so every cell sees the same random starts,
noise and initial policies, and cell ``c`` of a grid equals a sweep of that
cell alone). The programs take one :class:`~softpeg_jax.envs.model.PegParams`
per session (leaves (C * S, ...), sharded like the sessions) where a plain
sweep replicates one set (:func:`sweep_params`, :func:`place_params`).

A domain randomisation (:attr:`SweepConfig.randomise`) gives every session its
own draw of the randomised names (:func:`session_values`) on top of its cell's
parameters.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from softpeg_jax.design_grid import DESIGN_PARAMS, cell_params, grid_cells, set_param
from softpeg_jax.envs.model import default_params, params_batch_shape
from softpeg_jax.sweep_config import SweepConfig


def sweep_params(config: SweepConfig):
    """The model parameters of the sweep's sessions: one PegParams set (default
    parameters) without a grid or a randomisation; with either, leaves with a leading
    axis of ``config.n_sessions`` (cell ``c``'s set on rows ``c * S .. (c + 1) * S - 1``,
    S = ``config.sessions_per_cell``, each row with its session's randomised values)."""
    base = default_params()
    if not config.per_session_params:
        return base
    cells = [cell_params(base, cell) for cell in grid_cells(config.design)]
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *cells)  # (C, ...)
    params = jax.tree_util.tree_map(lambda a: jnp.repeat(a, config.sessions_per_cell, axis=0), stacked)
    for name, values in session_values(config).items():
        params = set_param(params, name, values)
    return params


def session_values(config: SweepConfig) -> dict[str, np.ndarray]:
    """``{name: (n_sessions,) values}`` of the randomised names (SI units; empty without
    a randomisation). Session ``j`` of master seed ``s`` draws a name uniformly from its
    [low, high] with the key ``fold_in(fold_in(PRNGKey(s + 30_000), j), i)``, ``i`` the
    name's index in :data:`~softpeg_jax.design_grid.DESIGN_PARAMS`: the same values in
    every variant and design cell, whatever the other seeds and names."""
    if not config.randomise:
        return {}
    dtype = default_params().clearance.dtype
    out = {}
    for name, (low, high) in config.randomise:
        def draws(seed, i=list(DESIGN_PARAMS).index(name), low=low, high=high):
            keys = jax.vmap(lambda j: jax.random.fold_in(jax.random.PRNGKey(seed + 30_000), j))(
                jnp.arange(config.n_seeds))
            return jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, i), (), dtype, low, high))(keys)

        per_cell = np.concatenate([np.asarray(draws(s)) for s in config.seeds])
        out[name] = np.clip(np.tile(per_cell, config.n_cells), low, high)
    return out


def session_params_json(config: SweepConfig) -> dict[str, list[float]]:
    """results.json's and config.json's ``session_params``: ``{name: [value per session]}``."""
    return {name: [float(v) for v in values] for name, values in session_values(config).items()}


def config_record(config: SweepConfig) -> dict:
    """config.json of a run: :meth:`SweepConfig.to_json`, with a randomisation also its
    draws (``"session_params"``, a record: :meth:`SweepConfig.from_json` drops it)."""
    doc = config.to_json()
    if config.randomise:
        doc["session_params"] = session_params_json(config)
    return doc


def per_session(env_params) -> bool:
    """Whether ``env_params`` holds one parameter set per session (batched leaves)."""
    return params_batch_shape(env_params) != ()


def place_params(layout, env_params):
    """``env_params`` on the devices of ``layout``: replicated (one set) or, per session,
    sharded like the sessions (:meth:`~softpeg_jax.distributed.SessionLayout.put`)."""
    return layout.put(env_params) if per_session(env_params) else layout.replicate(env_params)


def tile_cells(config: SweepConfig, keys: dict[str, Any]) -> dict[str, Any]:
    """Per-cell keys ``{variant: (sessions_per_cell, ...)}`` repeated for every cell ->
    ``(n_sessions, ...)`` (unchanged without a grid)."""
    if config.n_cells == 1:
        return keys
    return {v: jnp.concatenate([k] * config.n_cells) for v, k in keys.items()}


def cell_rows(config: SweepConfig, cell: int) -> slice:
    """The session rows of cell index ``cell``."""
    s = config.sessions_per_cell
    return slice(cell * s, (cell + 1) * s)


def cell_config(config: SweepConfig, cell: int) -> SweepConfig:
    """The config of a sweep of cell index ``cell`` alone (a grid of one cell)."""
    import dataclasses

    values = grid_cells(config.design)[cell]
    return dataclasses.replace(config, design=tuple((n, (v,)) for n, v in values.items()))


def split_cells(config: SweepConfig, tree) -> list:
    """``tree`` (nested dicts, tuples and lists of arrays with a leading session axis of
    ``n_sessions``) per cell, the dicts' keys in their order."""
    def rows(node, sl):
        if isinstance(node, dict):
            return {k: rows(x, sl) for k, x in node.items()}
        if isinstance(node, (tuple, list)):
            return type(node)(rows(x, sl) for x in node)
        return np.asarray(node)[sl]

    return [rows(tree, cell_rows(config, c)) for c in range(config.n_cells)]
