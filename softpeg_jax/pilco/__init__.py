"""PILCO: moment-matched rollouts, policy optimisation and a generic learner.

Kernel modules (jax, optax and numpy only): :mod:`.rollout`, :mod:`.optimise`,
:mod:`.learner` (``make_learner``: any system, numpy or pure JAX). The
peg-in-hole trainer that runs them against the MJX model is its own package,
:mod:`softpeg_jax.trainer`: nothing here imports mujoco, brax, flax, orbax or
the peg model."""

from .learner import (
    Buffer,
    ImproveInfo,
    Learner,
    LearnerConfig,
    LearnerState,
    Normaliser,
    Task,
    buffer_add,
    check_task,
    empty_buffer,
    fit_normaliser,
    guarded_fit,
    guarded_improve,
    make_learner,
    normalise_data,
    normalise_task,
)
from .trials import JaxTrials, TrialLog, make_jax_trial, run_python_rollout, trials_to_solve
from .optimise import PolicyOptConfig, PolicyOptInfo, RestartDistribution, optimise_policy, restart_inits, select_best
from .rollout import Trajectory, expected_return, propagate, rollout, validate_rollout_inputs

__all__ = [
    "Trajectory",
    "propagate",
    "rollout",
    "expected_return",
    "validate_rollout_inputs",
    "PolicyOptConfig",
    "PolicyOptInfo",
    "RestartDistribution",
    "optimise_policy",
    "restart_inits",
    "select_best",
    "LearnerConfig",
    "Task",
    "LearnerState",
    "ImproveInfo",
    "Learner",
    "make_learner",
    "check_task",
    "JaxTrials",
    "TrialLog",
    "make_jax_trial",
    "run_python_rollout",
    "Buffer",
    "Normaliser",
    "empty_buffer",
    "buffer_add",
    "fit_normaliser",
    "normalise_data",
    "normalise_task",
    "guarded_fit",
    "guarded_improve",
    "trials_to_solve",
]
