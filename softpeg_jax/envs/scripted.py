"""Scripted reference controllers (hand-written velocity commands, no learning).

All controllers are traceable ``obs (6,) -> action (2,) [ydot_d, zdot_d]`` (m/s).
``run_scripted`` runs the whole skill graph with them over randomised resets
(hole position jitter) in ONE vmapped, jitted call.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

import softpeg_jax.envs.primitives as P
from softpeg_jax.envs.model import PegConfig, default_params, params_batch_shape, validate_params
from softpeg_jax.envs.peg_env import make_peg_env
from softpeg_jax.envs.skill_graph import graph_horizons, run_skill_graph
from softpeg_jax.checks import check_count

SPEED = 0.03  # m/s, scripted cruise speed at 20 Hz (1.5 mm per control step)
BASE_DT = 0.05  # s, the control period the gains and speeds below are written for (20 Hz)


def scripted_controllers(dt: float = BASE_DT, horizons=None) -> dict:
    """The designed / scripted controllers for control period ``dt`` (s).

    At 20 Hz (dt = 0.05 s) they are the controllers documented below. For a
    longer period every speed and gain is multiplied by ``r = min(1, 0.05 / dt)``
    so that a control step moves the arm as far as at 20 Hz (1.5 mm at cruise
    speed) and the P-loops keep their per-step gains (10 /s * 0.05 s = 0.5):
    the discrete-time behaviour, and so the number of control steps each
    primitive needs, is the same at any rate up to 20 Hz; above 20 Hz the
    speeds stay at 20 Hz's and the horizons grow (``skill_graph.graph_horizons``).
    Contact descends 6 mm over its horizon (``horizons[1]`` control steps,
    default the spec's 6) whatever the rate.

    Args:
      dt: control period, s (> 0), e.g. ``env.config.dt``.
      horizons: per-node horizons (ORDER), only contact's is read; default the specs'.
    Returns: dict name -> traceable ``obs (6,) -> action (2,)`` for every node of ORDER.
    Raises: ValueError for a dt that is not finite and > 0.
    """
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite control period > 0 (s), got {dt!r}")
    dt = float(dt)
    r = 1.0 if dt <= BASE_DT * (1 + 1e-9) else BASE_DT / dt
    speed = SPEED * r
    t_contact = P.CONTACT.horizon if horizons is None else int(tuple(horizons)[1])
    if t_contact < 1:
        raise ValueError(f"contact's horizon must be >= 1 control step, got {t_contact}")
    # 6 mm over the horizon: 20 mm/s for 6 steps at 20 Hz
    t_ref, t_now = P.CONTACT.horizon * BASE_DT, t_contact * dt
    contact_speed = 0.02 if abs(t_now - t_ref) < 1e-9 else 0.02 * t_ref / t_now

    def approach_controller(obs):
        """Pre-designed position controller to APPROACH.target (rigid wrist).

        Lifts straight up first while the tip is below the approach height and not
        above the start point (retreat out of the hole on a retry), then P-control
        (gain 10 /s) in y and z, clipped to SPEED."""
        tgt = jnp.asarray(P.APPROACH.target[:2], obs.dtype)
        err = tgt - obs[:2]
        v = jnp.clip(10.0 * r * err, -speed, speed)
        low = (obs[1] < tgt[1] - 0.001) & (jnp.abs(err[0]) > 0.001)
        vy = jnp.where(low, 0.0, v[0])
        vz = jnp.where(low, speed, v[1])
        return jnp.stack([vy, vz])

    def contact_controller(obs):
        """Soft wrist, descend at 20 mm/s: over CONTACT.horizon (0.3 s) the arm goes
        6 mm down from 4 mm above the surface, i.e. 2 mm past the touching point; the
        servo's lag leaves about 1.7 mm of spring pre-load (≈ 1.7 N)."""
        return jnp.stack([0.0 * obs[0], jnp.full_like(obs[0], -contact_speed)])

    def fit_controller(obs):
        """Slide +y at SPEED with zdot_d = 0 (the spring keeps the peg pressed down)
        until the tip has dropped > 0.8 mm below the surface (the peg fits)."""
        vy = jnp.where((obs[1] > -0.0008) & (obs[0] < 0.003), speed, 0.0)
        return jnp.stack([vy, 0.0 * vy])

    def align_controller(obs):
        """Move y proportional to the tilt (0.2 m/s/rad): the arm moves back over the
        pinned tip and the rotational spring rights the peg about its edge."""
        vy = jnp.clip(0.2 * r * obs[2], -speed, speed)
        return jnp.stack([vy, 0.0 * vy])

    def insertion_controller(obs):
        """Push down at SPEED, centre y with gain 2 /s (|ydot| <= 5 mm/s)."""
        vy = jnp.clip(-2.0 * r * obs[0], -0.005 * r, 0.005 * r)
        return jnp.stack([vy, jnp.full_like(vy, -speed)])

    return {"approach": approach_controller, "contact": contact_controller, "fit": fit_controller,
            "align": align_controller, "insertion": insertion_controller}


SCRIPTED = scripted_controllers(BASE_DT)
approach_controller = SCRIPTED["approach"]
contact_controller = SCRIPTED["contact"]
fit_controller = SCRIPTED["fit"]
align_controller = SCRIPTED["align"]
insertion_controller = SCRIPTED["insertion"]


def jittered_params(key, n: int, jitter_m: float, config: PegConfig | None = None):
    """n default params with hole_y ~ U(-jitter_m, jitter_m) (m)."""
    if not (np.isfinite(jitter_m) and jitter_m >= 0):
        raise ValueError(f"jitter_m must be a finite distance >= 0 (m), got {jitter_m}")
    n = check_count("n", n)
    p = default_params(config)
    hy = jax.random.uniform(key, (n,), p.hole_y.dtype, -jitter_m, jitter_m)
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), p).replace(hole_y=hy)


