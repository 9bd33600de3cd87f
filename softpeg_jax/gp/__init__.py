"""Gaussian-process kernels, masked regression and exact moment matching.

Depends on jax, optax and numpy only. Kernels compute in their inputs' dtype:
enable float64 with ``jax.config.update("jax_enable_x64", True)`` (a warning
says so once when they run in float32).
"""

from .kernels import default_jitter, masked_gram, scaled_sq_dist, se_kernel, spd_inverse, symmetrise
from . import pair_sums
from .moments import gp_moments, moment_match, predict_moments
from .trig import TrigInputs, trig_features, trig_moments
from .fit import GPFitConfig, GPFitInfo, fit_gp, masked_mean_std
from .regression import GPHyperparams, GPModel, make_gp_model, nlml, predict, validate_gp_data
from .sparse import SparseGPConfig, select_inducing, sparse_gp_model, sparse_nlml

__all__ = [
    "pair_sums",
    "GPModel",
    "GPHyperparams",
    "GPFitConfig",
    "GPFitInfo",
    "make_gp_model",
    "predict",
    "predict_moments",
    "gp_moments",
    "moment_match",
    "TrigInputs",
    "trig_features",
    "trig_moments",
    "fit_gp",
    "SparseGPConfig",
    "sparse_gp_model",
    "sparse_nlml",
    "select_inducing",
    "nlml",
    "masked_mean_std",
    "validate_gp_data",
    "se_kernel",
    "scaled_sq_dist",
    "masked_gram",
    "default_jitter",
    "symmetrise",
    "spd_inverse",
]
