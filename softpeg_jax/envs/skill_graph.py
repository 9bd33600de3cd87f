"""Skill graph approach -> contact -> fit -> align -> insertion as one lax.scan over control steps.

The graph is a small state machine carried through a fixed-length scan over
control steps (``max_attempts * sum(horizons)``), so the env step is compiled
once and the whole graph is jit/vmap-able; there is no Python branching on
traced values. At every control step the current node's controller is chosen
with ``lax.switch`` and the node's wrist mode is applied. Node bookkeeping
(Sec. III-B):

  * every step of a node other than approach: the error condition (operating
    range) aborts the attempt -> back to approach (the pre-condition / retreat),
  * before every step: where the node's done condition holds on the
    noise-free state, the node holds still (zero velocity) for that step
    (:func:`softpeg_jax.envs.primitives.hold_while_done`, the rule the
    training episodes follow), so the next node starts where a trained
    successor's episodes started,
  * when a node has run its horizon: transition (or, for insertion, success)
    -> next node, provided the next node's pre-condition holds; otherwise the
    attempt fails -> back to approach,
  * approach is the initialiser: the error condition never aborts it; it
    runs its horizon (lift, move over the start point, descend) and, like
    every node, hands over to contact only if its transition and contact's
    pre-condition hold, else the attempt fails. Every attempt starts at
    approach. After ``max_attempts`` failed attempts (or insertion success)
    the state is frozen.

The scan over the graph's control steps follows ``env.reset``'s own settling
scan: two top-level scans in all.

Learned graphs (the learned fit, align and insertion behind the designed
approach and contact) are :mod:`softpeg_jax.envs.learned_graph`;
:func:`summarise_graph` turns a batch of :class:`GraphResult` into the rates a
report shows (host side).
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
from flax import struct

import softpeg_jax.envs.primitives as P
from softpeg_jax.checks import check_count
from softpeg_jax.envs.peg_env import EnvState, PegEnv
from softpeg_jax.envs.model import PegParams


@struct.dataclass
class GraphResult:
    """Outcome of :func:`run_skill_graph` (add a leading batch axis under vmap).

    Attributes:
      inserted: () bool, insertion success condition met (peg at the bottom).
      stage_success: (5,) bool, node i reached its transition/success at least
        once (ORDER = approach, contact, fit, align, insertion).
      stage_attempts: (5,) int32, how many times node i was entered.
      stage_finishes: (5,) int32, how many times node i finished successfully:
        its transition (insertion: success) and the next node's pre-condition
        held at the end of its horizon. stage_finishes / stage_attempts is the
        node's success rate from where the earlier nodes left the peg.
      attempts: () int32, number of graph attempts started (1 = first try).
      insert_step: () int32, control steps from the graph's start to the end of
        the step at which insertion succeeded (time to insertion = insert_step
        * env.config.dt); -1 if the peg was not inserted.
      final_obs: (6,) noise-free observation at the end.
      final_state: EnvState at the end.
      obs_trace: (S, 6) noise-free observation after every control step.
      node_trace: (S,) int32 node that ran at each control step (-1 = idle/done).
      action_trace: (S, 2) applied commands.
      qpos_trace: (S, 5) qpos after every control step (for rendering).
    """

    inserted: jax.Array
    stage_success: jax.Array
    stage_attempts: jax.Array
    stage_finishes: jax.Array
    attempts: jax.Array
    insert_step: jax.Array
    final_obs: jax.Array
    final_state: EnvState
    obs_trace: jax.Array
    node_trace: jax.Array
    action_trace: jax.Array
    qpos_trace: jax.Array


def _tree_where(c, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)


#: reference control rate of the specs' horizons and the designed controllers' speeds, Hz
BASE_HZ = 20.0


def graph_horizons(control_hz: float = BASE_HZ, learned: Sequence[int] | None = None) -> tuple[int, ...]:
    """Per-node horizons (approach, contact, fit, align, insertion) in control steps.

    The designed approach and contact move at most a fixed distance per control
    step (:func:`softpeg_jax.envs.scripted.scripted_controllers` scales their
    speeds by ``min(1, control_hz / 20)``), so at or below 20 Hz they keep the
    specs' 20 and 6 steps (1.0 s and 0.3 s at 20 Hz, 4.0 s and 1.2 s at 5 Hz);
    above 20 Hz their speeds stay at 20 Hz's and the steps grow with the rate
    (same durations).

    Args:
      control_hz: control rate, Hz (> 0).
      learned: horizons T of (fit, align, insertion) in control steps; default
        the specs' (15, 10, 10) (the paper's simulation, 20 Hz; the robot's
        5 Hz protocol uses (10, 10, 15)).
    Returns: tuple of 5 positive ints in ``primitives.ORDER``.
    Raises: ValueError for a rate that is not finite and positive, or learned
      horizons that are not 3 positive integers.
    """
    hz = float(control_hz)
    if not (math.isfinite(hz) and hz > 0):
        raise ValueError(f"control_hz must be finite and > 0, got {control_hz!r}")
    scale = max(1.0, hz / BASE_HZ)
    designed = tuple(int(math.ceil(P.PRIMITIVES[n].horizon * scale - 1e-9)) for n in P.ORDER[:2])
    learned = tuple(P.PRIMITIVES[n].horizon for n in P.LEARNED) if learned is None else tuple(learned)
    if len(learned) != len(P.LEARNED):
        raise ValueError(f"learned horizons must be {len(P.LEARNED)} counts {P.LEARNED}, got {learned!r}")
    return designed + tuple(check_count(f"horizon of {n}", t) for n, t in zip(P.LEARNED, learned))


def _check_horizons(horizons) -> tuple[int, ...]:
    if horizons is None:
        return tuple(P.PRIMITIVES[n].horizon for n in P.ORDER)
    horizons = tuple(horizons)
    if len(horizons) != len(P.ORDER):
        raise ValueError(f"horizons must be {len(P.ORDER)} counts, one per node {P.ORDER}, got {horizons!r}")
    return tuple(check_count(f"horizon of {n}", t) for n, t in zip(P.ORDER, horizons))


def _as_action(out):
    """A controller's output as the full action: an array (2,), or the first item of
    a tuple (``trainer.trained.policy_controller`` returns (full action, selected))."""
    return out[0] if isinstance(out, (tuple, list)) else out


class _GraphCarry(NamedTuple):
    """The skill graph's scan carry (one run)."""

    state: Any  # PegState
    node: jax.Array  # () int32 current node, ORDER index
    t_in: jax.Array  # () int32 control steps spent in it
    attempts: jax.Array  # () int32 graph attempts so far (1 = first)
    done: jax.Array  # () bool: inserted, or out of attempts
    inserted: jax.Array  # () bool
    ever: jax.Array  # (n_nodes,) bool: node finished at least once
    entered: jax.Array  # (n_nodes,) int32 entries per node
    finished: jax.Array  # (n_nodes,) int32 finishes per node
    ins_step: jax.Array  # () int32 step insertion finished at, -1 if not


