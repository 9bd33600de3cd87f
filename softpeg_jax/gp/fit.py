"""Fitting GP hyperparameters on masked buffers: penalised marginal likelihood, restarts.

One GP per output, ARD SE kernel, hyperparameters in log space; the loss is the
negative log marginal likelihood of the valid rows plus the MATLAB PILCO
"curb" penalty on lengthscales and signal-to-noise ratio; a noise floor;
restarts in parallel, the best kept by value. :func:`fit_gp` on an all-masked
buffer returns the prior GP with the default hyperparameters in unit scale
(lengthscales 1, signal_var 1, noise_var = init_noise_std² + noise_floor,
y_mean 0), no error.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..checks import check_count, check_flag, check_real, warn_float32
from .regression import GPHyperparams, GPModel, make_gp_model, nlml, validate_gp_data
from .sparse import SparseGPConfig, select_inducing, sparse_gp_model, sparse_nlml

__all__ = ["GPFitConfig", "GPFitInfo", "fit_gp", "fit_gp_core", "masked_mean_std", "run_optimiser"]


@dataclass(frozen=True)
class GPFitConfig:
    """Static configuration of :func:`fit_gp`.

    n_restarts: total restarts per output (>= 1); restart 0 starts from the
      default (ℓ = input std, s = target std, σ = init_noise_std·target std),
      the others from the default perturbed by ``init_spread·N(0, 1)`` in log space.
    n_steps: fixed optimiser iteration budget. learning_rate: Adam step size
      (ignored by L-BFGS, which uses a zoom line search).
    optimiser: 'adam' | 'lbfgs'.
    noise_floor: additive noise-variance floor (normalised target units).
    ls_ratio, snr_max, penalty_power: the MATLAB PILCO "curb" penalty
      ``Σ_d ((log ℓ_d − log std_d)/log ls_ratio)^p + ((log s − log σ)/log snr_max)^p``.
    normalise_inputs / normalise_targets: z-score with masked statistics.
    sparse: None (exact GP, O(N³) per fit step, a model of N rows) or a
      :class:`~softpeg_jax.gp.sparse.SparseGPConfig`: VFE or FITC with M
      inducing inputs drawn from the valid rows at each fit; the loss is the
      sparse objective (O(N M²)) and the model has M rows.
    """

    n_restarts: int = 3
    n_steps: int = 200
    learning_rate: float = 0.05
    optimiser: str = "adam"
    noise_floor: float = 1e-6
    init_noise_std: float = 0.1
    init_spread: float = 0.5
    ls_ratio: float = 100.0
    snr_max: float = 1000.0
    penalty_power: int = 30
    normalise_inputs: bool = True
    normalise_targets: bool = True
    sparse: Optional[SparseGPConfig] = None

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        put("n_restarts", check_count("GPFitConfig.n_restarts", self.n_restarts))
        put("n_steps", check_count("GPFitConfig.n_steps", self.n_steps, 0))
        if self.optimiser not in ("adam", "lbfgs"):
            raise ValueError(f"GPFitConfig.optimiser must be 'adam' or 'lbfgs', got {self.optimiser!r}")
        put("learning_rate", check_real("GPFitConfig.learning_rate", self.learning_rate, low=0))
        put("noise_floor", check_real("GPFitConfig.noise_floor", self.noise_floor, low=0, strict=False))
        put("init_noise_std", check_real("GPFitConfig.init_noise_std", self.init_noise_std, low=0))
        put("init_spread", check_real("GPFitConfig.init_spread", self.init_spread, low=0, strict=False))
        put("ls_ratio", check_real("GPFitConfig.ls_ratio", self.ls_ratio, low=1))
        put("snr_max", check_real("GPFitConfig.snr_max", self.snr_max, low=1))
        put("penalty_power", check_count("GPFitConfig.penalty_power", self.penalty_power, 2))
        if self.penalty_power % 2:
            raise ValueError(f"GPFitConfig.penalty_power must be even, got {self.penalty_power}")
        for name in ("normalise_inputs", "normalise_targets"):
            put(name, check_flag(f"GPFitConfig.{name}", getattr(self, name)))
        if self.sparse is not None and not isinstance(self.sparse, SparseGPConfig):
            raise ValueError(f"GPFitConfig.sparse must be a SparseGPConfig or None, got {type(self.sparse).__name__}")

    @property
    def model_rows(self) -> Optional[int]:
        """Rows of the fitted model: M for a sparse GP, None for the exact one (the data's N)."""
        return None if self.sparse is None else self.sparse.n_inducing


class GPFitInfo(NamedTuple):
    """Diagnostics of :func:`fit_gp`.

    nlml: (E,) negative log marginal likelihood (normalised units, no penalty)
      of the chosen restart; loss: (E,) penalised objective of the chosen
      restart; restart_losses: (R, E) final penalised objective of every
      restart (+inf where non-finite); best_restart: (E,) int index;
      hyperparams: GPHyperparams of the chosen restart (normalised units);
      lengthscales (E, D), signal_var (E,), noise_var (E,): raw units;
      x_mean, x_std (D,), y_mean, y_std (E,): normalisation statistics.
    """

    nlml: jnp.ndarray
    loss: jnp.ndarray
    restart_losses: jnp.ndarray
    best_restart: jnp.ndarray
    hyperparams: GPHyperparams
    lengthscales: jnp.ndarray
    signal_var: jnp.ndarray
    noise_var: jnp.ndarray
    x_mean: jnp.ndarray
    x_std: jnp.ndarray
    y_mean: jnp.ndarray
    y_std: jnp.ndarray


def masked_mean_std(A, mask):
    """Column mean and sample std (ddof=1) over valid rows.

    Returns mean (·,), std (·,); with < 2 valid rows or a (near-)constant
    column the std is 1 (no scaling), with 0 valid rows the mean is 0.
    """
    w = mask.astype(A.dtype)[:, None]
    n = jnp.sum(w)
    mean = jnp.sum(w * A, axis=0) / jnp.maximum(n, 1.0)
    var = jnp.sum(w * (A - mean) ** 2, axis=0) / jnp.maximum(n - 1.0, 1.0)
    tiny = 1e-12 if A.dtype == jnp.float64 else 1e-6
    std = jnp.sqrt(var)
    ok = (n > 1.5) & (std > tiny * jnp.maximum(1.0, jnp.abs(mean)))
    return mean, jnp.where(ok, std, 1.0)


def run_optimiser(loss_fn, params0, n_steps, optimiser, learning_rate):
    """Minimise ``loss_fn`` from ``params0`` for a fixed budget (lax.scan).

    Non-finite gradients/values skip the update (params and state unchanged).
    Returns (best params seen, best value seen, values (n_steps + 1,)): the
    value at ``params0`` and after each update. Best is by value, the final
    params included.

    The scan runs ``n_steps + 1`` value-and-gradient steps, the last without an
    update, so the program holds one copy of ``loss_fn`` (its forward and
    backward pass) rather than that plus a separate forward evaluation of the
    final params: a smaller program to compile, for one gradient more.
    """
    if optimiser == "adam":
        opt = optax.adam(learning_rate)
        vg = jax.value_and_grad(loss_fn)

        def vg_state(p, state):
            return vg(p)

        def update(g, state, p, value):
            return opt.update(g, state, p)
    else:
        opt = optax.lbfgs()
        vgs = optax.value_and_grad_from_state(loss_fn)

        def vg_state(p, state):
            return vgs(p, state=state)

        def update(g, state, p, value):
            return opt.update(g, state, p, value=value, grad=g, value_fn=loss_fn)

    def finite_tree(t):
        leaves = jax.tree_util.tree_leaves(t)
        return jnp.all(jnp.stack([jnp.all(jnp.isfinite(l)) for l in leaves]))

    def select(c, a, b):
        return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)

    state0 = opt.init(params0)
    inf = jnp.asarray(jnp.inf, jnp.result_type(*jax.tree_util.tree_leaves(params0)))

    def updated(p, state, g, v):
        ok = jnp.isfinite(v) & finite_tree(g)
        g_safe = jax.tree_util.tree_map(lambda x: jnp.where(ok, x, 0.0), g)
        upd, new_state = update(g_safe, state, p, jnp.where(ok, v, 0.0))
        new_p = optax.apply_updates(p, upd)
        ok = ok & finite_tree(new_p)
        return select(ok, new_p, p), select(ok, new_state, state)

    def step(carry, last):
        p, state, best_p, best_v = carry
        v, g = vg_state(p, state)
        better = jnp.isfinite(v) & (v < best_v)
        best_p = select(better, p, best_p)
        best_v = jnp.where(better, v, best_v)
        # the last step only scores: no update (nor L-BFGS's line search). `last` is
        # the scan's own input, never batched, so this stays a branch under vmap
        p, state = jax.lax.cond(last, lambda: (p, state), lambda: updated(p, state, g, v))
        return (p, state, best_p, best_v), v

    (_, _, best_p, best_v), values = jax.lax.scan(
        step, (params0, state0, params0, inf), jnp.arange(n_steps + 1) == n_steps)
    return best_p, best_v, values


