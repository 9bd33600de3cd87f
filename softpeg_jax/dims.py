"""Selection of the learned sub-system: the paper's lower-dimensional vs full systems.

Full state x = [y, z, α, ẏ, ż, α̇] (6), full action u = [ẏ_d, ż_d] (2).
Lower-dimensional systems (paper Sec. III-B): fit x=[y, ẏ], u=ẏ_d; align
x=[α, α̇], u=ẏ_d; insertion x=[z, ż], u=[ẏ_d, ż_d]; the comparison uses all
dimensions for every primitive (``DimSelection.full()``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import jax.numpy as jnp
import numpy as np

__all__ = ["DimSelection", "FULL_STATE_DIM", "FULL_ACTION_DIM", "STATE_NAMES", "ACTION_NAMES", "PAPER_SELECTIONS"]

FULL_STATE_DIM = 6
FULL_ACTION_DIM = 2
STATE_NAMES = ("y", "z", "alpha", "y_dot", "z_dot", "alpha_dot")
ACTION_NAMES = ("y_dot_d", "z_dot_d")


def _check_idx(name, idx, size):
    if len(idx) == 0:
        raise ValueError(f"DimSelection.{name} must be non-empty")
    if len(set(idx)) != len(idx):
        raise ValueError(f"DimSelection.{name} has duplicate indices: {idx}")
    if any((not isinstance(i, (int, np.integer))) or i < 0 or i >= size for i in idx):
        raise ValueError(f"DimSelection.{name} indices must be ints in [0, {size}), got {idx}")


@dataclass(frozen=True)
class DimSelection:
    """Which full-state / full-action dimensions the learned system uses.

    state_idx: indices into the 6-dim state; action_idx: into the 2-dim action.
    """

    state_idx: Tuple[int, ...]
    action_idx: Tuple[int, ...]
    full_state_dim: int = FULL_STATE_DIM
    full_action_dim: int = FULL_ACTION_DIM

    def __post_init__(self):
        object.__setattr__(self, "state_idx", tuple(int(i) if isinstance(i, np.integer) else i for i in self.state_idx))
        object.__setattr__(self, "action_idx", tuple(int(i) if isinstance(i, np.integer) else i for i in self.action_idx))
        _check_idx("state_idx", self.state_idx, self.full_state_dim)
        _check_idx("action_idx", self.action_idx, self.full_action_dim)

    @classmethod
    def full(cls) -> "DimSelection":
        """All 6 state and 2 action dimensions (the "without lower dim." baseline)."""
        return cls(tuple(range(FULL_STATE_DIM)), tuple(range(FULL_ACTION_DIM)))

    @classmethod
    def paper(cls, primitive: str) -> "DimSelection":
        """The paper's lower-dimensional system of 'fit' | 'align' | 'insertion'."""
        if primitive not in PAPER_SELECTIONS:
            raise ValueError(f"unknown primitive {primitive!r}; expected one of {tuple(PAPER_SELECTIONS)}")
        return cls(*PAPER_SELECTIONS[primitive])

    @property
    def state_dim(self) -> int:
        return len(self.state_idx)

    @property
    def action_dim(self) -> int:
        return len(self.action_idx)

    def _check_last(self, name, a, size):
        if np.shape(a)[-1:] != (size,):
            raise ValueError(f"{name} must have last dimension {size}, got shape {np.shape(a)}")

    def select_state(self, x_full):
        """(..., 6) -> (..., D)."""
        self._check_last("x_full", x_full, self.full_state_dim)
        return jnp.asarray(x_full)[..., np.asarray(self.state_idx)]

    def select_action(self, u_full):
        """(..., 2) -> (..., F)."""
        self._check_last("u_full", u_full, self.full_action_dim)
        return jnp.asarray(u_full)[..., np.asarray(self.action_idx)]

    def embed_action(self, u_sel, default_full):
        """(..., F) selected action into a full (..., 2) action; other entries from default_full (2,)."""
        self._check_last("u_sel", u_sel, self.action_dim)
        if np.shape(default_full) != (self.full_action_dim,):
            raise ValueError(f"default_full must have shape ({self.full_action_dim},), got {np.shape(default_full)}")
        u_sel = jnp.asarray(u_sel)
        dtype = jnp.result_type(u_sel, default_full)
        out = jnp.broadcast_to(jnp.asarray(default_full, dtype), u_sel.shape[:-1] + (self.full_action_dim,))
        return out.at[..., np.asarray(self.action_idx)].set(u_sel.astype(dtype))

    def select_mean_cov(self, m, s):
        """Marginal of a full-state Gaussian: m (6,), s (6, 6) -> (D,), (D, D)."""
        self._check_last("m", m, self.full_state_dim)
        if np.shape(s)[-2:] != (self.full_state_dim, self.full_state_dim):
            raise ValueError(f"s must be (..., {self.full_state_dim}, {self.full_state_dim}), got {np.shape(s)}")
        idx = np.asarray(self.state_idx)
        return jnp.asarray(m)[..., idx], jnp.asarray(s)[..., idx[:, None], idx[None, :]]


PAPER_SELECTIONS = {
    "fit": ((0, 3), (0,)),
    "align": ((2, 5), (0,)),
    "insertion": ((1, 4), (0, 1)),
}