def _node_flags(specs, obs):
    """(n_nodes,) error / finish-ok / precondition flags of every node on obs."""
    err = jnp.stack([P.error(s, obs) for s in specs])
    fin = jnp.stack([P.success(s, obs) if s.name == "insertion" else P.transition(s, obs)
                     for s in specs])
    pre = jnp.stack([P.precondition(s, obs) for s in specs])
    return err, fin, pre


def _advance(c: _GraphCarry, flags, step_i, horizons, max_attempts: int) -> _GraphCarry:
    """The graph's bookkeeping after one control step of node ``c.node``.

    A node finishes at its horizon when its transition (insertion: success)
    holds and the next node's precondition does; it fails on its error
    condition (nodes after approach) or at its horizon otherwise, and the
    graph restarts from approach while attempts are left.
    """
    err, fin, pre = flags
    INS = err.shape[0] - 1
    node, done = c.node, c.done
    t_in = c.t_in + 1
    at_end = t_in >= horizons[node]
    nxt = jnp.minimum(node + 1, INS)
    ok_end = fin[node] & jnp.where(node < INS, pre[nxt], True)
    aborted = (node > 0) & err[node]
    fail = ~done & (aborted | (at_end & ~ok_end))
    finish_node = ~done & at_end & ok_end
    ins_now = finish_node & (node == INS)
    out_of_tries = fail & (c.attempts >= max_attempts)
    new_node = jnp.where(fail, 0, jnp.where(finish_node, nxt, node))
    done_new = done | ins_now | out_of_tries
    moved = ~done_new & (fail | finish_node)
    return c._replace(
        node=new_node,
        t_in=jnp.where(fail | finish_node, 0, t_in),
        attempts=c.attempts + (fail & ~out_of_tries).astype(jnp.int32),
        done=done_new,
        inserted=c.inserted | ins_now,
        ever=c.ever.at[node].set(c.ever[node] | finish_node),
        entered=c.entered.at[new_node].add(moved.astype(jnp.int32)),
        finished=c.finished.at[node].add(finish_node.astype(jnp.int32)),
        ins_step=jnp.where(ins_now, step_i + 1, c.ins_step),
    )


