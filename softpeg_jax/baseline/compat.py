"""brax.training's PPO and SAC on JAX >= 0.10.

brax 0.14 (the newest release) calls ``jax.device_put_replicated``, which JAX
0.10 removed, to place its training state on the devices its ``jax.pmap``
runs over, and reads the trained parameters back with ``x[0]`` of the
pmapped arrays. With JAX 0.10's ``pmap`` (built on ``shard_map``) a slice of
a pmapped array keeps the pmap's mesh, so the host-side evaluation, which
mixes it with unsharded arrays, fails with "Mesh for all inputs should be
equal". :func:`patch_brax_training` fixes both, without touching brax's files:

* ``jax.device_put_replicated`` (only where JAX lacks it): the value stacked
  once per device and passed through an identity ``jax.pmap`` over the same
  devices and brax's axis name ``"i"``, so the training state carries exactly
  the sharding the training step's ``pmap`` returns;
* the agents' ``_unpmap``: the first replica copied to a plain host-side
  array;
* the agents' ``jax.pmap``: brax's axis name ``"i"`` where a call names none
  (SAC's reset and replay-buffer init), so every pmapped value of a run lives
  on one mesh (JAX 0.10 names the mesh after the axis, and refuses to mix
  two).

Both are what brax does on earlier JAX; the numbers are unchanged. Idempotent.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# the pmap axis name of brax.training.agents.{ppo,sac}.train
_BRAX_PMAP_AXIS = "i"
_patched = False


def device_put_replicated(value, devices):
    """``value`` (a pytree) replicated over ``devices`` along a leading axis, sharded
    as brax's training ``jax.pmap`` returns its state."""
    devices = list(devices)
    stacked = jax.tree.map(lambda x: jnp.stack([jnp.asarray(x)] * len(devices)), value)
    return jax.pmap(lambda t: t, axis_name=_BRAX_PMAP_AXIS, devices=devices)(stacked)


def first_replica(tree):
    """The first device's copy of a pmapped pytree, as plain single-device arrays."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x[0])), tree)


class _JaxWithNamedPmap:
    """``jax`` as brax's agent modules see it: ``pmap`` names brax's axis by default."""

    def __getattr__(self, name):
        return getattr(jax, name)

    @staticmethod
    def pmap(fun=None, *args, **kwargs):
        if not args:
            kwargs.setdefault("axis_name", _BRAX_PMAP_AXIS)
        if fun is None:
            return lambda f: jax.pmap(f, *args, **kwargs)
        return jax.pmap(fun, *args, **kwargs)


def patch_brax_training() -> None:
    """Make ``brax.training.agents.ppo`` and ``...sac`` train on this JAX (see the module)."""
    global _patched
    if _patched:
        return
    from brax.training.agents.ppo import train as ppo_train
    from brax.training.agents.sac import train as sac_train

    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = device_put_replicated
    for module in (ppo_train, sac_train):
        if not hasattr(module, "_unpmap"):
            raise RuntimeError(f"{module.__name__} has no _unpmap: this brax version is not "
                               f"the one softpeg_jax.baseline.compat was written for")
        module._unpmap = first_replica
        module.jax = _JaxWithNamedPmap()
    _patched = True
