"""The learned skill graph of a sweep (Sec. III-B, V-B-2).

Every run is the whole graph: approach and contact (the designed
controllers), then the session's learned fit, align and insertion, with each
node's pre-condition, error condition and transition, and the graph's failure
handling (back to the pre-condition and retry, at most ``retries`` times). All
sessions × runs of every variant run in one jitted program
(:func:`graph_program`); :func:`evaluate_graph` summarises them per variant
(:func:`softpeg_jax.envs.skill_graph.summarise_graph`: the end-to-end success
rate with its Wilson interval, each learned primitive's success from where
the earlier ones left the peg, attempts, time to insertion).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from softpeg_jax.names import LEARNED
from softpeg_jax.envs.learned_graph import make_learned_graph
from softpeg_jax.envs.skill_graph import graph_horizons, summarise_graph
from softpeg_jax.trainer.trained import trained_controller
from softpeg_jax.sweep_config import SweepConfig
from softpeg_jax.sweep.design import per_session, split_cells, sweep_params, tile_cells
from softpeg_jax.sweep.programs import sweep_env


def has_graph(config: SweepConfig) -> bool:
    """Whether the sweep learns every primitive the graph needs."""
    return all(p in config.primitives for p in LEARNED)


def graph_keys(config: SweepConfig, runs: int) -> dict[str, jax.Array]:
    """variant -> (n_sessions, runs, 2) keys: for each master seed in turn, from the
    seed + 20 000 and the variant's index (apart from training's and the
    per-primitive evaluation's keys; the same in every design cell)."""
    def of_seed(seed):
        base = jax.random.PRNGKey(seed + 20_000)
        return {v: jax.random.split(jax.random.fold_in(base, i), (config.n_seeds, runs))
                for i, v in enumerate(config.variants)}

    per_seed = [of_seed(s) for s in config.seeds]
    return tile_cells(config, {v: jnp.concatenate([k[v] for k in per_seed]) for v in config.variants})


def _controllers_factory(config: SweepConfig, variant: str):
    """policies {primitive: TrainedPolicy} -> {primitive: obs (6,) -> (action (2,), u)}."""
    cfgs = {p: config.train_config(p, variant) for p in LEARNED}

    def factory(policies):
        dtype = jnp.zeros(()).dtype
        return {p: trained_controller(c, policies[p], dtype) for p, c in cfgs.items()}

    return factory


@functools.lru_cache(maxsize=8)
def graph_program(config: SweepConfig, retries: int, batched_params: bool | None = None):
    """The jitted ``(policies, env_params, keys) -> ({variant: outcome}, {variant: clip})``.

    ``policies``: {variant: {primitive: TrainedPolicy with a leading session axis}};
    ``keys``: {variant: (S, R, 2)}; ``env_params``: one PegParams set, or with
    ``batched_params`` (default ``config.per_session_params``: a design grid or a
    randomisation) one per session (leaves (S, ...)). The outcome holds, with leading axes (S, R),
    what :func:`summarise_graph` reads (``inserted``, ``attempts``,
    ``stage_attempts``, ``stage_finishes``, ``insert_step``); the clip holds the
    traces (``qpos_trace``, ``node_trace``, ``obs_trace``) of the first run that
    inserted the peg (else of the first run of the first session) and its (session, run).
    """
    env = sweep_env(config)
    horizons = graph_horizons(config.control_hz, [config.horizon(p) for p in LEARNED])
    graphs = {v: make_learned_graph(env, _controllers_factory(config, v), horizons, max_attempts=retries + 1)
              for v in config.variants}

    batched = config.per_session_params if batched_params is None else batched_params
    params_axis = 0 if batched else None

    def program(policies, env_params, keys):
        outcome, clip = {}, {}
        for v, graph in graphs.items():
            runs = jax.vmap(graph, in_axes=(None, None, 0))
            res = jax.vmap(runs, in_axes=(0, params_axis, 0))(policies[v], env_params, keys[v])
            outcome[v] = {"inserted": res.inserted, "attempts": res.attempts,
                          "stage_attempts": res.stage_attempts, "stage_finishes": res.stage_finishes,
                          "insert_step": res.insert_step}
            flat = jnp.argmax(res.inserted.reshape(-1))  # 0 when none inserted
            s, r = jnp.unravel_index(flat, res.inserted.shape)
            clip[v] = {"qpos_trace": res.qpos_trace[s, r], "node_trace": res.node_trace[s, r],
                       "obs_trace": res.obs_trace[s, r], "session": s, "run": r}
        return outcome, clip

    return jax.jit(program), horizons, env.config.dt


