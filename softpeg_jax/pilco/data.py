"""PILCO's data and guards, as pure functions: the fixed-capacity transition buffer,
the normalised coordinates, the start Gaussian observed in the data, and the GP fit
and policy optimisation that keep their previous result where they turn non-finite.

Used by the generic learner (:mod:`softpeg_jax.pilco.learner`) and the peg-in-hole
trainer (:mod:`softpeg_jax.trainer.train`).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp

from ..gp.fit import GPFitConfig, fit_gp, masked_mean_std
from ..gp.regression import GPModel
from .optimise import PolicyOptConfig, optimise_policy


def tree_where(pred, a: Any, b: Any) -> Any:
    """Leafwise ``jnp.where(pred, a, b)`` of two pytrees of one structure."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def all_finite(tree: Any) -> jax.Array:
    """() bool: every entry of every leaf of ``tree`` is finite."""
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


class Buffer(NamedTuple):
    """Fixed-capacity transition data (C rows).

    inputs (C, D + F): GP inputs [x_t, u_t] in raw units; targets (C, D):
    x_{t+1} − x_t; mask (C,) bool: valid rows (invalid rows hold zeros).
    """

    inputs: jax.Array
    targets: jax.Array
    mask: jax.Array


def empty_buffer(capacity: int, state_dim: int, action_dim: int, dtype=None) -> Buffer:
    """An all-masked :class:`Buffer` of ``capacity`` rows (dtype: JAX's default float)."""
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    return Buffer(jnp.zeros((capacity, state_dim + action_dim), dtype),
                  jnp.zeros((capacity, state_dim), dtype), jnp.zeros((capacity,), bool))


def buffer_add(buffer: Buffer, states, actions, start, valid=None):
    """Write one rollout's T transitions into rows ``start .. start+T-1``.

    Args:
      buffer: the :class:`Buffer` (C rows). states: (T+1, D) x_0..x_T (raw
        units). actions: (T, F) u_0..u_{T-1}. start: () int row offset
        (traced is fine; ``start + T <= C`` is the caller's to keep: beyond it
        ``dynamic_update_slice`` clamps). valid: optional (T,) bool, False for
        transitions to leave out (e.g. after an episode ended).
    Returns:
      (Buffer, finite ()): the buffer with rows ``[x_t, u_t] -> x_{t+1} − x_t``
      written (non-finite or invalid rows zeroed and masked), and whether every
      transition was finite.
    """
    rows_in = jnp.concatenate([states[:-1], actions], axis=-1)  # (T, D+F)
    rows_out = states[1:] - states[:-1]  # (T, D)
    finite = jnp.all(jnp.isfinite(rows_in), -1) & jnp.all(jnp.isfinite(rows_out), -1)
    keep = finite if valid is None else finite & valid
    zero = jnp.zeros((), jnp.result_type(start))
    inputs = jax.lax.dynamic_update_slice(buffer.inputs, jnp.where(keep[:, None], rows_in, 0.0), (start, zero))
    targets = jax.lax.dynamic_update_slice(buffer.targets, jnp.where(keep[:, None], rows_out, 0.0), (start, zero))
    mask = jax.lax.dynamic_update_slice(buffer.mask, keep, (start,))
    return Buffer(inputs, targets, mask), jnp.all(finite)


class Normaliser(NamedTuple):
    """The state coordinates PILCO runs in: x̃ = (x − shift) / scale; both (D,)."""

    shift: jax.Array
    scale: jax.Array


def fit_normaliser(buffer: Buffer, shift, angle_idx=()) -> Normaliser:
    """:class:`Normaliser` with the given ``shift`` (D,) and scale = the masked
    std of the buffer's states (1 where that is not finite or not > 0, and on
    ``angle_idx``, whose shift is set to 0: angles stay in radians)."""
    D = buffer.targets.shape[1]
    _, std = masked_mean_std(buffer.inputs[:, :D], buffer.mask)
    scale = jnp.where(jnp.isfinite(std) & (std > 0), std, 1.0)
    shift = jnp.asarray(shift, scale.dtype)
    if angle_idx:
        idx = jnp.asarray(angle_idx)
        scale = scale.at[idx].set(1.0)
        shift = shift.at[idx].set(0.0)
    return Normaliser(shift, scale)


def normalise_data(buffer: Buffer, norm: Normaliser):
    """GP training data in normalised coordinates: X (C, D + F) = [x̃, u] (masked
    rows 0), Y (C, D) = Δx / scale."""
    D = buffer.targets.shape[1]
    x = (buffer.inputs[:, :D] - norm.shift) / norm.scale
    X = jnp.concatenate([x, buffer.inputs[:, D:]], axis=-1)
    return jnp.where(buffer.mask[:, None], X, 0.0), buffer.targets / norm.scale


