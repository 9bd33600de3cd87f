"""Sim backend: the MJX peg-in-hole model (``softpeg_jax.envs``) behind the robot interface.

One environment, stepped one control period at a time (``PegConfig(control_hz)``,
the runner's rate by default, with the longest physics timestep of at most
2 ms that divides the period): a velocity command is held for the period, as a
real velocity controller would hold it. The pose is the observation's
positions ``[y, z, alpha]`` of the peg tip relative to the hole (optionally
with the model's observation noise); the clock is simulated time, so a run is
as fast as the CPU steps the model. ``set_wrist`` switches the EnvState's
rigid/soft mode. ``move_to`` servos on the pose (as over ROS).
"""

from __future__ import annotations

import math

import numpy as np

from .interface import Pose, VelocityServoMixin


class SimBackend(VelocityServoMixin):
    simulated = True

    def __init__(self, control_hz: float = 5.0, seed: int = 0, *, params=None, obs_noise: bool = False,
                 env=None, start: str = "reset"):
        import jax

        from softpeg_jax.envs.model import default_params

        self._jax = jax
        self.env = env if env is not None else env_for(control_hz)
        self.params = params if params is not None else default_params(self.env.config)
        self.dt = float(self.env.config.dt)
        self._key = jax.random.PRNGKey(seed)
        self._noise = bool(obs_noise)
        # build the cached mjx.Model eagerly: PegEnv caches it on first use, and a
        # first use inside a jit trace would cache a tracer
        self.env.base_model()
        self._step = _jitted(self.env, "step")
        self._observe = _jitted(self.env, "observe")
        self._key, k = jax.random.split(self._key)
        if start == "reset":
            self.state = _jitted(self.env, "reset")(k, self.params)
        else:  # 'fit' | 'align' | 'insertion': direct reset to a learned primitive's start
            self.state = _jitted(self.env, "reset_to", static_argnums=2)(k, self.params, start)
        self.t = 0.0
        self.cmd = np.zeros(2)
        self.sent: list[tuple[float, float, float]] = []
        self.wrist_calls: list[bool] = []
        self._pose = None
        self._refresh()

    def _refresh(self) -> None:
        if self._noise:
            self._key, k = self._jax.random.split(self._key)
            obs = self._observe(self.state, self.params, k)
        else:
            obs = self._observe(self.state, self.params)
        self.obs = np.asarray(obs, dtype=np.float64)
        self._pose = Pose(self.t, float(self.obs[0]), float(self.obs[1]), float(self.obs[2]))

    # --- interface -----------------------------------------------------------------
    def now(self) -> float:
        return self.t

    def latest_pose(self) -> Pose:
        return self._pose

    def send_velocity(self, ydot: float, zdot: float) -> None:
        self.cmd = np.array([ydot, zdot], dtype=np.float64)
        self.sent.append((self.t, float(ydot), float(zdot)))

    def set_wrist(self, soft: bool) -> None:
        from softpeg_jax.envs.model import MODE_RIGID, MODE_SOFT

        self.state = self.env.set_mode(self.state, MODE_SOFT if soft else MODE_RIGID)
        self.wrist_calls.append(bool(soft))

    def stop(self) -> None:
        self.send_velocity(0.0, 0.0)

    def sleep_until(self, t: float) -> None:
        # step whole control periods while the next period boundary is not after t
        while self.t + 0.5 * self.dt <= t:
            self.state = self._step(self.state, self.cmd, self.params)
            self.t += self.dt
            self._refresh()

    @property
    def connected(self) -> bool:
        return True

    def close(self) -> None:
        self.stop()


_JIT_CACHE: dict = {}
_ENVS: dict = {}


def env_for(control_hz: float):
    """The PegEnv at ``control_hz`` (one per rate per process, so compilations are shared)."""
    from softpeg_jax.envs.model import PegConfig
    from softpeg_jax.envs.peg_env import make_peg_env

    if control_hz not in _ENVS:
        # the longest physics timestep of at most the default's that divides the control period
        substeps = math.ceil(1.0 / (control_hz * PegConfig.timestep) - 1e-9)
        _ENVS[control_hz] = make_peg_env(PegConfig(control_hz=control_hz, timestep=1.0 / (control_hz * substeps)))
    return _ENVS[control_hz]


def _jitted(env, name, **jit_kw):
    """One jit per (env, method): several SimBackends on one env share compilations."""
    import jax

    key = (id(env), name)
    if key not in _JIT_CACHE:
        _JIT_CACHE[key] = (env, jax.jit(getattr(env, name), **jit_kw))
    return _JIT_CACHE[key][1]