@functools.lru_cache(maxsize=8)
def make_run_scripted(config: PegConfig | None = None, max_attempts: int = 3, horizons=None):
    """Jitted ``(params_batch, keys (n, 2)) -> GraphResult`` (batched; cached per
    (config, max_attempts, horizons), so repeated calls with the same batch size
    reuse the compiled program). ``horizons``: per-node tuple (ORDER), default
    ``graph_horizons(config.control_hz)`` (the specs' at 20 Hz)."""
    env = make_peg_env(config)
    hor = graph_horizons(env.config.control_hz) if horizons is None else tuple(horizons)
    ctrls = scripted_controllers(env.config.dt, hor)

    def one(params, key):
        return run_skill_graph(env, params, key, ctrls, max_attempts=max_attempts, horizons=hor)

    return jax.jit(jax.vmap(one))


def run_scripted(key, n_episodes: int, jitter_m: float = 0.003, config: PegConfig | None = None,
                 max_attempts: int = 3, return_result: bool = False, params=None, horizons=None):
    """Scripted skill graph on ``n_episodes`` randomised resets in one vmapped jit call.

    ``config`` sets the control rate (the controllers follow it, see
    :func:`scripted_controllers`); ``horizons`` the per-node horizons (default
    :func:`~softpeg_jax.envs.skill_graph.graph_horizons` of the rate).
    Returns a bool array (n_episodes,): peg inserted to the bottom (insertion
    success condition). With ``return_result`` also the batched GraphResult.
    """
    n_episodes = check_count("n_episodes", n_episodes)
    max_attempts = check_count("max_attempts", max_attempts)
    k_p, k_e = jax.random.split(key)
    if params is None:
        params = jittered_params(k_p, n_episodes, jitter_m, config)
    else:
        validate_params(params)
        batch = params_batch_shape(params)
        if batch != (n_episodes,):
            raise ValueError(f"params must be a batch of n_episodes = {n_episodes} parameter sets, "
                             f"got batch shape {batch}")
    hor = None if horizons is None else tuple(int(h) for h in horizons)
    res = make_run_scripted(config, max_attempts, hor)(params, jax.random.split(k_e, n_episodes))
    return (res.inserted, res) if return_result else res.inserted


def run_sequential(env, params, key, controllers=None):
    """Run approach -> contact -> fit -> align -> insertion back to back with
    ``env.run_primitive`` (the paper's sequential protocol: each learned
    primitive starts where the previous one ended). No conditions, no retries.

    Returns dict name -> (start_state, obs (T+1, 6), actions (T, 2)) and the
    final state. Traceable; vmap over (params, key).
    """
    controllers = SCRIPTED if controllers is None else controllers
    state = env.reset(key, params)
    out = {}
    for name in P.ORDER:
        start = state
        state, obs, act = env.run_primitive(state, params, name, controllers[name])
        out[name] = (start, obs, act)
    return out, state


def placement(env, state, params):
    """(tip_y, tip_z, wrist_dy, wrist_dz, alpha) (5,) of a state, the
    coordinates of ``PrimitiveSpec.place_mean``."""
    o = env.tip_state(state, params)
    return jnp.concatenate([o[:2], state.data.qpos[2:5]])
