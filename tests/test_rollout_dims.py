"""DimSelection: the paper's lower-dimensional vs full state/action selection."""

import jax.numpy as jnp
import numpy as np
import pytest

from softpeg_jax.dims import DimSelection


def test_paper_selections_and_full():
    fit = DimSelection.paper("fit")
    assert fit.state_idx == (0, 3) and fit.action_idx == (0,)
    assert DimSelection.paper("align").state_idx == (2, 5)
    ins = DimSelection.paper("insertion")
    assert ins.state_idx == (1, 4) and ins.action_idx == (0, 1)
    full = DimSelection.full()
    assert full.state_dim == 6 and full.action_dim == 2


def test_select_embed_roundtrip():
    sel = DimSelection((0, 3), (1,))
    x = jnp.arange(12.0).reshape(2, 6)
    np.testing.assert_array_equal(sel.select_state(x), [[0, 3], [6, 9]])
    u = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    np.testing.assert_array_equal(sel.select_action(u), [[2.0], [4.0]])
    emb = sel.embed_action(jnp.array([[7.0], [8.0]]), jnp.array([0.5, -0.5]))
    np.testing.assert_array_equal(emb, [[0.5, 7.0], [0.5, 8.0]])
    m = jnp.arange(6.0)
    s = jnp.arange(36.0).reshape(6, 6)
    ms, ss = sel.select_mean_cov(m, s)
    np.testing.assert_array_equal(ms, [0.0, 3.0])
    np.testing.assert_array_equal(ss, [[0.0, 3.0], [18.0, 21.0]])


@pytest.mark.parametrize("state_idx,action_idx,msg", [
    ((), (0,), "non-empty"), ((0, 0), (0,), "duplicate"), ((0, 6), (0,), "indices"), ((0,), (2,), "indices"),
])
def test_dim_selection_validation(state_idx, action_idx, msg):
    with pytest.raises(ValueError, match=msg):
        DimSelection(state_idx, action_idx)


def test_dim_selection_shape_errors():
    sel = DimSelection((0,), (0,))
    with pytest.raises(ValueError, match="last dimension"):
        sel.select_state(jnp.zeros(5))
    with pytest.raises(ValueError, match="default_full"):
        sel.embed_action(jnp.zeros(1), jnp.zeros(3))
    with pytest.raises(ValueError, match="unknown primitive"):
        DimSelection.paper("approach")