def normalise_task(norm: Normaliser, m0, s0, target, weights, n_extra: int = 0):
    """m0 (D,), S0 (D, D), the reward's target and weights in normalised coordinates.

    The reward's input is z = [x, e] with ``n_extra`` trailing dims e that are
    not normalised (the sine and cosine features of a
    :class:`~softpeg_jax.gp.trig.TrigInputs`): target (D + n_extra,) ->
    (target − shift_z) / scale_z, weights (D + n_extra,) -> W·scale_z² or
    (D + n_extra, D + n_extra) -> W ∘ scale_z scale_zᵀ, with shift_z = [shift, 0],
    scale_z = [scale, 1]. Returns (m̃0, S̃0, target̃, W̃).
    """
    shift, scale = norm.shift, norm.scale
    if n_extra:
        shift = jnp.concatenate([shift, jnp.zeros((n_extra,), shift.dtype)])
        scale = jnp.concatenate([scale, jnp.ones((n_extra,), scale.dtype)])
    weights = jnp.asarray(weights)
    w = weights * scale**2 if weights.ndim == 1 else weights * jnp.outer(scale, scale)
    return ((m0 - norm.shift) / norm.scale, s0 / jnp.outer(norm.scale, norm.scale), (target - shift) / scale, w)


def start_gaussian(starts, valid, min_std):
    """N(m0, S0) of observed start states: their mean and (population) variance, floored.

    Args:
      starts: (K, D) start states, raw units. valid: (K,) bool, the ones to use.
      min_std: (D,) floor of the standard deviation (with one start, or
        identical ones, the spread is the floor).
    Returns:
      (m0 (D,), S0 (D, D) diagonal); m0 = 0 and S0 = diag(min_std²) with no valid start.
    """
    starts = jnp.asarray(starts)
    w = jnp.asarray(valid, bool).astype(starts.dtype)[:, None]
    n = jnp.maximum(jnp.sum(w), 1.0)
    mean = jnp.sum(w * starts, axis=0) / n
    var = jnp.sum(w * (starts - mean) ** 2, axis=0) / n
    return mean, jnp.diag(jnp.maximum(var, jnp.asarray(min_std, starts.dtype) ** 2))


def observed_start(buffer: Buffer, horizon: int, n_rollouts, min_std):
    """:func:`start_gaussian` of the states where the buffer's rollouts began.

    Rollout k (< ``n_rollouts``, traced is fine) wrote rows ``k·horizon ..``,
    so its start state is ``buffer.inputs[k·horizon, :D]``; a masked row (a
    non-finite first transition) is left out.

    Args:
      buffer: the :class:`Buffer` (C rows, C a multiple of ``horizon``).
      horizon: T, the rows each rollout wrote (static int).
      n_rollouts: () int, the rollouts recorded so far.
      min_std: (D,) floor of the standard deviation.
    Returns: (m0 (D,), S0 (D, D)).
    """
    D = buffer.targets.shape[1]
    k = jnp.arange(buffer.mask.shape[0] // horizon)
    return start_gaussian(buffer.inputs[k * horizon, :D], buffer.mask[k * horizon] & (k < n_rollouts), min_std)


def guarded_fit(key, X, Y, mask, config: GPFitConfig = GPFitConfig(), previous: Optional[GPModel] = None):
    """:func:`~softpeg_jax.gp.fit_gp` that keeps ``previous`` where the fit is not finite.

    Returns (GPModel, ok ()): ok is False where the fitted model's β or
    (K + σ²I)⁻¹ have a NaN/inf; then the model is ``previous`` (if given; it
    must have the new model's shapes) or the non-finite fit (flagged).
    """
    model = fit_gp(key, X, Y, mask, config)[0]
    ok = all_finite(model.beta) & all_finite(model.iK)
    if previous is not None:
        model = tree_where(ok, model, previous)
    return model, ok


def guarded_improve(key, gp_model: GPModel, spec, m0, s0, target, weights,
                    config: PolicyOptConfig, previous_params, restarts=None, inputs=None):
    """:func:`~softpeg_jax.pilco.optimise_policy` that keeps ``previous_params``
    where the optimisation is not finite (they also warm-start restart 0).

    Returns (params, predicted (), ok ()): ok = the best J(θ), every
    parameter and the model's β are finite; where not ok, params are
    ``previous_params``. ``restarts``, ``inputs``: as :func:`optimise_policy`.
    """
    extra = {}
    if restarts is not None:
        extra["restarts"] = restarts
    if inputs is not None:
        extra["inputs"] = inputs
    params, info = optimise_policy(key, gp_model, spec, m0, s0, target, weights, config,
                                   init_params=previous_params, **extra)
    predicted = jnp.asarray(info.best_return, jnp.result_type(m0))
    ok = jnp.isfinite(predicted) & all_finite(params) & all_finite(gp_model.beta)
    return tree_where(ok, params, previous_params), predicted, ok
