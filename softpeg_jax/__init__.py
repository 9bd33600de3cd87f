"""softpeg_jax: vectorised PILCO in JAX and an MJX compliant-wrist peg-in-hole model.

Re-implements Hamaya et al., "Learning Robotic Assembly Tasks with Lower
Dimensional Systems by Leveraging Physical Softness and Environmental
Constraints". Kernels compute in the dtype of their inputs; enable float64
with ``jax.config.update("jax_enable_x64", True)`` (the CLI and sweeps do).

The kernels — :mod:`softpeg_jax.gp`, :mod:`softpeg_jax.policy`,
:mod:`softpeg_jax.reward` and :mod:`softpeg_jax.pilco` (with the generic
learner ``softpeg_jax.pilco.make_learner``) — need only jax, optax and numpy
(``pip install -r requirements-kernels.txt`` then ``pip install --no-deps
softpeg_jax``); importing them (or this package) never imports mujoco, MJX,
brax, flax, orbax or roslibpy. The peg-in-hole model, trainer, sweeps and
robot adapter (``envs``, ``trainer.train``, ``sweep``, ``robot``) need the full
install.

Importing the package lowers CPU Cholesky factorisations to XLA's native
implementation (see :mod:`softpeg_jax.xla_cpu`: jaxlib 0.10's batched LAPACK
path can deadlock XLA:CPU's thread pool).
"""

from softpeg_jax.xla_cpu import install_native_cpu_cholesky as _install

_install()

__version__ = "0.2.0"