class _Scaled(NamedTuple):
    """The data as the fit sees it: masked, then z-scored where configured."""

    Xs: jnp.ndarray  # (N, D) inputs, masked rows 0
    Ys: jnp.ndarray  # (N, E) targets, masked rows 0
    Xn: jnp.ndarray  # (N, D) scaled inputs
    Yn: jnp.ndarray  # (N, E) scaled targets
    x_mean: jnp.ndarray  # (D,) masked statistics of the data
    x_std: jnp.ndarray
    y_mean: jnp.ndarray  # (E,)
    y_std: jnp.ndarray
    x_shift: jnp.ndarray  # (D,) what was subtracted and divided by (0 / 1 if not normalised)
    x_scale: jnp.ndarray
    y_shift: jnp.ndarray  # (E,)
    y_scale: jnp.ndarray


def _scale_data(X, Y, mask, config: GPFitConfig) -> _Scaled:
    Xs = jnp.where(mask[:, None], X, 0.0)
    Ys = jnp.where(mask[:, None], Y, 0.0)
    x_mean, x_std = masked_mean_std(Xs, mask)
    y_mean, y_std = masked_mean_std(Ys, mask)
    if not config.normalise_inputs:
        x_shift, x_scale = jnp.zeros_like(x_mean), jnp.ones_like(x_std)
    else:
        x_shift, x_scale = x_mean, x_std
    if not config.normalise_targets:
        y_shift, y_scale = jnp.zeros_like(y_mean), jnp.ones_like(y_std)
    else:
        y_shift, y_scale = y_mean, y_std
    Xn = jnp.where(mask[:, None], (Xs - x_shift) / x_scale, 0.0)
    Yn = jnp.where(mask[:, None], (Ys - y_shift) / y_scale, 0.0)
    return _Scaled(Xs, Ys, Xn, Yn, x_mean, x_std, y_mean, y_std, x_shift, x_scale, y_shift, y_scale)