def evaluate_graph(config: SweepConfig, policies: dict, runs: int | None = None,
                   retries: int | None = None, progress=print, env_params=None) -> tuple[dict, dict]:
    """Run the learned skill graph ``runs`` times per session of every variant.

    Args:
      config: the sweep (its primitives must include fit, align and insertion).
      policies: {primitive: {variant: TrainedPolicy with a leading axis of n_sessions}}.
      runs: graph runs per session (each from a new reset and noise); default
        ``config.graph_runs``.
      retries: failed attempts that go back to the pre-condition and try again;
        default ``config.graph_retries``.
      progress: called with one line per variant.
      env_params: the model the graph runs (one PegParams set, or one per session:
        leaves (n_sessions, ...)); default the sweep's own
        (:func:`~softpeg_jax.sweep.design.sweep_params`). Transfer evaluation
        (:func:`~softpeg_jax.sweep.transfer.transfer_graphs`) passes others.
    Returns:
      ``(graph, clips)``: graph = {variant: :func:`summarise_graph` dict plus
      ``"retries"``, ``"horizons"`` (approach, contact, fit, align, insertion) and
      ``"control_hz"``; with a design grid also ``"cells"``: the same summary of
      each cell's sessions, in the grid's order}; clips = {variant: traces of
      one run (numpy), see :func:`graph_program`}.
    Raises:
      ValueError: the sweep did not learn every primitive of the graph, or bad counts.
    """
    from softpeg_jax.checks import check_count

    if not has_graph(config):
        raise ValueError(f"the skill graph needs {', '.join(LEARNED)}; the sweep learned "
                         f"{', '.join(config.primitives)}")
    runs = check_count("graph runs", config.graph_runs if runs is None else runs)
    retries = check_count("graph retries", config.graph_retries if retries is None else retries, 0)
    env_params = sweep_params(config) if env_params is None else env_params
    program, horizons, dt = graph_program(config, retries, per_session(env_params))
    pols = {v: {p: policies[p][v] for p in LEARNED} for v in config.variants}
    outcome, clip = jax.device_get(program(pols, env_params, graph_keys(config, runs)))
    graph, clips = {}, {}
    for v in config.variants:
        extra = dict(retries=retries, horizons=list(horizons), control_hz=config.control_hz)
        summary = dict(summarise_graph(_Outcome(**outcome[v]), dt), **extra)
        if config.design:
            summary["cells"] = [dict(summarise_graph(_Outcome(**o), dt), **extra)
                                for o in split_cells(config, outcome[v])]
        graph[v] = summary
        clips[v] = {k: np.asarray(a) for k, a in clip[v].items()}
        ps = summary["primitive_success"]
        progress(f"[graph {v}] inserted {summary['inserted']}/{summary['runs']} "
                 f"({summary['success_rate']:.2f}, 95 % CI {summary['ci95'][0]:.2f}-{summary['ci95'][1]:.2f}); "
                 + ", ".join(f"{p} {'—' if ps[p] is None else f'{ps[p]:.2f}'}" for p in LEARNED)
                 + f"; mean attempts {summary['mean_attempts']:.2f}")
    return graph, clips


class _Outcome:
    """The fields of a GraphResult that :func:`summarise_graph` reads."""

    def __init__(self, **fields):
        self.__dict__.update(fields)
