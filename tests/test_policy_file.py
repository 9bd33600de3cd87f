"""The one on-disk format of a single trained policy (``deploy.save_policy_file``):
leaves named by their place in the tree, files of the earlier positional layout
still read, and a file that does not fit is a clear error."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softpeg_jax.deploy import load_policy_file, save_policy_file
from softpeg_jax.policy import PolicySpec, init_policy
from softpeg_jax.trainer.trained import TrainedPolicy


def _policy(n_basis=5, state_dim=2, seed=0):
    spec = PolicySpec(state_dim=state_dim, action_dim=1, n_basis=n_basis, u_max=(0.04,))
    params = init_policy(jax.random.PRNGKey(seed), spec, jnp.zeros(state_dim), jnp.eye(state_dim))
    return TrainedPolicy(params, jnp.arange(state_dim, dtype=jnp.float32) * 0.1, jnp.ones(state_dim) * 2.0)


def _template(policy):
    return jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), policy)


def _same(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_policy_file_round_trips_with_named_leaves(tmp_path):
    pol = _policy()
    save_policy_file(tmp_path / "p.npz", pol)
    with np.load(tmp_path / "p.npz") as z:
        names = set(z.files)
    assert {"state_shift", "state_scale"} <= names and any(n.startswith("params.") for n in names)
    back = load_policy_file(tmp_path / "p.npz", _template(pol))
    assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(pol)
    _same(back, pol)


def test_a_policy_file_of_the_positional_layout_still_reads(tmp_path):
    pol = _policy(seed=3)
    leaves = jax.tree_util.tree_leaves(pol)
    np.savez(tmp_path / "old.npz", **{f"leaf_{i:02d}": np.asarray(x) for i, x in enumerate(leaves)})
    _same(load_policy_file(tmp_path / "old.npz", _template(pol)), pol)


def test_a_policy_file_that_does_not_fit_is_a_clear_error(tmp_path):
    save_policy_file(tmp_path / "p.npz", _policy(n_basis=5))
    with pytest.raises(ValueError, match="shapes"):
        load_policy_file(tmp_path / "p.npz", _template(_policy(n_basis=7)))
    np.savez(tmp_path / "other.npz", weights=np.zeros(3))
    with pytest.raises(ValueError, match="do not match"):
        load_policy_file(tmp_path / "other.npz", _template(_policy()))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable policy file"):
        load_policy_file(tmp_path / "bad.npz", _template(_policy()))
