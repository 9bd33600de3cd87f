"""Process-level XLA:CPU workarounds, installed when :mod:`softpeg_jax` is imported.

jaxlib 0.10's CPU LAPACK kernels split a *batched* factorisation (e.g. the
``potrf`` behind ``jnp.linalg.cholesky`` or MJX's ``cho_factor`` under
``vmap``) into chunks on XLA:CPU's intra-op thread pool and block a pool
thread waiting for them (``ParallelBatchMap`` → ``BlockingCounter::Wait``).
When the thunk executor runs as many such calls concurrently as the pool has
threads (2 on the 2-core machines this project is tested on; e.g. the low-
and full-dim GP fits of one training program) every worker waits on work
that no free thread can run: the program never returns. We saw exactly this
(all workers parked in ``Eigen::ThreadPool::WaitForWork``, the caller in
``BlockUntilReady``) in the vectorised training and the batched GP-fit
benchmark. jaxlib 0.11 compiles that parallel path out.

The fix used here: lower ``cholesky_p`` and ``triangular_solve_p`` (the
``trsm`` behind ``solve_triangular``/``cho_solve``, which goes through the same
``ParallelBatchMap``) on CPU to XLA's own ``cholesky`` / ``triangular-solve``
HLO (expanded by XLA into native loops) instead of the LAPACK custom calls.
Same results to rounding (tests compare against NumPy), no LAPACK thread
pool, and it covers MJX's factorisations too. GPU lowering is untouched. Set
``SOFTPEG_KEEP_LAPACK_CHOLESKY=1`` to keep jax's defaults.
``tests/test_platform.py`` checks that the vectorised training program
compiles without any LAPACK custom call.

``configure_xla_cpu`` additionally turns Eigen's multi-threading off through
``XLA_FLAGS`` (the other known wedge of this pool); the CLI and the test
suite call it before JAX creates its CPU backend.
"""

from __future__ import annotations

import os
import warnings

CPU_SAFE_FLAG = "--xla_cpu_multi_thread_eigen=false"
_installed = False


def configure_xla_cpu() -> None:
    """Add ``--xla_cpu_multi_thread_eigen=false`` to ``XLA_FLAGS`` (idempotent).

    Call before the first JAX computation (backends read ``XLA_FLAGS`` when
    they are created). ``SOFTPEG_KEEP_XLA_FLAGS=1`` leaves ``XLA_FLAGS`` alone.
    """
    if os.environ.get("SOFTPEG_KEEP_XLA_FLAGS") == "1":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + CPU_SAFE_FLAG).strip()


def install_native_cpu_cholesky() -> bool:
    """Lower Cholesky and triangular solves on CPU to XLA's native HLO ops. Idempotent.

    Returns True if the lowering is installed (False if disabled or if this
    JAX version lacks the expected internals, in which case a warning says so).
    """
    global _installed
    if _installed:
        return True
    if os.environ.get("SOFTPEG_KEEP_LAPACK_CHOLESKY") == "1":
        return False
    try:
        from jax._src.interpreters import mlir
        from jax._src.lax import linalg as _linalg

        mlir.register_lowering(_linalg.cholesky_p, _linalg._cholesky_lowering, platform="cpu")
        mlir.register_lowering(_linalg.triangular_solve_p, _linalg._triangular_solve_lowering,
                               platform="cpu")
    except (ImportError, AttributeError) as e:  # pragma: no cover - other JAX versions
        warnings.warn(f"softpeg_jax: could not install the XLA-native CPU Cholesky ({e}); "
                      "batched LAPACK Cholesky may deadlock on small CPUs with jaxlib 0.10")
        return False
    _installed = True
    return True
