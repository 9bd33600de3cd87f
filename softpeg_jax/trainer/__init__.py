"""The peg-in-hole trainer: PILCO sessions against the MJX compliant-wrist model.

Modules:

* :mod:`.config`: :class:`~.config.TrainConfig` (one primitive, one
  dimensional variant), the variants' state/action selections and policy
  specs;
* :mod:`.session`: :class:`~.session.SessionSpec` (what a session is built
  from, once per config and env), the :class:`~.session.Session` carry, the
  trial's metrics and plan, and a session's start;
* :mod:`.stages`: a trial's stages (plan, act, record) as pure functions of
  the spec;
* :mod:`.train`: ``make_train(config)``, a session's trials (random, then
  learning) composed from them, as the :class:`~.train.Trainer`'s functions;
* :mod:`.episodes`: MJX episodes for several groups of sessions at once, and
  the sequential protocol's chained episodes;
* :mod:`.groups`: one trial's steps for several trainers in one program;
* :mod:`.trained`: a trained policy's pytree, its shape template and its
  controller (what deployment restores).

It builds on :mod:`softpeg_jax.pilco` (the kernels, which import nothing of
this package) and :mod:`softpeg_jax.envs`. Names are loaded on first use, so
``from softpeg_jax.trainer import TrainedPolicy`` does not load MJX.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "TrainConfig": "config",
    "START_MODES": "config",
    "START_STD_FLOOR": "config",
    "variant_dims": "config",
    "make_policy_spec": "config",
    "make_train": "train",
    "SessionSpec": "session",
    "session_spec": "session",
    "Session": "train",
    "Trainer": "train",
    "TrialMetrics": "train",
    "TrialPlan": "train",
    "TrainedPolicy": "trained",
    "trained_controller": "trained",
    "policy_controller": "trained",
    "policy_template": "trained",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
