"""PILCO: moment-matched rollouts and policy optimisation (training loop: train.py)."""

from .optimise import PolicyOptConfig, PolicyOptInfo, optimise_policy, select_best
from .rollout import Trajectory, expected_return, propagate, rollout, validate_rollout_inputs

__all__ = [
    "Trajectory",
    "propagate",
    "rollout",
    "expected_return",
    "validate_rollout_inputs",
    "PolicyOptConfig",
    "PolicyOptInfo",
    "optimise_policy",
    "select_best",
]
