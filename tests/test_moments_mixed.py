"""Low-precision cross pairs in moment matching (``cross_pair_dtype``) against float64.

'float64' evaluates the same fused form as 'float32' at full precision, so it
must equal the default path to rounding; 'float32' must stay within about
1e-6 of it, also for an ill-conditioned GP (tiny noise, duplicated inputs),
and the policy gradient of the expected return must barely move.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softpeg_jax.gp import make_gp_model, moment_match
from softpeg_jax.pilco.optimise import PolicyOptConfig
from softpeg_jax.pilco.rollout import expected_return_core
from softpeg_jax.policy import PolicySpec, init_policy
from softpeg_jax.sweep import SweepConfig
from tests.test_moments import random_problem


def _model(seed, N, D, E, mask_frac, noise=None, duplicate=False):
    X, Y, mask, ell, sf2, sn2, m, s, y_mean = random_problem(seed, N, D, E, mask_frac)
    if duplicate:  # pairs of identical inputs with different targets
        X[1::2] = X[0::2][: len(X[1::2])]
        mask[:] = True
    if noise is not None:
        sn2 = np.full(E, noise)
    return make_gp_model(X, Y, mask, ell, sf2, sn2, y_mean), jnp.asarray(m), jnp.asarray(s)


def _moments(model, m, s, dtype):
    return moment_match(model.X, model.mask, model.beta, model.lengthscales, model.signal_var, m, s,
                        iK=model.iK, cross_pair_dtype=dtype)


def _abs_scale(model, m, s):
    """|β_a|ᵀ Q_ab |β_b| (E, E): the size of the sums that the cross pairs round."""
    mean, cov, _ = moment_match(model.X, model.mask, jnp.abs(model.beta), model.lengthscales,
                                model.signal_var, m, s)
    return np.asarray(cov) + np.outer(np.asarray(mean), np.asarray(mean))


@pytest.mark.parametrize("case", [
    dict(seed=0, N=60, D=8, E=6, mask_frac=0.3),  # full-dim sizes, garbage in masked rows
    dict(seed=1, N=60, D=8, E=6, mask_frac=0.0),
    dict(seed=2, N=60, D=8, E=6, mask_frac=0.0, noise=1e-7, duplicate=True),  # ill-conditioned
])
def test_cross_pairs_in_float32_match_float64(case):
    model, m, s = _model(**case)
    ref = _moments(model, m, s, None)
    fused64 = _moments(model, m, s, "float64")
    low = _moments(model, m, s, "float32")
    mean, cov, io = (np.asarray(a) for a in ref)
    off = ~np.eye(6, dtype=bool)
    scale = _abs_scale(model, m, s)
    # mean and io never use the pairs; the diagonal of cov is computed in float64
    for got in (fused64, low):
        np.testing.assert_array_equal(np.asarray(got[0]), mean)
        np.testing.assert_array_equal(np.asarray(got[2]), io)
        np.testing.assert_array_equal(np.diag(np.asarray(got[1])), np.diag(cov))
    # rounding of the sums relative to their size: float64 ~1e-16, float32 ~1e-7
    assert np.max(np.abs(np.asarray(fused64[1]) - cov)[off] / scale[off]) < 1e-13
    assert np.max(np.abs(np.asarray(low[1]) - cov)[off] / scale[off]) < 1e-6
    if "noise" not in case:  # well-posed GP: correlations off by < 5e-5 (about 7e-6 seen)
        sd = np.sqrt(np.diag(cov))
        corr_err = np.abs(np.asarray(low[1]) - cov) / np.outer(sd, sd)
        assert np.max(corr_err) < 5e-5, np.max(corr_err)
        assert np.all(np.linalg.eigvalsh(np.asarray(low[1])) > 0)


def test_expected_return_and_its_gradient_with_float32_cross_pairs():
    model, m, s = _model(seed=3, N=50, D=4, E=3, mask_frac=0.2)  # 3 states + 1 action: 3 cross pairs
    D, F = 3, 1
    spec = PolicySpec(kind="rbf", state_dim=D, action_dim=F, n_basis=5, u_max=(1.0,))
    params = init_policy(jax.random.PRNGKey(0), spec, m[:D], s[:D, :D])
    target, weights = jnp.zeros(D), jnp.eye(D)

    def value_and_grad(dtype):
        f = lambda p: expected_return_core(model, spec, p, m[:D], s[:D, :D], 4, target, weights,  # noqa: E731
                                           False, dtype)
        return jax.jit(jax.value_and_grad(f))(params)

    (j64, g64), (j32, g32) = value_and_grad(None), value_and_grad("float32")
    assert abs(float(j32) - float(j64)) <= 1e-5 * abs(float(j64))
    for a, b in zip(jax.tree_util.tree_leaves(g64), jax.tree_util.tree_leaves(g32)):
        a, b = np.asarray(a), np.asarray(b)
        assert np.linalg.norm(b - a) <= 1e-3 * np.linalg.norm(a) + 1e-9


def test_unknown_cross_pair_dtype_is_a_clear_error():
    model, m, s = _model(seed=1, N=10, D=3, E=2, mask_frac=0.0)
    with pytest.raises(ValueError, match="cross_pair_dtype"):
        _moments(model, m, s, "float16")
    with pytest.raises(ValueError, match="cross_pair_dtype"):
        PolicyOptConfig(cross_pair_dtype="bfloat16")
    with pytest.raises(ValueError, match="cross_pair_dtype"):
        SweepConfig(cross_pair_dtype="half")
    assert SweepConfig(cross_pair_dtype="float32").train_config("fit", "full").opt.cross_pair_dtype == "float32"


def test_sweep_cli_sets_the_cross_pair_precision():
    from softpeg_jax.cli import build_parser
    from softpeg_jax.sweep_cli import config_from_args

    args = build_parser().parse_args(["sweep", "--out", "x", "--cross-pair-dtype", "float32"])
    assert config_from_args(args).cross_pair_dtype == "float32"
    assert config_from_args(build_parser().parse_args(["sweep", "--out", "x"])).cross_pair_dtype is None