def _initial_hyperparams(key, log_ref_x, log_ref_y, config: GPFitConfig, dtype):
    """(default (E, ...), restarts (R, E, ...)): restart 0 is the default itself,
    the others it plus ``init_spread`` · N(0, 1) in log space."""
    E, D = log_ref_y.shape[0], log_ref_x.shape[0]
    R = config.n_restarts
    default = GPHyperparams(
        jnp.broadcast_to(log_ref_x, (E, D)),
        log_ref_y,
        log_ref_y + jnp.log(jnp.asarray(config.init_noise_std, dtype)),
    )
    k1, k2, k3 = jax.random.split(key, 3)
    spread = jnp.asarray(config.init_spread, dtype)
    pert = GPHyperparams(
        spread * jax.random.normal(k1, (R, E, D), dtype),
        spread * jax.random.normal(k2, (R, E), dtype),
        spread * jax.random.normal(k3, (R, E), dtype),
    )
    pert = jax.tree_util.tree_map(lambda a: a.at[0].set(0.0), pert)
    return default, jax.tree_util.tree_map(lambda d, e: d[None] + e, default, pert)


def _best_restart(best_h, best_v, default, mask):
    """Per output the restart of lowest loss (R, E) → (E, ...); the default
    where every restart is non-finite or there is no data (the prior GP)."""
    E = best_v.shape[1]
    r_best = jnp.argmin(best_v, axis=0)  # (E,)
    h = jax.tree_util.tree_map(lambda a: jnp.take_along_axis(
        a, r_best.reshape((1, E) + (1,) * (a.ndim - 2)), axis=0)[0], best_h)
    all_bad = ~jnp.isfinite(jnp.min(best_v, axis=0)) | ~jnp.any(mask)
    h = jax.tree_util.tree_map(
        lambda a, d: jnp.where(all_bad.reshape((E,) + (1,) * (a.ndim - 1)), d, a), h, default
    )
    return h, r_best


