"""Model-free baselines (brax PPO and SAC) on the learned primitives, and their
comparison with PILCO in environment steps and robot time.

``softpeg baseline`` (:mod:`softpeg_jax.baseline.cli`) trains several seeds
of one algorithm on one primitive and variant; ``python -m
sweeps.baseline_comparison`` puts baseline folders and a PILCO sweep on one
figure and table. brax's agents need :func:`compat.patch_brax_training` on
JAX >= 0.10 (applied by :func:`train.train_baseline`).
"""

from softpeg_jax.baseline.compare import comparison_rows, comparison_table, mean_curve, pilco_marks, steps_to_success
from softpeg_jax.baseline.train import ALGOS, BaselineConfig, BaselineCurve, load_baseline_policy, train_baseline

__all__ = ["ALGOS", "BaselineConfig", "BaselineCurve", "comparison_rows", "comparison_table",
           "load_baseline_policy", "mean_curve", "pilco_marks", "steps_to_success", "train_baseline"]
