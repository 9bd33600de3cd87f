"""Gaussian-process kernels, masked regression and exact moment matching."""

from .kernels import default_jitter, masked_gram, scaled_sq_dist, se_kernel, spd_inverse, symmetrise
from . import pair_sums
from .moments import gp_moments, moment_match, predict_moments
from .regression import (
    GPFitConfig,
    GPFitInfo,
    GPHyperparams,
    GPModel,
    fit_gp,
    make_gp_model,
    masked_mean_std,
    nlml,
    predict,
    validate_gp_data,
)

__all__ = [
    "GPModel",
    "GPHyperparams",
    "GPFitConfig",
    "GPFitInfo",
    "make_gp_model",
    "predict",
    "predict_moments",
    "gp_moments",
    "moment_match",
    "fit_gp",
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