def run_skill_graph(env: PegEnv, params: PegParams, key: jax.Array,
                    controllers: Mapping[str, Callable[[jax.Array], Any]],
                    max_attempts: int = 3, obs_noise: bool = True,
                    horizons: Sequence[int] | None = None) -> GraphResult:
    """Run the skill graph from ``env.reset(key, params)`` (Sec. III-B, V).

    Args:
      env, params: environment and (unbatched) parameters.
      key: PRNG key (reset randomisation and observation noise).
      controllers: name -> traceable ``obs (6,) -> action (2,)`` [ydot_d, zdot_d]
        m/s, or -> a tuple whose first item is that action, for every node in
        ``primitives.ORDER`` (e.g. :data:`softpeg_jax.envs.scripted.SCRIPTED`,
        or learned policies from ``trainer.trained.policy_controller``). A
        controller may close over traced values (policy parameters).
      max_attempts: static bound on graph attempts (retries = max_attempts - 1).
      obs_noise: controllers see noisy observations (params.obs_noise) if True;
        the conditions always see the noise-free state.
      horizons: static per-node horizons in control steps, ``ORDER`` order
        (see :func:`graph_horizons`); default the specs' (20, 6, 15, 10, 10).

    Returns: :class:`GraphResult`; traces have ``max_attempts * sum(horizons)`` steps.
    Raises: ValueError for missing controllers, a bad ``max_attempts`` or bad horizons.
    """
    missing = [n for n in P.ORDER if n not in controllers]
    if missing:
        raise ValueError(f"controllers missing for primitives {missing}")
    max_attempts = check_count("max_attempts", max_attempts)
    hor = _check_horizons(horizons)
    specs = [P.PRIMITIVES[n] for n in P.ORDER]
    n_nodes = len(specs)
    horizons_arr = jnp.asarray(hor, jnp.int32)
    modes = jnp.asarray([s.mode for s in specs], jnp.int32)
    total = max_attempts * int(sum(hor))
    k_reset, k_noise = jax.random.split(key)
    ctrl_fns = [(lambda f: (lambda o: jnp.asarray(_as_action(f(o)), o.dtype)))(controllers[n]) for n in P.ORDER]

    def body(c: _GraphCarry, xs):
        k, step_i = xs
        obs_clean = env.observe(c.state, params)
        obs = env.observe(c.state, params, k) if obs_noise else obs_clean
        node_done = jnp.stack([P.done(s, obs_clean) for s in specs])[c.node]
        _, action = P.hold_while_done(node_done, jax.lax.switch(c.node, ctrl_fns, obs))
        st_run = env.step(env.set_mode(c.state, modes[c.node]), action, params)
        st = _tree_where(c.done, c.state, st_run)
        obs_new = env.observe(st, params)
        trace_node = jnp.where(c.done, -1, c.node)
        out = (obs_new, trace_node, jnp.where(c.done, 0.0, action), st.data.qpos)
        c = _advance(c._replace(state=st), _node_flags(specs, obs_new), step_i, horizons_arr, max_attempts)
        return c, out

    zi = jnp.zeros((), jnp.int32)
    carry0 = _GraphCarry(env.reset(k_reset, params), zi, zi, jnp.ones((), jnp.int32),
                         jnp.zeros((), bool), jnp.zeros((), bool), jnp.zeros(n_nodes, bool),
                         jnp.zeros(n_nodes, jnp.int32).at[0].set(1), jnp.zeros(n_nodes, jnp.int32),
                         jnp.full((), -1, jnp.int32))
    keys = jax.random.split(k_noise, total)
    c, (obs_tr, node_tr, act_tr, q_tr) = jax.lax.scan(body, carry0, (keys, jnp.arange(total, dtype=jnp.int32)))
    return GraphResult(inserted=c.inserted, stage_success=c.ever, stage_attempts=c.entered,
                       stage_finishes=c.finished, attempts=c.attempts, insert_step=c.ins_step,
                       final_obs=env.observe(c.state, params), final_state=c.state,
                       obs_trace=obs_tr, node_trace=node_tr, action_trace=act_tr,
                       qpos_trace=q_tr)