def fit_gp_core(key, X, Y, mask, config: GPFitConfig):
    """:func:`fit_gp` without its argument checks (traceable: for callers that vmap
    or jit the fit themselves and have checked their inputs)."""
    dtype = jnp.result_type(X, Y)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.float32
    mask = jnp.asarray(mask, bool)
    d = _scale_data(jnp.asarray(X, dtype), jnp.asarray(Y, dtype), mask, config)
    # std of the (normalised) data the fit sees: reference scale for init + curb
    log_ref_x = jnp.log(d.x_std / d.x_scale)  # (D,): 0 when normalised
    log_ref_y = jnp.log(d.y_std / d.y_scale)  # (E,)
    floor = jnp.asarray(config.noise_floor, dtype)
    p = config.penalty_power
    sp = config.sparse
    if sp is None:
        objective = lambda y, ell, sf2, sn2: nlml(d.Xn, y, mask, ell, sf2, sn2)  # noqa: E731
    else:
        key, k_z = jax.random.split(key)
        Z, z_mask = select_inducing(k_z, d.Xs, mask, sp.n_inducing)
        Zn = jnp.where(z_mask[:, None], (Z - d.x_shift) / d.x_scale, 0.0)
        objective = lambda y, ell, sf2, sn2: sparse_nlml(  # noqa: E731
            d.Xn, y, mask, Zn, z_mask, ell, sf2, sn2, sp.method, sp.jitter)

    def loss(h: GPHyperparams, y):
        sn2 = jnp.exp(2 * h.log_noise_std) + floor
        val = objective(y, jnp.exp(h.log_lengthscales), jnp.exp(2 * h.log_signal_std), sn2)
        pen = jnp.sum(((h.log_lengthscales - log_ref_x) / np.log(config.ls_ratio)) ** p)
        pen = pen + ((h.log_signal_std - 0.5 * jnp.log(sn2)) / np.log(config.snr_max)) ** p
        return val + pen

    def fit_one(h0, y):
        best, best_v, _ = run_optimiser(lambda h: loss(h, y), h0, config.n_steps, config.optimiser,
                                        config.learning_rate)
        return best, best_v

    default, h0 = _initial_hyperparams(key, log_ref_x, log_ref_y, config, dtype)
    best_h, best_v = jax.vmap(jax.vmap(fit_one, in_axes=(0, 1)), in_axes=(0, None))(h0, d.Yn)
    best_v = jnp.where(jnp.isfinite(best_v), best_v, jnp.inf)  # (R, E)
    h, r_best = _best_restart(best_h, best_v, default, mask)

    ell_n = jnp.exp(h.log_lengthscales)
    sf2_n = jnp.exp(2 * h.log_signal_std)
    sn2_n = jnp.exp(2 * h.log_noise_std) + floor
    final_nlml = jax.vmap(lambda e, s_, n_, y: objective(y, e, s_, n_), in_axes=(0, 0, 0, 1))(
        ell_n, sf2_n, sn2_n, d.Yn
    )
    ell = ell_n * d.x_scale[None, :]
    sf2 = sf2_n * d.y_scale**2
    sn2 = sn2_n * d.y_scale**2
    if sp is None:
        model = make_gp_model(d.Xs, d.Ys, mask, ell, sf2, sn2, d.y_shift)
    else:
        model = sparse_gp_model(d.Xs, d.Ys, mask, Z, z_mask, ell, sf2, sn2, d.y_shift, sp.method, sp.jitter)
    info = GPFitInfo(final_nlml, jnp.min(best_v, axis=0), best_v, r_best, h, ell, sf2, sn2,
                     d.x_mean, d.x_std, d.y_mean, d.y_std)
    return model, info


_fit_gp_jit = jax.jit(fit_gp_core, static_argnames=("config",))


def fit_gp(key, X, Y, mask, config: GPFitConfig = GPFitConfig()) -> Tuple[GPModel, GPFitInfo]:
    """Fit E independent SE-ARD GPs by penalised marginal likelihood (jittable, vmappable).

    Inputs/targets are z-scored with masked statistics, the penalised NLML is
    minimised with optax for a fixed budget, vmapped over outputs and restarts;
    per output the restart with the lowest final (best-seen) loss *by value*
    is kept (non-finite restarts are never chosen).

    Args:
      key: PRNG key (random restarts). X: (N, D) inputs. Y: (N, E) targets.
      mask: (N,) bool valid rows. config: static :class:`GPFitConfig`.
    Returns:
      (GPModel in raw units: lengthscales × x_std, signal/noise var × y_std²,
      y_mean = masked target mean; GPFitInfo). With ``config.sparse`` the
      model's rows are the M inducing inputs (:mod:`softpeg_jax.gp.sparse`)
      and ``GPFitInfo.nlml`` is the sparse objective.
    A single valid row runs (its std falls back to 1), but its centred target
    is 0, which tells the marginal likelihood nothing of the signal's scale:
    the fit shrinks signal and noise variance towards the floor (1e-5 to
    1e-7 of the raw units in two cases tried, so the model is confident
    everywhere). Fit on a few rows at least. An
    all-masked buffer gives the prior GP described in the module docstring.
    Raises ValueError (Python boundary) on bad shapes, non-bool mask, or
    non-finite valid rows.

    Precision: computes in the dtype of X and Y; without ``jax_enable_x64``
    that is float32 and a warning says so once (enable float64 with
    ``jax.config.update("jax_enable_x64", True)`` before creating arrays).
    The first call per shape and config compiles (seconds);
    ``jax.config.update("jax_compilation_cache_dir", path)`` keeps compiled
    programs across processes. JAX runs asynchronously: time a call with
    ``jax.block_until_ready(fit_gp(...))``.
    """
    validate_gp_data(X, Y, mask)
    warn_float32("fit_gp", X, Y)
    return _fit_gp_jit(key, X, Y, mask, config)
