"""A generic PILCO learner: ``make_learner(config) -> Learner``.

PILCO (Deisenroth & Rasmussen 2011) for any system with a state x (D,) and an
action u (F,): a GP model of the state deltas Δx = x_{t+1} − x_t on inputs
[x, u], an RBF (or linear) policy, moment-matched rollouts of a Gaussian start
N(m0, S0) over T steps, the saturating reward r(z) = exp(−½ (z − z_d)ᵀ W (z − z_d))
and gradient-based policy search. The loop is

    state = learner.init(key, task)
    for each trial:
        states, actions = <run learner.act (or random actions) on the system>
        state = learner.add_rollout(state, states, actions)
        state, info = learner.improve(state, task)

Everything is pure and has static shapes: the data buffer holds
``config.max_rollouts * config.horizon`` transitions with a validity mask, so
``init``, ``add_rollout`` and ``improve`` are jittable and vmappable (over
sessions: seeds or tasks). When the system is a pure JAX
``step(x, u, key) -> x_next``, :func:`softpeg_jax.pilco.trials.make_jax_trial` builds a whole trial
(improve, act for T steps, add the data) as one pure function, and
``jax.vmap`` of it runs several sessions at once. A system in Python (numpy,
gym-style) is driven by :func:`softpeg_jax.pilco.trials.run_python_rollout`.

Rows with a non-finite state or action are masked out when added. A
non-finite GP fit keeps the previous model and a non-finite policy
optimisation keeps the previous policy; :class:`ImproveInfo` flags both.

Coordinates. The learner works in normalised states x̃ = (x − shift)/scale:
``shift`` = m0, ``scale`` = the std of the states in the buffer at the first
``improve`` (then fixed), so that one optimiser step size suits every unit
(``config.normalise=False``: shift 0, scale 1). Angle dimensions of a
:class:`~softpeg_jax.gp.trig.TrigInputs` augmentation keep shift 0 and scale
1 (their sine and cosine are of the angle in radians). The reward's target
and weights are given in raw units of the reward's input z (x, or the
augmented [x, sin x_A, cos x_A]).

Precision: run with ``jax.config.update("jax_enable_x64", True)``; GP
factorisations and propagated covariances lose most of their digits in
float32 (:func:`softpeg_jax.checks.warn_float32` warns once). Timing: JAX
dispatches asynchronously; call ``jax.block_until_ready`` on a result before
reading the clock. Compilation: each new process compiles ``improve`` again
(seconds to minutes); ``jax.config.update("jax_compilation_cache_dir", path)``
keeps compiled programs on disk across processes.

The building blocks (:mod:`softpeg_jax.pilco.data`: the buffer, the
normalisation, the guarded fit and improvement, the observed start) are public:
the peg-in-hole trainer (:mod:`softpeg_jax.trainer.train`) is built from them.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from ..checks import check_count, check_flag, check_gaussian, check_shape, warn_float32
from ..gp.fit import GPFitConfig
from ..gp.regression import GPModel, make_gp_model
from ..gp.trig import TrigInputs
from ..policy import PolicySpec, policy_action_core
from ..reward import check_reward_args, expected_reward_core
from .data import (
    Buffer, Normaliser, all_finite, buffer_add, empty_buffer, fit_normaliser, guarded_fit, guarded_improve,
    normalise_data, normalise_task, observed_start, start_gaussian, tree_where,
)
from .optimise import PolicyOptConfig, RestartDistribution, restart_inits
from .rollout import Trajectory, rollout_core

__all__ = [
    "LearnerConfig",
    "Task",
    "LearnerState",
    "ImproveInfo",
    "Learner",
    "make_learner",
    "Buffer",
    "Normaliser",
    "empty_buffer",
    "buffer_add",
    "fit_normaliser",
    "normalise_data",
    "normalise_task",
    "guarded_fit",
    "guarded_improve",
    "start_gaussian",
    "observed_start",
    "tree_where",
    "all_finite",
]


# --------------------------------------------------------------------------- the learner


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """Static description of a PILCO learner (shapes, counts, budgets).

    Attributes:
      state_dim: D, the system's state x. action_dim: F.
      horizon: T, control steps per rollout (also the predicted horizon).
      max_rollouts: rollouts the buffer holds (capacity ``max_rollouts * T``
        rows; rollout ``n`` goes to slot ``n mod max_rollouts``, so the oldest
        is replaced once the buffer is full).
      u_max: F positive action bounds; the policy is u = u_max·sat(ũ).
      n_basis: H, RBF basis functions. saturation: 'sin' | 'sin3' | 'none'.
      policy_kind: 'rbf' | 'linear'.
      inputs: optional :class:`~softpeg_jax.gp.trig.TrigInputs`: the GP and the
        policy see (sin, cos) features of the angle dims (exact moments); the
        reward is then of z = [x, sin x_A, cos x_A].
      normalise: run PILCO in x̃ = (x − m0)/std (module docstring).
      gp: :class:`~softpeg_jax.gp.GPFitConfig` (``sparse=SparseGPConfig(...)``:
        VFE or FITC dynamics with M inducing inputs, :mod:`softpeg_jax.gp.sparse`,
        for long data sets; default the exact GP). opt:
        :class:`~softpeg_jax.pilco.PolicyOptConfig` (its horizon is replaced by T).
    """

    state_dim: int
    action_dim: int
    horizon: int
    max_rollouts: int
    u_max: Tuple[float, ...] = (1.0,)
    n_basis: int = 10
    saturation: str = "sin"
    policy_kind: str = "rbf"
    inputs: Optional[TrigInputs] = None
    normalise: bool = True
    gp: GPFitConfig = dataclasses.field(default_factory=GPFitConfig)
    opt: PolicyOptConfig = dataclasses.field(default_factory=PolicyOptConfig)

    def __post_init__(self):
        for name in ("state_dim", "action_dim", "horizon", "max_rollouts"):
            object.__setattr__(self, name, check_count(f"LearnerConfig.{name}", getattr(self, name)))
        object.__setattr__(self, "normalise", check_flag("LearnerConfig.normalise", self.normalise))
        if self.inputs is not None:
            if not isinstance(self.inputs, TrigInputs):
                raise ValueError(f"LearnerConfig.inputs must be a TrigInputs or None, got {type(self.inputs).__name__}")
            if self.inputs.state_dim != self.state_dim:
                raise ValueError(f"LearnerConfig.inputs.state_dim={self.inputs.state_dim} must be "
                                 f"state_dim={self.state_dim}")
        if self.opt.horizon != self.horizon:
            object.__setattr__(self, "opt", dataclasses.replace(self.opt, horizon=self.horizon))
        self.policy_spec  # validates u_max, n_basis, saturation, policy_kind

    @property
    def capacity(self) -> int:
        return self.max_rollouts * self.horizon

    @property
    def policy_spec(self) -> PolicySpec:
        """The policy: over ``inputs.policy_dim`` features (or the D state dims)."""
        dp = self.state_dim if self.inputs is None else self.inputs.policy_dim
        return PolicySpec(kind=self.policy_kind, state_dim=dp, action_dim=self.action_dim, n_basis=self.n_basis,
                          u_max=self.u_max, saturation=self.saturation)

    @property
    def reward_dim(self) -> int:
        """Width of the reward's input: D, or D + 2K with ``inputs``."""
        return self.state_dim if self.inputs is None else self.inputs.aug_dim

    @property
    def gp_input_dim(self) -> int:
        """Width of the dynamics GP's inputs: [x, u] or [z[gp_idx], u]."""
        return (self.state_dim if self.inputs is None else self.inputs.gp_dim) + self.action_dim


