"""GP moment matching: Monte-Carlo checks, dense references, hard inputs, batching, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softpeg_jax.gp import gp_moments, make_gp_model, predict, predict_moments

N_MC = 100_000
N_SE = 5.0


def mc_assert(samples, analytic, name, n_se=N_SE, atol=1e-10):
    """samples: (n, ...) per-sample contributions whose mean estimates `analytic`."""
    samples = np.asarray(samples)
    est = samples.mean(0)
    se = samples.std(0, ddof=1) / np.sqrt(samples.shape[0])
    err = np.abs(est - np.asarray(analytic))
    bad = err > n_se * se + atol
    assert not bad.any(), f"{name}: max err/se {np.max(err / (se + 1e-300)):.2f}\nest={est}\nanalytic={analytic}\nse={se}"


def random_problem(seed, N, D, E, mask_frac=0.0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(N, D))
    Wf = rng.normal(size=(D, E))
    Y = np.sin(X @ Wf / np.sqrt(D)) + 0.3 * np.cos(X[:, :1] + np.arange(E)) + 0.05 * rng.normal(size=(N, E))
    mask = rng.uniform(size=N) >= mask_frac
    mask[0] = True
    X[~mask] = 1e6  # garbage in masked rows must not matter
    ell = rng.uniform(1.0, 2.5, size=(E, D)) * np.sqrt(D / 3.0)
    sf2 = rng.uniform(0.5, 2.0, size=E)
    sn2 = rng.uniform(0.005, 0.05, size=E)
    m = 0.3 * rng.normal(size=D)
    A = rng.normal(size=(D, D)) * 0.8 / np.sqrt(D)
    s = A @ A.T + 0.05 * np.eye(D)
    y_mean = rng.normal(size=E)
    return X, Y, mask, ell, sf2, sn2, m, s, y_mean


def mc_gp(model, m, s, seed, n=N_MC):
    rng = np.random.default_rng(seed + 1000)
    xs = rng.multivariate_normal(m, s, size=n)
    mu, var = jax.lax.map(lambda x: predict(model, x), jnp.asarray(xs), batch_size=5000)
    return xs, np.asarray(mu), np.asarray(var)


@pytest.mark.parametrize("seed,N,D,E,mask_frac", [(0, 40, 8, 6, 0.25), (1, 25, 3, 2, 0.0)])
def test_gp_moments_vs_monte_carlo(seed, N, D, E, mask_frac):
    X, Y, mask, ell, sf2, sn2, m, s, y_mean = random_problem(seed, N, D, E, mask_frac)
    model = make_gp_model(X, Y, mask, ell, sf2, sn2, y_mean)
    mean, cov, io = gp_moments(model, jnp.asarray(m), jnp.asarray(s))
    xs, mu, var = mc_gp(model, m, s, seed)
    mc_assert(mu, mean, "mean")
    c = mu - mu.mean(0)
    contrib = c[:, :, None] * c[:, None, :] + np.eye(E)[None] * var[:, :, None]
    mc_assert(contrib, cov, "cov (law of total variance)")
    xc = xs - xs.mean(0)
    g = np.einsum("ij,nj,ne->nie", np.linalg.inv(s), xc, c)  # Σ⁻¹ (x − x̄)(μ − μ̄)ᵀ
    mc_assert(g, io, "io = Σ⁻¹cov[x, f]")
    assert np.all(np.linalg.eigvalsh(np.asarray(cov)) > -1e-10)


def test_predict_moments_matches_model_path():
    X, Y, mask, ell, sf2, sn2, m, s, _ = random_problem(2, 25, 3, 2)
    a = predict_moments(X, Y, np.ones(25, bool), ell, sf2, sn2, m, s)
    b = gp_moments(make_gp_model(X, Y, np.ones(25, bool), ell, sf2, sn2), jnp.asarray(m), jnp.asarray(s))
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-14)


def test_zero_input_variance_equals_predict():
    X, Y, mask, ell, sf2, sn2, m, s, y_mean = random_problem(3, 40, 8, 6, 0.2)
    model = make_gp_model(X, Y, mask, ell, sf2, sn2, y_mean)
    mean, cov, io = gp_moments(model, jnp.asarray(m), jnp.zeros((8, 8)))
    mu, var = predict(model, jnp.asarray(m))
    np.testing.assert_allclose(mean, mu, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(cov, np.diag(var), atol=1e-10)
    # io at s -> 0 is the gradient of the posterior mean
    jac = jax.jacobian(lambda x: predict(model, x)[0])(jnp.asarray(m))
    np.testing.assert_allclose(io, jac.T, rtol=1e-8, atol=1e-10)


def test_masked_rows_do_not_matter():
    X, Y, mask, ell, sf2, sn2, m, s, y_mean = random_problem(4, 25, 3, 2, 0.3)
    full = gp_moments(make_gp_model(X, Y, mask, ell, sf2, sn2, y_mean), jnp.asarray(m), jnp.asarray(s))
    sub = gp_moments(make_gp_model(X[mask], Y[mask], np.ones(mask.sum(), bool), ell, sf2, sn2, y_mean),
                     jnp.asarray(m), jnp.asarray(s))
    for a, b in zip(full, sub):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------- hard inputs
_jit_moments = jax.jit(gp_moments)
_jit_grad = jax.jit(jax.grad(lambda model, m, s: jnp.sum(gp_moments(model, m, s)[0]) + jnp.sum(gp_moments(model, m, s)[1]), argnums=(1, 2)))


def _hard_case(kind):
    rng = np.random.default_rng(5)
    N, D, E = 10, 3, 2
    X = rng.normal(size=(N, D))
    Y = rng.normal(size=(N, E))
    mask = np.ones(N, bool)
    ell = np.ones((E, D))
    sf2 = np.ones(E)
    sn2 = np.full(E, 0.01)
    if kind == "duplicates":
        X[5:] = X[:5]
        sn2[:] = 1e-14
    elif kind == "near_zero_noise":
        sn2[:] = 1e-300
    elif kind == "tiny_lengthscale":
        ell[:] = 1e-3
    elif kind == "huge_lengthscale":
        ell[:] = 1e3
    elif kind == "single_row":
        mask[1:] = False
        X[1:] = np.nan
    elif kind == "all_masked":
        mask[:] = False
        X[:] = np.nan
        Y[:] = np.nan
    return X, Y, mask, ell, sf2, sn2


@pytest.mark.parametrize(
    "kind", ["duplicates", "near_zero_noise", "tiny_lengthscale", "huge_lengthscale", "single_row", "all_masked"]
)
def test_hard_inputs_are_finite(kind):
    X, Y, mask, ell, sf2, sn2 = _hard_case(kind)
    model = make_gp_model(X, Y, mask, ell, sf2, sn2, jnp.array([0.5, -1.0]))
    m = jnp.array([0.1, -0.2, 0.3])
    s = jnp.diag(jnp.array([0.2, 0.1, 0.3]))
    for out in _jit_moments(model, m, s) + _jit_grad(model, m, s) + predict(model, m):
        assert np.all(np.isfinite(out)), kind
    mean, cov, io = _jit_moments(model, m, s)
    if kind == "all_masked":  # defined behaviour: prior GP
        np.testing.assert_allclose(mean, [0.5, -1.0])
        np.testing.assert_allclose(cov, np.diag(sf2), atol=1e-14)
        np.testing.assert_allclose(io, 0.0)
    if kind == "single_row":  # dense reference for one point
        x0 = X[0]
        for a in range(2):
            lam = ell[a] ** 2
            q = sf2[a] / np.sqrt(np.linalg.det(np.diag(1 / lam) @ np.asarray(s) + np.eye(3))) * np.exp(
                -0.5 * (x0 - m) @ np.linalg.solve(np.asarray(s) + np.diag(lam), x0 - m))
            y_mean = [0.5, -1.0][a]
            beta = (Y[0, a] - y_mean) / (sf2[a] + sn2[a])
            np.testing.assert_allclose(mean[a], y_mean + beta * q, rtol=1e-6)


# ---------------------------------------------------------------- batching
def test_jit_and_vmap_over_sessions_match_unbatched():
    probs = [random_problem(10 + i, 25, 3, 2, 0.2) for i in range(3)]
    models = [make_gp_model(*p[:6], p[8]) for p in probs]
    ms = [jnp.asarray(p[6]) for p in probs]
    ss = [jnp.asarray(p[7]) for p in probs]
    batched_model = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *models)
    out_v = jax.jit(jax.vmap(gp_moments))(batched_model, jnp.stack(ms), jnp.stack(ss))
    for i in range(3):
        ref = gp_moments(models[i], ms[i], ss[i])
        jit = _jit_moments(models[i], ms[i], ss[i])
        for r, v, j in zip(ref, out_v, jit):
            np.testing.assert_allclose(v[i], r, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(j, r, rtol=1e-12, atol=1e-14)


# ---------------------------------------------------------------- validation
def _good():
    X, Y, mask, ell, sf2, sn2, m, s, _ = random_problem(6, 12, 3, 2)
    return dict(X=X, Y=Y, mask=np.ones(12, bool), lengthscales=ell, signal_var=sf2, noise_var=sn2, m=m, s=s)


@pytest.mark.parametrize(
    "field,value,msg",
    [
        ("Y", np.zeros((11, 2)), "Y must be"),
        ("mask", np.ones(12, bool)[:-1], "mask must have shape"),
        ("mask", np.ones(12), "mask must be boolean"),
        ("lengthscales", np.ones((2, 4)), "lengthscales must have shape"),
        ("lengthscales", -np.ones((2, 3)), "lengthscales must be strictly positive"),
        ("signal_var", np.array([1.0, 0.0]), "signal_var must be strictly positive"),
        ("noise_var", np.array([1.0, -1e-3]), "noise_var must be strictly positive"),
        ("noise_var", np.ones(3), "noise_var must have shape"),
        ("m", np.zeros(4), "m must have shape"),
        ("s", np.diag([1.0, -1.0, 1.0]), "not positive semi-definite"),
        ("s", np.array([[1.0, 0.5, 0], [0, 1.0, 0], [0, 0, 1.0]]), "not symmetric"),
        ("s", np.full((3, 3), np.nan), "NaN"),
        ("X", np.full((12, 3), np.inf), "X contains NaN or inf"),
    ],
)
def test_predict_moments_rejects_bad_input(field, value, msg):
    kw = _good()
    kw[field] = value
    with pytest.raises(ValueError, match=msg):
        predict_moments(**kw)


def _spd(rng, n, cond, batch=()):
    Q, _ = np.linalg.qr(rng.normal(size=batch + (n, n)))
    lam = np.geomspace(1.0, cond, n)
    return (Q * lam[..., None, :]) @ np.swapaxes(Q, -1, -2)


@pytest.mark.parametrize("n", [1, 2, 3, 8, 20])
def test_spd_inverse_matches_numpy_and_its_derivative_finite_differences(n):
    """The sweep inverse (n <= 16) and the Cholesky fallback (n = 20): values
    against NumPy to the conditioning's accuracy, batched, and the analytic JVP /
    VJP against central differences."""
    from jax.test_util import check_grads

    from softpeg_jax.gp.kernels import spd_inverse, symmetrise

    rng = np.random.default_rng(n)
    for cond in (1.0, 1e3, 1e8):
        A = _spd(rng, n, cond, batch=(4,))
        inv, hl = spd_inverse(jnp.asarray(A))
        ref = np.linalg.inv(A)
        assert np.max(np.abs(inv - ref)) <= 1e-14 * cond * np.max(np.abs(ref)) * n
        np.testing.assert_allclose(hl, 0.5 * np.linalg.slogdet(A)[1], rtol=0, atol=1e-14 * cond * n)
        np.testing.assert_array_equal(inv, np.swapaxes(inv, -1, -2))
    A = jnp.asarray(_spd(rng, n, 10.0))
    check_grads(lambda a: spd_inverse(symmetrise(a)), (A,), order=1, modes=("fwd", "rev"),
                atol=1e-7, rtol=1e-7)


def test_spd_inverse_flags_non_positive_definite_input():
    from softpeg_jax.gp.kernels import spd_inverse

    inv, hl = spd_inverse(jnp.asarray([[1.0, 2.0], [2.0, 1.0]]))  # eigenvalues 3, -1
    assert not np.isfinite(hl)


def test_rollout_gradient_has_no_factorisation_calls():
    """Moment matching, the policy and the reward invert their D x D systems by
    sweeps: the rollout's value-and-gradient holds no Cholesky or triangular
    solve (each was a cuSOLVER / cuBLAS launch per step on a GPU)."""
    from softpeg_jax.pilco.rollout import expected_return_core
    from softpeg_jax.policy import PolicySpec, init_policy

    rng = np.random.default_rng(0)
    D, F, N = 3, 1, 12
    X = jnp.asarray(rng.normal(size=(N, D + F)))
    model = make_gp_model(X, jnp.asarray(rng.normal(size=(N, D))), jnp.ones(N, bool),
                          jnp.ones((D, D + F)), jnp.ones(D), 0.01 * jnp.ones(D))
    spec = PolicySpec(state_dim=D, action_dim=F, n_basis=4, u_max=(1.0,))
    params = init_policy(jax.random.PRNGKey(0), spec, jnp.zeros(D), jnp.eye(D))
    f = lambda p: expected_return_core(model, spec, p, jnp.zeros(D), 0.1 * jnp.eye(D), 3,  # noqa: E731
                                       jnp.ones(D), jnp.ones(D))
    text = str(jax.make_jaxpr(jax.value_and_grad(f))(params))
    assert "cholesky" not in text and "triangular_solve" not in text


@pytest.mark.parametrize("E", [1, 3])
def test_moment_match_inverts_all_its_matrices_in_one_batch(monkeypatch, E):
    """One spd_inverse call per moment_match (first moments, diagonal and
    off-diagonal pairs together: 2E + E(E-1)/2 matrices), not one per group:
    each call is a chain of sweeps, i.e. of small kernels on a GPU. The
    moments are those of a dense reference either way (tests above)."""
    import softpeg_jax.gp.moments as mm

    calls = []
    real = mm.spd_inverse

    def counting(A):
        calls.append(A.shape)
        return real(A)

    monkeypatch.setattr(mm, "spd_inverse", counting)
    X, Y, mask, ell, sf2, sn2, m, s, _ = random_problem(E, 9, 2, E)
    model = make_gp_model(X, Y, mask, ell, sf2, sn2)
    with jax.disable_jit():  # run the Python (a jit cache hit would skip it)
        gp_moments(model, jnp.asarray(m), jnp.asarray(s))
    assert calls == [(2 * E + E * (E - 1) // 2, 2, 2)]