def summarise_graph(results: GraphResult, dt: float, z: float = 1.96) -> dict:
    """Host-side statistics of a batch of skill-graph runs (Sec. V-B-2's success rates).

    Args:
      results: :class:`GraphResult` with any leading batch shape (e.g. sessions x
        runs); only ``inserted``, ``attempts``, ``stage_attempts``,
        ``stage_finishes`` and ``insert_step`` are read.
      dt: control period, s (``env.config.dt``).
      z: normal quantile of the Wilson interval (1.96: 95 %).

    Returns: dict with
      ``success_rate`` (inserted runs / runs), ``ci95`` [lo, hi] (Wilson),
      ``runs``, ``inserted`` (count), ``mean_attempts``,
      ``primitive_success`` {fit, align, insertion: finishes / entries, None
      if never entered} (each learned node's success from where the earlier
      nodes left the peg, retries included), ``primitive_counts`` {name:
      [finishes, entries]} for every node, ``primitive_ci95`` {learned name:
      [lo, hi]}, ``time_to_insertion_s`` (mean over inserted runs, None if
      none), ``time_to_insertion_median_s``, and ``success_per_session``
      (rates over the last axis) when the batch has two or more axes.
    Raises: ValueError for an empty batch or a dt that is not finite and > 0.
    """
    import numpy as np

    from softpeg_jax.stats import wilson_interval

    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite period > 0 (s), got {dt!r}")
    ins = np.asarray(results.inserted, bool)
    n = int(ins.size)
    if n == 0:
        raise ValueError("summarise_graph: no runs")
    k = int(ins.sum())
    entries = np.asarray(results.stage_attempts).reshape(n, -1).sum(0)
    finishes = np.asarray(results.stage_finishes).reshape(n, -1).sum(0)
    steps = np.asarray(results.insert_step).reshape(-1)[ins.reshape(-1)]
    lo, hi = wilson_interval(k, n, z)
    out = {
        "success_rate": k / n,
        "ci95": [lo, hi],
        "runs": n,
        "inserted": k,
        "mean_attempts": float(np.mean(np.asarray(results.attempts))),
        "primitive_success": {p: (float(finishes[i] / entries[i]) if entries[i] else None)
                              for i, p in enumerate(P.ORDER) if p in P.LEARNED},
        "primitive_ci95": {p: list(wilson_interval(int(finishes[i]), int(entries[i]), z))
                           for i, p in enumerate(P.ORDER) if p in P.LEARNED},
        "primitive_counts": {p: [int(finishes[i]), int(entries[i])] for i, p in enumerate(P.ORDER)},
        "time_to_insertion_s": float(np.mean(steps) * dt) if steps.size else None,
        "time_to_insertion_median_s": float(np.median(steps) * dt) if steps.size else None,
    }
    if ins.ndim >= 2:
        out["success_per_session"] = ins.reshape(-1, ins.shape[-1]).mean(-1).tolist()
    return out