class Task(NamedTuple):
    """What the policy is optimised for (array leaves: vmappable over sessions).

    m0: (D,) start-state mean, s0: (D, D) PSD start covariance (raw units).
    target: (R,) the reward's z_d, weights: (R,) diagonal or (R, R) PSD W of
    r(z) = exp(−½ (z − z_d)ᵀ W (z − z_d)), R = ``config.reward_dim`` (raw units).
    restarts: optional :class:`~softpeg_jax.pilco.RestartDistribution` of the
    policy restarts and of the initial policy, in the policy's (normalised)
    input coordinates; None: the start distribution's.
    """

    m0: jax.Array
    s0: jax.Array
    target: jax.Array
    weights: jax.Array
    restarts: Optional[RestartDistribution] = None


class LearnerState(NamedTuple):
    """The learner's carry (all leaves arrays). C = capacity, D, F as in the config."""

    key: jax.Array
    buffer: Buffer  # (C, ...) transitions, raw units
    norm: Normaliser  # fixed at the first improve
    params: Any  # policy parameters over the normalised policy inputs
    gp: GPModel  # the last finite dynamics model (normalised units)
    n_rollouts: jax.Array  # () int32, rollouts added
    n_improved: jax.Array  # () int32, improve calls


class ImproveInfo(NamedTuple):
    """What one ``improve`` reports. predicted_return: () J(θ) = Σ_{t=1..T} E[r(z_t)]
    of the new policy; gp_ok / policy_ok: () bool, False where the fit / the
    optimisation was not finite and the previous model / policy was kept;
    lengthscales (D, D_gp + F), signal_var (D,), noise_var (D,): the GP's,
    normalised units."""

    predicted_return: jax.Array
    gp_ok: jax.Array
    policy_ok: jax.Array
    lengthscales: jax.Array
    signal_var: jax.Array
    noise_var: jax.Array


