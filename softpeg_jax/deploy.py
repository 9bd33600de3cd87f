"""Restore a trained policy from a run folder for deployment (the robot adapter's input).

``restore_policy(run_dir, primitive, variant, session)`` loads one session's
trained policy as a jitted ``policy(obs (6,)) -> action (2,)``.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from softpeg_jax.checkpoint import CheckpointError, RunFolder, from_tree
from softpeg_jax.trainer.trained import policy_template, trained_controller
from softpeg_jax.sweep_config import read_sweep_config


class RestoredPolicy(NamedTuple):
    """One session's trained policy, ready to deploy.

    ``policy(obs)`` maps the full observation [y, z, α, ẏ, ż, α̇] (6,) to the full
    command [ẏ_d, ż_d] (2,) in m/s: it selects the variant's state dims, runs the
    saturated RBF policy and fills unlearned action dims with the primitive's
    default. It is jitted and vmappable.
    """

    policy: Callable[[jax.Array], jax.Array]
    params: Any
    primitive: str
    variant: str
    session: int
    train_config: Any  # TrainConfig

    @property
    def spec(self):
        return self.train_config.spec


def restore_policy(run_dir: str, primitive: str, variant: str = "low", session: int = 0,
                   fallback: bool = False) -> RestoredPolicy:
    """Load session ``session``'s policy for ``primitive``/``variant`` from a run folder.

    Uses the finished policy if the primitive completed, else the latest
    (partially trained) one of a primitive in progress.

    A damaged latest checkpoint is an error that lists the older steps; with
    ``fallback=True`` the newest older one that reads is used instead, with a
    warning (see :meth:`RunFolder.restore_latest`). The default refuses
    because an older step may hold a policy still in training, which should
    not reach an arm unnoticed.

    Raises:
      CheckpointError: missing folder, config or checkpoint; an invalid config;
        a primitive or variant the run did not train (or has not trained yet);
        a session index out of range.
    """
    import operator

    run = RunFolder(run_dir)
    try:
        config = read_sweep_config(run)
        if primitive not in config.primitives:
            raise CheckpointError(f"run {run.path} did not train primitive {primitive!r} "
                                  f"(it trained {list(config.primitives)})")
        if variant not in config.variants:
            raise CheckpointError(f"run {run.path} did not train variant {variant!r} "
                                  f"(it trained {list(config.variants)})")
        try:
            index = None if isinstance(session, (bool, np.bool_)) else operator.index(session)
        except TypeError:
            index = None
        n = config.n_sessions
        if index is None or not 0 <= index < n:
            raise CheckpointError(f"session {session!r} out of range: the run has {n} sessions "
                                  f"(an integer in [0, {n}))")
        state = run.restore_latest(fallback=fallback)
        if state is None:
            raise CheckpointError(f"run folder {run.path} has no checkpoint yet")
        pi = config.primitives.index(primitive)
        if primitive in state["policies"]:
            tree = state["policies"][primitive][variant]
        elif state["progress"]["primitive"] == pi and variant in state["sessions"]:
            tree = state["sessions"][variant]["policy"]
        else:
            raise CheckpointError(f"primitive {primitive!r} has not been trained yet in {run.path}")
    finally:
        run.close()
    tcfg = config.train_config(primitive, variant)
    params_all = from_tree(policy_template(tcfg, config.n_sessions), tree,
                           f"policies.{primitive}.{variant}")
    params = jax.tree_util.tree_map(lambda a: a[index], params_all)
    controller = trained_controller(tcfg, params)
    policy = jax.jit(lambda obs: controller(jnp.asarray(obs))[0])
    return RestoredPolicy(policy=policy, params=params, primitive=primitive, variant=variant,
                          session=index, train_config=tcfg)
