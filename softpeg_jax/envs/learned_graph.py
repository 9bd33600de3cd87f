"""The skill graph with learned fit, align and insertion, as a pure function of the policies.

:func:`make_learned_graph` closes over the static parts (env, horizons,
retries, how a policy pytree becomes controllers, the designed approach and
contact) and returns a pure ``graph(policies, params, key)`` in which the
policies are traced arguments, so one ``jax.jit(jax.vmap(...))`` runs every
session's policies over many runs (:func:`run_learned_graph`); see
:func:`softpeg_jax.envs.skill_graph.summarise_graph` for the rates.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp

import softpeg_jax.envs.primitives as P
from softpeg_jax.checks import check_count
from softpeg_jax.envs.model import PegParams
from softpeg_jax.envs.peg_env import PegEnv
from softpeg_jax.envs.scripted import scripted_controllers
from softpeg_jax.envs.skill_graph import GraphResult, _check_horizons, graph_horizons, run_skill_graph


def make_learned_graph(env: PegEnv,
                       controllers_factory: Callable[[Any], Mapping[str, Callable[[jax.Array], Any]]],
                       horizons: Sequence[int] | None = None, max_attempts: int = 3,
                       obs_noise: bool = True,
                       designed: Mapping[str, Callable[[jax.Array], Any]] | None = None):
    """The skill graph with learned fit / align / insertion as a pure function of the policies.

    Args:
      env: the environment (its ``config.dt`` sets the designed controllers' speeds).
      controllers_factory: ``policies -> {"fit": c, "align": c, "insertion": c}``
        with traceable controllers ``obs (6,) -> action (2,)`` or ``-> (action, ...)``,
        built from a policy pytree (e.g. one ``trainer.trained.TrainedPolicy`` per
        primitive through ``policy_controller``). Called inside the trace: the
        policies are traced arguments, never baked into the program. It may
        also return "approach"/"contact" to replace the designed ones.
      horizons: static per-node horizons (see :func:`graph_horizons`); default
        ``graph_horizons(1 / env.config.dt)``.
      max_attempts: static bound on graph attempts (retries = max_attempts - 1).
      obs_noise: controllers see params.obs_noise noise.
      designed: controllers of approach and contact; default
        ``scripted.scripted_controllers(env.config.dt, horizons)``.

    Returns: ``graph(policies, params, key) -> GraphResult`` (unbatched; pure,
    jit- and vmap-able over every argument).
    Raises: ValueError for bad horizons or max_attempts (at once); the factory's
      missing controllers at the first trace.
    """
    hor = _check_horizons(graph_horizons(1.0 / env.config.dt) if horizons is None else horizons)
    max_attempts = check_count("max_attempts", max_attempts)
    if designed is None:
        designed = scripted_controllers(env.config.dt, hor)
    designed = {n: designed[n] for n in P.ORDER[:2]}

    def graph(policies, params: PegParams, key: jax.Array) -> GraphResult:
        ctrls = dict(designed)
        ctrls.update(controllers_factory(policies))
        return run_skill_graph(env, params, key, ctrls, max_attempts=max_attempts,
                               obs_noise=obs_noise, horizons=hor)

    graph.horizons = hor
    graph.max_attempts = max_attempts
    graph.dt = env.config.dt
    return graph


@functools.lru_cache(maxsize=16)
def _batched(graph):
    runs = jax.vmap(graph, in_axes=(None, None, 0))  # runs of one session's policies
    return jax.jit(jax.vmap(runs, in_axes=(0, None, 0)))  # sessions


def run_learned_graph(graph, policies, params: PegParams, keys: jax.Array) -> GraphResult:
    """All sessions x runs of a learned graph in one jitted call.

    Args:
      graph: from :func:`make_learned_graph` (its compiled program is cached per
        graph and argument shapes).
      policies: pytree whose leaves have a leading session axis (S, ...).
      params: one PegParams set, shared by every run.
      keys: (S, R, 2) PRNG keys, one per run.
    Returns: :class:`GraphResult` with leading axes (S, R).
    Raises: ValueError if keys are not (S, R, 2) with S the policies' session count.
    """
    keys = jnp.asarray(keys)
    leaves = jax.tree_util.tree_leaves(policies)
    if keys.ndim != 3 or keys.shape[-1] != 2:
        raise ValueError(f"keys must have shape (sessions, runs, 2), got {keys.shape}")
    if leaves and any(jnp.shape(x)[:1] != keys.shape[:1] for x in leaves):
        raise ValueError(f"every policy leaf needs a leading session axis of {keys.shape[0]} "
                         f"(the keys' first axis), got {[jnp.shape(x) for x in leaves]}")
    return _batched(graph)(policies, params, keys)