class Learner(NamedTuple):
    """The pure functions of a PILCO learner (:func:`make_learner`).

    * ``init(key, task) -> LearnerState``: empty buffer, initial policy.
    * ``add_rollout(state, states (T+1, D), actions (T, F), valid=None) -> LearnerState``.
    * ``improve(state, task) -> (LearnerState, ImproveInfo)``: fit the GP on
      the buffer, optimise the policy from N(m0, S0).
    * ``act(state, x (D,)) -> u (F,)``: the deterministic saturated action.
    * ``random_action(key) -> u (F,)``: uniform in [−u_max, u_max].
    * ``predict(state, task) -> Trajectory``: the predicted state
      distributions (raw units) and expected rewards of the current policy.
    * ``episode_return(states (T+1, D), task) -> ()``: Σ_{t=1..T} r(z_t).
    All are jittable and vmappable (``jax.jit(learner.improve)``; ``vmap``
    over a leading session axis of state and task).
    """

    init: Callable[..., LearnerState]
    add_rollout: Callable[..., LearnerState]
    improve: Callable[..., Tuple[LearnerState, ImproveInfo]]
    act: Callable[..., jax.Array]
    random_action: Callable[..., jax.Array]
    predict: Callable[..., Trajectory]
    episode_return: Callable[..., jax.Array]
    config: LearnerConfig


def check_task(config: LearnerConfig, task: Task) -> None:
    """Raise ValueError naming the field of ``task`` whose shape or value is wrong."""
    if not isinstance(task, Task):
        raise ValueError(f"task must be a Task(m0, s0, target, weights, restarts), got {type(task).__name__}")
    check_gaussian("task.m0", task.m0, "task.s0", task.s0, config.state_dim)
    what = "x" if config.inputs is None else "z = [x, sin x_A, cos x_A]"
    R = config.reward_dim
    if np.shape(task.target) != (R,):
        raise ValueError(f"task.target must have shape ({R},): the reward is of {what}, got {np.shape(task.target)}")
    check_reward_args(task.target, task.weights, R)


# The learner's functions: module-level, each taking the static config first;
# make_learner binds it. The arrays follow JAX's default float when called.


def _dtype():
    return jnp.zeros(()).dtype


def _angles(config: LearnerConfig):
    return () if config.inputs is None else config.inputs.angle_idx


def _task_arrays(config: LearnerConfig, norm: Normaliser, task: Task):
    """The task's (m0, s0, target, weights) in the normalised coordinates."""
    as_float = lambda a: jnp.asarray(a, _dtype())  # noqa: E731
    return normalise_task(norm, as_float(task.m0), as_float(task.s0), as_float(task.target),
                          as_float(task.weights), 2 * len(_angles(config)))


def _start_shift(config: LearnerConfig, m0):
    """(D,) the normaliser's shift before any data: m0 (angles 0), or 0 when not normalising."""
    angles = _angles(config)
    shift = jnp.asarray(m0, _dtype()) if config.normalise else jnp.zeros((config.state_dim,), _dtype())
    return shift.at[jnp.asarray(angles)].set(0.0) if angles else shift


def _initial_policy(config: LearnerConfig, key, norm: Normaliser, task: Task):
    nm0, ns0, _, _ = _task_arrays(config, norm, task)
    inits = restart_inits(key, config.policy_spec, nm0, ns0, 1, task.restarts, config.inputs)
    return jax.tree_util.tree_map(lambda a: a[0], inits)


def _gp_data(config: LearnerConfig, buffer: Buffer, norm: Normaliser):
    """(X (N, gp_input_dim), Y (N, D)): the buffer's rows as the GP sees them."""
    X, Y = normalise_data(buffer, norm)
    if config.inputs is not None:
        X = jnp.concatenate([config.inputs.gp_input(X[:, :config.state_dim]), X[:, config.state_dim:]], axis=-1)
        X = jnp.where(buffer.mask[:, None], X, 0.0)
    return X, Y


