"""brax.envs.Env for one learned primitive (fit | align | insertion), in the
lower dimensional ('low') or full ('full') variant, so brax's trainers can run
on the MJX peg-in-hole model.

* reset(rng): ``PegEnv.reset_to(rng, params, primitive)`` (the primitive's
  initial-state distribution, the direct protocol), or ``start(rng)`` where
  one is given (e.g. the state where learned earlier primitives leave the peg,
  :func:`softpeg_jax.baseline.train.sequential_start`).
* obs: the variant's state ``project_obs(spec, obs6)`` (noisy if the params
  carry obs_noise > 0).
* action: in [-1, 1]^k (brax policies squash with tanh), mapped affinely to
  [spec.action_low, spec.action_high] for the learned dims; unlearned dims get
  ``spec.default_action``.
* reward: the paper's saturating reward exp(-1/2 (x - x_d)^T W (x - x_d)) on the
  noise-free full state (same W for both variants); ``reward="shaped"`` adds
  -|e| / e0, the important-state error e over its size e0 at the primitive's
  mean start (at least its success tolerance), a slope everywhere for
  learners that find no gradient in the saturating one far from the target.
* done: after ``spec.horizon`` steps or when the error condition fires.
* metrics: ``important_error`` and ``success`` of the state after each step,
  and ``final_error`` / ``final_success``, the same at the step that ends the
  episode and zero before it, so their sums over an episode (what brax's
  ``EvalWrapper`` reports as ``eval/episode_final_*``) are the error and
  success at its end, the PILCO sweep's definitions.
* stop rule: at a step before which the primitive's done condition (its
  success) holds on the noise-free state, the command is zero
  (``primitives.hold_while_done``, as in PILCO's training episodes);
  ``info["held"]`` says whether the last step held still.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

import softpeg_jax.envs.primitives as P
from softpeg_jax.envs.model import PegConfig, PegParams, default_params, validate_params
from softpeg_jax.envs.peg_env import make_peg_env
from softpeg_jax.checks import check_count


REWARDS = ("saturating", "shaped")


class PegPrimitiveEnv(Env):
    """brax Env of one learned primitive.

    Args:
      primitive: 'fit' | 'align' | 'insertion'.
      variant: 'low' (lower dimensional system) or 'full' (all dims).
      config: PegConfig (default PegConfig()).
      params: PegParams (default default_params()); validated here.
      horizon: episode length in control steps (default spec.horizon).
      reward: 'saturating' (the paper's, PILCO's) or 'shaped' (see the module).
      start: ``start(rng) -> EnvState``, the state an episode starts from, in
        the primitive's wrist mode (None: ``PegEnv.reset_to``); its step
        counter is set to 0.
    """

    def __init__(self, primitive: str = "fit", variant: str = "low", config: PegConfig | None = None,
                 params: PegParams | None = None, horizon: int | None = None,
                 start: Callable[[jax.Array], Any] | None = None, reward: str = "saturating"):
        if primitive not in P.LEARNED:
            raise ValueError(f"unknown primitive {primitive!r}; expected one of {P.LEARNED}")
        self.spec = P.PRIMITIVES[primitive]
        self.state_idx = self.spec.state_idx(variant)
        self.action_idx = self.spec.action_idx(variant)
        self.variant = variant
        self.primitive = primitive
        self.peg = make_peg_env(config)
        self.params = validate_params(params if params is not None else default_params(config))
        self.horizon = check_count("horizon", self.spec.horizon if horizon is None else horizon)
        self.start = start
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; expected one of {REWARDS}")
        self.reward_kind = reward
        i = self.spec.important_idx
        self.error_scale = max(abs(self.spec.init_mean[i] - self.spec.target[i]), self.spec.success_tol)

    def _obs(self, es, key):
        o = self.peg.observe(es, self.params, key)
        return o[jnp.asarray(self.state_idx)]

    def _error(self, full):
        i = self.spec.important_idx
        return jnp.abs(full[i] - self.spec.target[i])

    def _scale(self, action):
        lo = jnp.asarray(self.spec.action_low, action.dtype)[jnp.asarray(self.action_idx)]
        hi = jnp.asarray(self.spec.action_high, action.dtype)[jnp.asarray(self.action_idx)]
        a = jnp.clip(action, -1.0, 1.0)
        return P.embed_action(self.spec, lo + 0.5 * (a + 1.0) * (hi - lo), self.variant)

    def reset(self, rng: jax.Array) -> State:
        k_reset, k_obs, k_next = jax.random.split(rng, 3)
        if self.start is None:
            es = self.peg.reset_to(k_reset, self.params, self.primitive)
        else:
            es = self.start(k_reset)
            es = es.replace(step=jnp.zeros_like(es.step))
        full = self.peg.observe(es, self.params)
        zero = jnp.zeros((), full.dtype)
        metrics = {"important_error": self._error(full), "success": zero,
                   "final_error": zero, "final_success": zero}
        return State(pipeline_state=es, obs=self._obs(es, k_obs), reward=zero, done=zero,
                     metrics=metrics, info={"rng": k_next, "held": jnp.zeros((), bool)})

    def step(self, state: State, action: jax.Array) -> State:
        if action.shape[-1:] != (self.action_size,):
            raise ValueError(f"action must have shape ({self.action_size},), got {action.shape}")
        rng, k_obs = jax.random.split(state.info["rng"])
        before = self.peg.observe(state.pipeline_state, self.params)
        held, command = P.hold_while_done(P.done(self.spec, before), self._scale(action))
        es = self.peg.step(state.pipeline_state, command, self.params)
        full = self.peg.observe(es, self.params)
        rew = P.reward(self.spec, full)
        if self.reward_kind == "shaped":
            rew = rew - self._error(full) / self.error_scale
        done = (es.step >= self.horizon) | P.error(self.spec, full)
        # keep the metrics brax's training wrappers add (e.g. "reward") alongside this env's
        error = self._error(full)
        success = P.success(self.spec, full).astype(full.dtype)
        ended = done.astype(full.dtype)
        metrics = dict(state.metrics, important_error=error, success=success,
                       final_error=ended * error, final_success=ended * success)
        info = dict(state.info, rng=rng, held=held)
        return state.replace(pipeline_state=es, obs=self._obs(es, k_obs), reward=rew.astype(full.dtype),
                             done=done.astype(full.dtype), metrics=metrics, info=info)

    @property
    def observation_size(self) -> int:
        return len(self.state_idx)

    @property
    def action_size(self) -> int:
        return len(self.action_idx)

    @property
    def backend(self) -> str:
        return "mjx"
