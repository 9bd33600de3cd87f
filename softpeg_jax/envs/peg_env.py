"""Pure, jit/vmap-able compliant-wrist peg-in-hole environment on MJX.

Observation (6,) ``[y, z, alpha, ydot, zdot, alphadot]`` of the **peg tip centre**
(centre of the peg's bottom face): ``y`` relative to the hole axis, ``z``
relative to the surface top (z = -hole_depth at the hole bottom), ``alpha`` the
peg rotation about world +x (rad; alpha < 0 means the tip trails behind the
wrist when moving +y). Action (2,) ``[ydot_d, zdot_d]`` arm velocity command, m/s.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

import softpeg_jax.envs.model as pm
from softpeg_jax.envs.model import PegConfig, PegParams
from softpeg_jax.checks import check_count, check_finite


@struct.dataclass
class EnvState:
    """Environment state pytree.

    Attributes:
      data: mjx.Data (qpos (5,): arm_y, arm_z, wrist_y, wrist_z, wrist_a).
      mode: () int32, 0 rigid wrist, 1 soft wrist.
      arm_target: (2,) integrated arm position target (y, z), m.
      step: () int32 control steps since reset.
    """

    data: mjx.Data
    mode: jax.Array
    arm_target: jax.Array
    step: jax.Array


def _dtype():
    return jnp.result_type(float)


class PegEnv:
    """Static environment object; all methods are pure functions of their arguments."""

    def __init__(self, config: PegConfig):
        self.config = config
        self.mj_model = pm.build_mj_model(config)
        self._mjx_models = {}

    # ----------------------------------------------------------------- model
    def base_model(self) -> mjx.Model:
        """mjx.Model in the current default float dtype (cached per dtype)."""
        dt = np.dtype(_dtype())
        if dt not in self._mjx_models:
            with jax.ensure_compile_time_eval():  # concrete even if first used under a trace
                m = self._put(dt)
            self._mjx_models[dt] = m
        return self._mjx_models[dt]

    def _put(self, dt):
        if True:
            m = mjx.put_model(self.mj_model)
            if dt != np.float32:
                m = jax.tree_util.tree_map(
                    lambda x: x.astype(dt) if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating) else x, m)
            return m

    def model(self, params: PegParams, mode) -> mjx.Model:
        """mjx.Model for ``params`` and wrist ``mode`` (pure)."""
        return pm.apply_params(self.config, self.base_model(), params, jnp.asarray(mode))

    # ----------------------------------------------------------------- physics
    def _physics(self, state: EnvState, action: jax.Array, params: PegParams, n: int) -> EnvState:
        c = self.config
        m = self.model(params, state.mode)
        h = c.timestep

        def sub(carry, _):
            d, tgt = carry
            q = d.qpos[:2]
            qd = d.qvel[:2]
            tgt = jnp.clip(tgt + action * h, q - c.arm_windup, q + c.arm_windup)
            u = c.arm_kp * (tgt - q) + c.arm_kd * (action - qd)
            u = jnp.clip(u, -c.arm_force_limit, c.arm_force_limit)
            d = mjx.step(m, d.replace(ctrl=u.astype(d.ctrl.dtype)))
            return (d, tgt), None

        (d, tgt), _ = jax.lax.scan(sub, (state.data, state.arm_target), None, length=n)
        return state.replace(data=d, arm_target=tgt)

    def step(self, state: EnvState, action: jax.Array, params: PegParams) -> EnvState:
        """One control period (``config.substeps`` physics steps).

        Args: state; action (2,) [ydot_d, zdot_d] m/s (clipped to
        +-config.action_limit); params. Returns the next EnvState.
        """
        action = jnp.asarray(action)
        if action.shape != (2,):
            raise ValueError(f"action must have shape (2,) [ydot_d, zdot_d], got {action.shape}")
        check_finite("action", action)  # concrete actions only: inside jit a NaN command gives a NaN state
        lim = self.config.action_limit
        action = jnp.clip(action.astype(state.arm_target.dtype), -lim, lim)
        state = self._physics(state, action, params, self.config.substeps)
        return state.replace(step=state.step + 1)

    def set_mode(self, state: EnvState, mode) -> EnvState:
        """Switch the wrist to rigid (0) or soft (1) mode (takes effect next step).
        ValueError for another concrete mode (a traced one is not looked at)."""
        pm.check_mode(mode)
        return state.replace(mode=jnp.asarray(mode, jnp.int32))

    # ----------------------------------------------------------------- state
    def _make_state(self, params: PegParams, qpos: jax.Array, mode) -> EnvState:
        return self.settle(self.place(qpos, mode), params)

    def place(self, qpos: jax.Array, mode) -> EnvState:
        """Unsettled state at rest at ``qpos`` (5,) in wrist ``mode``: what ``reset`` /
        ``reset_to`` settle (see :meth:`settle`)."""
        d = mjx.make_data(self.base_model())
        qpos = qpos.astype(d.qpos.dtype)
        return EnvState(data=d.replace(qpos=qpos), mode=jnp.asarray(mode, jnp.int32),
                        arm_target=qpos[:2], step=jnp.zeros((), jnp.int32))

    def settle(self, state: EnvState, params: PegParams) -> EnvState:
        """``config.settle_substeps`` physics steps with the arm holding still, then
        :meth:`end_settle`. The same physics as :attr:`settle_steps` calls of
        ``step(state, 0)`` (when that is an integer), which callers that want one
        physics call site in their program use instead."""
        m = self.model(params, state.mode)
        state = state.replace(data=mjx.forward(m, state.data))
        state = self._physics(state, jnp.zeros(2, state.arm_target.dtype), params,
                              self.config.settle_substeps)
        return self.end_settle(state)

    def end_settle(self, state: EnvState, done=True) -> EnvState:
        """Zero the velocities and the step counter (where ``done``): the last act of
        settling."""
        d = state.data
        return state.replace(data=d.replace(qvel=jnp.where(done, jnp.zeros_like(d.qvel), d.qvel)),
                             step=jnp.where(done, jnp.zeros((), jnp.int32), state.step))

    @property
    def settle_steps(self) -> int | None:
        """Settling as a number of zero-action control steps, or ``None`` where
        ``settle_substeps`` is not a positive multiple of the control period's
        substeps."""
        c = self.config
        n, r = divmod(c.settle_substeps, c.substeps)
        return n if n > 0 and r == 0 else None

    def qpos_for_tip(self, params: PegParams, tip_yz: jax.Array, wrist: jax.Array) -> jax.Array:
        """qpos (5,) putting the peg tip centre at ``tip_yz`` (hole frame, m) for
        wrist deflection ``wrist`` (3,) = (dy m, dz m, alpha rad)."""
        L = self.config.tip_offset
        dy, dz, a = wrist[0], wrist[1], wrist[2]
        wy = tip_yz[0] + params.hole_y - L * jnp.sin(a)
        wz = tip_yz[1] + L * jnp.cos(a)
        return jnp.stack([wy - dy, wz - dz, dy, dz, a])

    def reset(self, key: jax.Array, params: PegParams) -> EnvState:
        """Skill-graph start: rigid wrist, peg tip ``start_height`` above the
        surface and ``start_offset_y`` from the hole axis (+- start_noise)."""
        c = self.config
        dt = _dtype()
        n = jax.random.uniform(key, (2,), dt, -c.start_noise, c.start_noise)
        tip = jnp.stack([c.start_offset_y + n[0], c.start_height + n[1]]).astype(dt)
        q = self.qpos_for_tip(params, tip, jnp.zeros(3, dt))
        return self._make_state(params, q, pm.MODE_RIGID)

    def reset_to(self, key: jax.Array, params: PegParams, primitive: str) -> EnvState:
        """Direct reset to the start of learned primitive 'fit' | 'align' | 'insertion'.

        Samples the tip position and wrist deflection from the primitive's
        placement distribution (``PrimitiveSpec.place_mean/place_std``, measured
        from sequential scripted runs, see benchmarks/render_fig3.py), puts qpos
        there, and settles ``config.settle_substeps`` physics steps with the arm
        holding still in soft mode. The resulting start observation follows
        ``PrimitiveSpec.init_mean/init_std``.
        """
        return self.settle(self.place_to(key, params, primitive), params)

    def place_to(self, key: jax.Array, params: PegParams, primitive: str) -> EnvState:
        """The unsettled state of :meth:`reset_to` (same key use)."""
        from softpeg_jax.envs.primitives import PRIMITIVES, LEARNED

        if primitive not in LEARNED:
            raise ValueError(f"unknown primitive {primitive!r}; expected one of {LEARNED}")
        spec = PRIMITIVES[primitive]
        dt = _dtype()
        mean = jnp.asarray(spec.place_mean, dt)
        std = jnp.asarray(spec.place_std, dt)
        z = jnp.clip(jax.random.normal(key, (5,), dt), -2.0, 2.0)
        x = mean + std * z  # (tip_y, tip_z, wrist_dy, wrist_dz, alpha)
        return self.place(self.qpos_for_tip(params, x[:2], x[2:]), pm.MODE_SOFT)

    # ----------------------------------------------------------------- obs
    def tip_state(self, state: EnvState, params: PegParams) -> jax.Array:
        """Noise-free observation (6,) of the peg tip centre (see module doc).
        ``params``: one parameter set, checked like every env function's."""
        pm.check_one_param_set(params)
        q, v = state.data.qpos, state.data.qvel
        L = self.config.tip_offset
        a, ad = q[pm.WRIST_A], v[pm.WRIST_A]
        y = q[pm.ARM_Y] + q[pm.WRIST_Y] + L * jnp.sin(a) - params.hole_y.astype(q.dtype)
        z = q[pm.ARM_Z] + q[pm.WRIST_Z] - L * jnp.cos(a)
        yd = v[pm.ARM_Y] + v[pm.WRIST_Y] + L * jnp.cos(a) * ad
        zd = v[pm.ARM_Z] + v[pm.WRIST_Z] + L * jnp.sin(a) * ad
        return jnp.stack([y, z, a, yd, zd, ad])

    def observe(self, state: EnvState, params: PegParams, key: jax.Array | None = None) -> jax.Array:
        """Observation (6,); adds N(0, diag(params.obs_noise**2)) noise when ``key`` is given."""
        obs = self.tip_state(state, params)
        if key is not None:
            obs = obs + params.obs_noise.astype(obs.dtype) * jax.random.normal(key, (6,), obs.dtype)
        return obs

    # ----------------------------------------------------------------- primitives
    def run_primitive(self, state: EnvState, params: PegParams, name: str,
                      controller: Callable[[jax.Array], jax.Array],
                      key: jax.Array | None = None, horizon: int | None = None):
        """Run primitive ``name`` for ``horizon`` (default spec.horizon) control steps.

        Sets the wrist mode of the primitive (rigid for 'approach', soft otherwise),
        then scans ``obs_t -> controller(obs_t) -> step``; at a step before which
        the primitive's done condition holds on the noise-free state, it holds
        still (``primitives.hold_while_done``). Returns
        ``(final_state, obs (T+1, 6), actions (T, 2))``; obs[0] is the start
        observation, obs are what the controller saw (with params.obs_noise
        when ``key`` is given), actions are the clipped commands applied.
        """
        from softpeg_jax.envs.primitives import PRIMITIVES, done, hold_while_done

        if name not in PRIMITIVES:
            raise ValueError(f"unknown primitive {name!r}; expected one of {tuple(PRIMITIVES)}")
        spec = PRIMITIVES[name]
        T = check_count("horizon", spec.horizon if horizon is None else horizon)
        state = self.set_mode(state, spec.mode)
        keys = (jax.random.split(key, T + 1) if key is not None else None)
        lim = self.config.action_limit

        def body(st, i):
            k = None if keys is None else keys[i]
            o = self.observe(st, params, k)
            a = jnp.clip(jnp.asarray(controller(o)).astype(o.dtype), -lim, lim)
            _, a = hold_while_done(done(spec, self.observe(st, params)), a)
            return self.step(st, a, params), (o, a)

        final, (obs, acts) = jax.lax.scan(body, state, jnp.arange(T))
        last = self.observe(final, params, None if keys is None else keys[T])
        return final, jnp.concatenate([obs, last[None]], 0), acts


def make_peg_env(config: PegConfig | None = None) -> PegEnv:
    """Build the environment for a static ``config`` (default PegConfig())."""
    return PegEnv(config if config is not None else PegConfig())