def _init(config: LearnerConfig, key, task: Task) -> LearnerState:
    if not isinstance(key, jax.core.Tracer):
        check_task(config, task)
    D, dtype = config.state_dim, _dtype()
    key, k_pol = jax.random.split(key)
    buffer = empty_buffer(config.capacity, D, config.action_dim, dtype)
    norm = Normaliser(_start_shift(config, task.m0), jnp.ones((D,), dtype))
    gp_dim = config.gp_input_dim
    one = jnp.ones((D,), dtype)
    rows = config.gp.model_rows or config.capacity  # a sparse GP's model has its M inducing rows
    prior = make_gp_model(jnp.zeros((rows, gp_dim), dtype), jnp.zeros((rows, D), dtype),
                          jnp.zeros((rows,), bool), jnp.ones((D, gp_dim), dtype), one, 1e-2 * one)
    zero = jnp.zeros((), jnp.int32)
    return LearnerState(key, buffer, norm, _initial_policy(config, k_pol, norm, task), prior, zero, zero)


def _add_rollout(config: LearnerConfig, state: LearnerState, states, actions, valid=None) -> LearnerState:
    T, D, F = config.horizon, config.state_dim, config.action_dim
    check_shape("states (T+1, D): x_0..x_T", states, (T + 1, D))
    check_shape("actions (T, F): u_0..u_{T-1}", actions, (T, F))
    start = (state.n_rollouts % config.max_rollouts) * T
    buffer, _ = buffer_add(state.buffer, jnp.asarray(states, _dtype()), jnp.asarray(actions, _dtype()), start, valid)
    return state._replace(buffer=buffer, n_rollouts=state.n_rollouts + 1)


def _improve(config: LearnerConfig, state: LearnerState, task: Task):
    key, k_fit, k_opt, k_pol = jax.random.split(state.key, 4)
    first = state.n_improved == 0
    m0 = jnp.asarray(task.m0, _dtype())
    norm = state.norm
    if config.normalise:
        norm = tree_where(first, fit_normaliser(state.buffer, _start_shift(config, m0), _angles(config)), norm)
    previous = tree_where(first, _initial_policy(config, k_pol, norm, task), state.params)
    X, Y = _gp_data(config, state.buffer, norm)
    gp, gp_ok = guarded_fit(k_fit, X, Y, state.buffer.mask, config.gp, state.gp)
    nm0, ns0, ntarget, nweights = _task_arrays(config, norm, task)
    params, predicted, ok = guarded_improve(k_opt, gp, config.policy_spec, nm0, ns0, ntarget, nweights, config.opt,
                                            previous, task.restarts, config.inputs)
    info = ImproveInfo(predicted, gp_ok, ok, gp.lengthscales, gp.signal_var, gp.noise_var)
    return state._replace(key=key, norm=norm, params=params, gp=gp, n_improved=state.n_improved + 1), info


def _act(config: LearnerConfig, state: LearnerState, x):
    xn = (jnp.asarray(x, _dtype()) - state.norm.shift) / state.norm.scale
    xn = xn if config.inputs is None else config.inputs.policy_input(xn)
    return policy_action_core(config.policy_spec, state.params, xn)


def _random_action(config: LearnerConfig, key):
    u = jnp.asarray(np.asarray(config.u_max), _dtype())
    return jax.random.uniform(key, (config.action_dim,), _dtype(), -u, u)


def _predict(config: LearnerConfig, state: LearnerState, task: Task) -> Trajectory:
    norm = state.norm
    nm0, ns0, ntarget, nweights = _task_arrays(config, norm, task)
    traj = rollout_core(state.gp, config.policy_spec, state.params, nm0, ns0, config.horizon, ntarget, nweights,
                        False, config.inputs)
    return traj._replace(means=traj.means * norm.scale + norm.shift,
                         covs=traj.covs * jnp.outer(norm.scale, norm.scale))


def _episode_return(config: LearnerConfig, states, task: Task):
    z = jnp.asarray(states, _dtype())
    z = z if config.inputs is None else config.inputs.features(z)
    zero = jnp.zeros((z.shape[-1], z.shape[-1]), z.dtype)
    r = jax.vmap(lambda zt: expected_reward_core(zt, zero, task.target, task.weights)[0])(z[1:])
    return jnp.sum(r)


def make_learner(config: LearnerConfig) -> Learner:
    """Build the pure functions of a PILCO learner described by ``config``.

    Returns a :class:`Learner` whose functions are this module's, bound to
    ``config``. The arrays follow JAX's default float: enable
    ``jax_enable_x64`` before calling (a warning says so once otherwise).
    """
    warn_float32("make_learner", jnp.zeros(()))
    bind = lambda f: functools.partial(f, config)  # noqa: E731
    return Learner(bind(_init), bind(_add_rollout), bind(_improve), bind(_act), bind(_random_action),
                   bind(_predict), bind(_episode_return), config)
