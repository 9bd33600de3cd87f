"""Restore a trained policy for deployment (the robot adapter's input).

``restore_policy(run_dir, primitive, variant, session)`` loads one session's
trained policy from a sweep's run folder as a jitted ``policy(obs (6,)) ->
action (2,)``. A single policy on disk outside a run folder (what ``softpeg
robot learn`` writes after each learning trial, and :meth:`RestoredPolicy.save`)
is one ``.npz`` file of the :class:`~softpeg_jax.trainer.trained.TrainedPolicy`
leaves named by their place in the tree (``params.centres``, ``state_shift``,
…): :func:`save_policy_file` and :func:`load_policy_file`.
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

    def save(self, path) -> None:
        """Write this policy's parameters as a policy file (:func:`save_policy_file`)."""
        save_policy_file(path, self.params)


def _leaf_names(tree) -> list[str]:
    """The dotted place of every leaf of ``tree`` (``params.centres``), in flattening order."""
    names = []
    for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]:
        parts = []
        for k in path:
            part = getattr(k, "name", None)
            if part is None:
                part = getattr(k, "key", getattr(k, "idx", k))
            parts.append(str(part))
        names.append(".".join(parts))
    return names


def save_policy_file(path, policy) -> None:
    """Write one trained policy (a :class:`~softpeg_jax.trainer.trained.TrainedPolicy`
    without a session axis) to ``path`` as an ``.npz`` of its leaves named by their
    place in the tree; atomic (temp file + rename)."""
    from softpeg_jax.fileio import atomic_save_npz

    leaves = jax.tree_util.tree_leaves(policy)
    atomic_save_npz(path, **{n: np.asarray(x) for n, x in zip(_leaf_names(policy), leaves)})


def load_policy_file(path, template):
    """Read a policy file into the structure of ``template`` (e.g.
    :func:`~softpeg_jax.trainer.trained.policy_template` of its TrainConfig).

    Files of earlier versions, whose leaves are ``leaf_00``, ``leaf_01``, … in
    flattening order, read too.

    Raises:
      ValueError: an unreadable file, or leaves whose names or shapes do not
        match the template (another primitive, variant or policy size).
    """
    names = _leaf_names(template)
    leaves_t, treedef = jax.tree_util.tree_flatten(template)
    try:
        with np.load(path, allow_pickle=False) as z:
            stored = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise ValueError(f"{path}: not a readable policy file ({e})") from None
    if stored and all(k.startswith("leaf_") for k in stored):  # the earlier, positional layout
        stored = {names[int(k[5:])] if k[5:].isdigit() and int(k[5:]) < len(names) else k: v
                  for k, v in stored.items()}
    if sorted(stored) != sorted(names):
        raise ValueError(f"{path}: policy leaves {sorted(stored)} do not match this policy's {sorted(names)}")
    bad = [n for n, t in zip(names, leaves_t) if stored[n].shape != tuple(t.shape)]
    if bad:
        raise ValueError(f"{path}: policy leaves {bad} have shapes "
                         f"{[stored[n].shape for n in bad]}, this policy's "
                         f"{[tuple(t.shape) for n, t in zip(names, leaves_t) if n in bad]}")
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(stored[n], t.dtype) for n, t in zip(names, leaves_t)])


def restore_session_policies(run_dir: str, primitive: str, variant: str = "low", fallback: bool = False):
    """Every session's trained policy for ``primitive``/``variant`` from a run folder.

    Returns ``(train_config, policies)``: the sessions' TrainConfig and their
    :class:`~softpeg_jax.trainer.trained.TrainedPolicy` with a leading session
    axis (n_sessions, ...); ``trained_controller(train_config, policy_i)`` runs
    one. The finished policies if the primitive completed, else the latest of a
    primitive in progress; ``fallback`` as in :func:`restore_policy`.

    Raises:
      CheckpointError: missing folder, config or checkpoint; an invalid config;
        a primitive or variant the run did not train (or has not trained yet).
    """
    run = RunFolder(run_dir)
    try:
        config = read_sweep_config(run)
        _check_trained(run, config, primitive, variant)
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
    return tcfg, from_tree(policy_template(tcfg, config.n_sessions), tree, f"policies.{primitive}.{variant}")


def _check_trained(run, config, primitive: str, variant: str) -> None:
    if primitive not in config.primitives:
        raise CheckpointError(f"run {run.path} did not train primitive {primitive!r} "
                              f"(it trained {list(config.primitives)})")
    if variant not in config.variants:
        raise CheckpointError(f"run {run.path} did not train variant {variant!r} "
                              f"(it trained {list(config.variants)})")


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
        _check_trained(run, config, primitive, variant)
    finally:
        run.close()
    try:
        index = None if isinstance(session, (bool, np.bool_)) else operator.index(session)
    except TypeError:
        index = None
    n = config.n_sessions
    if index is None or not 0 <= index < n:
        raise CheckpointError(f"session {session!r} out of range: the run has {n} sessions "
                              f"(an integer in [0, {n}))")
    tcfg, params_all = restore_session_policies(run_dir, primitive, variant, fallback)
    params = jax.tree_util.tree_map(lambda a: a[index], params_all)
    controller = trained_controller(tcfg, params)
    policy = jax.jit(lambda obs: controller(jnp.asarray(obs))[0])
    return RestoredPolicy(policy=policy, params=params, primitive=primitive, variant=variant,
                          session=index, train_config=tcfg)
