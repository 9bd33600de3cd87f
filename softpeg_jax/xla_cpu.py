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

The fix used here never hands LAPACK a *batch*. On CPU, ``cholesky_p`` and
``triangular_solve_p`` (the ``trsm`` behind ``solve_triangular``/``cho_solve``,
which goes through the same ``ParallelBatchMap``) lower as follows:

* one matrix of order >= ``LAPACK_MIN_ORDER`` (32): jax's LAPACK call;
* a batch of such matrices: a loop (``lax.map``) of single-matrix LAPACK
  calls, which never touch the thread pool;
* smaller matrices, batched or not (MJX's mass matrices, the D×D systems of
  moment matching): XLA's own ``cholesky`` / ``triangular-solve`` HLO, which
  XLA expands into native loops.

The native expansion alone also avoids the deadlock, but it is about 10×
slower than LAPACK on the N×N Gram matrices of the GP fit (60 Adam steps on
8 GPs of N = 105: 9.8 s native against 1.0 s LAPACK on this project's 2-core
CPU). Same results to rounding (tests compare against NumPy), and MJX's
factorisations are covered too. GPU lowering is untouched. Set
``SOFTPEG_KEEP_LAPACK_CHOLESKY=1`` to keep jax's defaults.
``tests/test_xla_cpu.py`` checks that no LAPACK custom call of a
vmapped factorisation or solve gets a batched operand, and that the results
match NumPy's.

``configure_xla_cpu`` additionally turns Eigen's multi-threading off through
``XLA_FLAGS`` (the other known wedge of this pool); the CLI and the test
suite call it before JAX creates its CPU backend.
"""

from __future__ import annotations

import os
import warnings

CPU_SAFE_FLAG = "--xla_cpu_multi_thread_eigen=false"
LAPACK_MIN_ORDER = 32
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
    """Install the CPU lowering of Cholesky and triangular solves described above
    (LAPACK one matrix at a time; XLA's native HLO below ``LAPACK_MIN_ORDER``). Idempotent.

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

        mlir.register_lowering(
            _linalg.cholesky_p,
            _unbatched_lapack(_linalg.cholesky_p, _linalg._cholesky_cpu_lowering,
                              _linalg._cholesky_lowering),
            platform="cpu")
        mlir.register_lowering(
            _linalg.triangular_solve_p,
            _unbatched_lapack(_linalg.triangular_solve_p, _linalg._triangular_solve_cpu_lower,
                              _linalg._triangular_solve_lowering),
            platform="cpu")
    except (ImportError, AttributeError) as e:  # pragma: no cover - other JAX versions
        warnings.warn(f"softpeg_jax: could not install the CPU Cholesky lowering ({e}); "
                      "batched LAPACK Cholesky may deadlock on small CPUs with jaxlib 0.10")
        return False
    _installed = True
    return True


def _unbatched_lapack(prim, lapack_rule, native_rule):
    """A CPU lowering of ``prim`` (first operand (..., n, n)) that gives LAPACK
    one matrix at a time (see the module docstring)."""
    from jax import lax
    from jax._src.interpreters import mlir

    def lowering(ctx, *args, **params):
        aval = ctx.avals_in[0]
        if aval.shape[-1] < LAPACK_MIN_ORDER:
            return native_rule(ctx, *args, **params)
        if len(aval.shape) == 2:
            return lapack_rule(ctx, *args, **params)

        def looped(*xs):
            batch = xs[0].shape[:-2]
            flat = tuple(x.reshape((-1,) + x.shape[len(batch):]) for x in xs)
            out = lax.map(lambda ms: prim.bind(*ms, **params), flat)
            return out.reshape(batch + out.shape[1:])

        return mlir.lower_fun(looped, multiple_results=False)(ctx, *args)

    return lowering
