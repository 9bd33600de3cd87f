"""Manipulation primitives (skill-graph nodes) as data, and their conditions.

Full coordinates: obs = [y, z, alpha, ydot, zdot, alphadot] (peg tip centre,
hole frame, SI units, see :mod:`softpeg_jax.envs.peg_env`), action =
[ydot_d, zdot_d] (m/s). A :class:`PrimitiveSpec` holds tuples only: the
conditions below are pure jnp functions of (spec, obs), so they trace.

Conditions (Hamaya et al. Sec. III-B), evaluated on x = x_T, the state at the
end of the primitive's horizon (the pre-condition on the state it starts from):
  * pre-condition  ||(x - x_init)[pre_idx]|| < delta_init and x inside the open
                   box (precondition_low, precondition_high)
  * success        ||(x - x_d)[success_idx]|| < success_tol and x inside the
                   open box (success_low, success_high)
  * error          x outside the operating box [op_low, op_high]
  * transition     ||(x - x_d)[transition_idx]|| < delta, x inside the success
                   box, and not error (-> next primitive, else back to the
                   pre-condition)
  * done           the success condition, checked before every control step
                   (:func:`done`); at every step before which it holds, the
                   primitive holds still (zero velocity command), and acts
                   again if the peg settles back out of it
                   (:func:`hold_while_done`): a primitive ends when its job is
                   done ("until the peg fits in the hole"), in training
                   episodes, the evaluation, the skill graph and on the robot
                   alike. The designed approach and contact opt out
                   (``stops_when_done=False``): approach's P-loop converges
                   on its target and stops by itself, and contact touches the
                   surface (its success) before its job, the spring pre-load
                   that the tip state cannot show, is done.
The boxes hold what a norm ball about x_d cannot: "the peg tip is in the hole"
is a one-sided bound, z < IN_HOLE_Z, on fit's success and transition and on
align's and insertion's pre-conditions. Each primitive's success (and
transition), where its error condition does not fire, implies the next
primitive's pre-condition (tests/test_primitives.py checks it on sampled
states); docs/model.md tabulates every condition with its reason.

Targets assume the default hole depth (15 mm, PegParams.hole_depth); the
``init_mean``/``init_std`` of the learned primitives were MEASURED from
``env.reset_to`` at default params (tests/test_primitives.py re-measures them),
and ``place_mean``/``place_std`` (tip_y, tip_z, wrist_dy, wrist_dz, alpha) are
the start configurations measured at the end of the previous primitive in
sequential scripted runs (benchmarks/render_fig3.py --measure prints them).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from softpeg_jax.checks import check_count
from softpeg_jax.names import LEARNED, ORDER  # noqa: F401  (the primitives by name, as P.LEARNED, P.ORDER)

FULL_STATE_IDX = (0, 1, 2, 3, 4, 5)
FULL_ACTION_IDX = (0, 1)
STATE_NAMES = ("y", "z", "alpha", "ydot", "zdot", "alphadot")
_BIG = 1.0e3
UNBOUNDED_LOW = (-_BIG,) * 6
UNBOUNDED_HIGH = (_BIG,) * 6
# The peg tip centre is in the hole when it is this far below the surface (m). On
# the surface the tip centre stays above z = -0.05 mm (the deepest contact
# penetration measured there, under a 20 N push; tilted, the centre is above the
# touching corner), and with |y| < 2 mm a centre below the surface puts the peg
# between the slot's walls. The scripted fit ends at z = -1.6 mm; a fit whose peg
# tilts far about its caught edge (friction 2) at -0.9 mm.
IN_HOLE_Z = -0.0002


def _z_below(z_max: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(low, high) box bounding only z from above: z < z_max."""
    return UNBOUNDED_LOW, (_BIG, z_max) + (_BIG,) * 4


@dataclasses.dataclass(frozen=True)
class PrimitiveSpec:
    """One manipulation primitive (data only). Tuples of floats/ints; SI units.

    Attributes:
      name: primitive name.
      horizon: control steps T of one execution.
      mode: wrist mode during the primitive (0 rigid, 1 soft).
      learned: whether PILCO learns this primitive (fit/align/insertion).
      low_state_idx / low_action_idx: indices of the lower dimensional system.
      full_state_idx / full_action_idx: all indices (the comparison variant).
      target: x_d (6,), also x_suc.
      reward_weights: diagonal of W (6,) of r = exp(-1/2 (x - x_d)^T W (x - x_d));
        weight only on the important state, same for both variants.
      important_idx: state plotted in Fig. 4 (fit y, align alpha, insertion z).
      success_idx / success_tol: success condition dims and delta_suc.
      transition_idx / transition_tol: transition dims and delta.
      precondition_idx / precondition_mean / precondition_tol: x_init, delta_init.
      success_low / success_high: (6,) open box the success and transition
        conditions also require (default unbounded, +-1e3).
      precondition_low / precondition_high: (6,) open box the pre-condition
        also requires (default unbounded).
      op_low / op_high: (6,) operating range; outside it the error condition fires.
      init_mean / init_std: (6,) distribution of the start observation produced by
        ``env.reset_to`` (PILCO's initial state Gaussian, diagonal).
      place_mean / place_std: (5,) (tip_y, tip_z, wrist_dy, wrist_dz, alpha)
        placement distribution used by ``env.reset_to``.
      action_low / action_high: (2,) bounds of the learned commands; symmetric,
        action_high = u_max of the policy's saturation (checked).
      default_action: (2,) command of the unlearned action dims in the low-dim variant.
      stops_when_done: the primitive holds still at every control step before
        which its success condition holds (:func:`hold_while_done`); False for the
        designed approach (its P-loop stops on the target by itself) and
        contact (its job, the spring pre-load, goes on after the touch its
        success sees).
    """

    name: str
    horizon: int
    mode: int
    learned: bool
    low_state_idx: tuple[int, ...]
    low_action_idx: tuple[int, ...]
    target: tuple[float, ...]
    reward_weights: tuple[float, ...]
    important_idx: int
    success_idx: tuple[int, ...]
    success_tol: float
    transition_idx: tuple[int, ...]
    transition_tol: float
    precondition_idx: tuple[int, ...]
    precondition_mean: tuple[float, ...]
    precondition_tol: float
    op_low: tuple[float, ...]
    op_high: tuple[float, ...]
    init_mean: tuple[float, ...]
    init_std: tuple[float, ...]
    place_mean: tuple[float, ...]
    place_std: tuple[float, ...]
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    default_action: tuple[float, ...]
    full_state_idx: tuple[int, ...] = FULL_STATE_IDX
    full_action_idx: tuple[int, ...] = FULL_ACTION_IDX
    success_low: tuple[float, ...] = UNBOUNDED_LOW
    success_high: tuple[float, ...] = UNBOUNDED_HIGH
    precondition_low: tuple[float, ...] = UNBOUNDED_LOW
    precondition_high: tuple[float, ...] = UNBOUNDED_HIGH
    stops_when_done: bool = True

    def __post_init__(self):
        def fail(what):
            raise ValueError(f"primitive {self.name!r}: {what}")

        object.__setattr__(self, "horizon", check_count(f"primitive {self.name!r}: horizon", self.horizon))
        if self.mode not in (0, 1) or isinstance(self.mode, bool):
            fail(f"mode must be 0 (rigid) or 1 (soft), got {self.mode!r}")
        sizes = {"target": 6, "reward_weights": 6, "precondition_mean": 6, "op_low": 6, "op_high": 6,
                 "init_mean": 6, "init_std": 6, "place_mean": 5, "place_std": 5, "action_low": 2,
                 "action_high": 2, "default_action": 2, "success_low": 6, "success_high": 6,
                 "precondition_low": 6, "precondition_high": 6}
        for name, n in sizes.items():
            v = getattr(self, name)
            if len(v) != n or not all(isinstance(x, (int, float)) and np.isfinite(x) for x in v):
                fail(f"{name} must be {n} finite numbers, got {v!r}")
        for name, bound in (("low_state_idx", 6), ("full_state_idx", 6), ("success_idx", 6),
                            ("transition_idx", 6), ("precondition_idx", 6), ("low_action_idx", 2),
                            ("full_action_idx", 2)):
            v = getattr(self, name)
            if not v or len(set(v)) != len(v) or not all(
                    isinstance(i, int) and not isinstance(i, bool) and 0 <= i < bound for i in v):
                fail(f"{name} must be distinct indices in 0..{bound - 1}, got {v!r}")
        if not isinstance(self.stops_when_done, bool):
            fail(f"stops_when_done must be a bool, got {self.stops_when_done!r}")
        if not (isinstance(self.important_idx, int) and 0 <= self.important_idx < 6):
            fail(f"important_idx must be an index in 0..5, got {self.important_idx!r}")
        for name in ("success_tol", "transition_tol", "precondition_tol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                fail(f"{name} must be finite and > 0, got {v!r}")
        if min(self.reward_weights) < 0 or min(self.init_std) < 0 or min(self.place_std) < 0:
            fail("reward_weights, init_std and place_std must be >= 0")
        for lo_name, hi_name in (("op_low", "op_high"), ("success_low", "success_high"),
                                 ("precondition_low", "precondition_high")):
            lo, hi = getattr(self, lo_name), getattr(self, hi_name)
            if any(a >= b for a, b in zip(lo, hi)):
                fail(f"{lo_name} must be below {hi_name}, got {lo} / {hi}")
        # The learned policies squash with u_max*sin(.), symmetric about 0: an
        # asymmetric box would silently cap one direction at the smaller bound.
        if tuple(-a for a in self.action_low) != tuple(self.action_high) or min(self.action_high) <= 0:
            fail("action bounds must be symmetric and positive "
                 f"(action_low == -action_high > 0), got {self.action_low} / {self.action_high}")

    def state_idx(self, variant: str) -> tuple[int, ...]:
        """State indices of variant 'low' or 'full'."""
        return {"low": self.low_state_idx, "full": self.full_state_idx}[_check_variant(variant)]

    def action_idx(self, variant: str) -> tuple[int, ...]:
        """Action indices of variant 'low' or 'full'."""
        return {"low": self.low_action_idx, "full": self.full_action_idx}[_check_variant(variant)]


def _check_variant(variant: str) -> str:
    if variant not in ("low", "full"):
        raise ValueError(f"unknown variant {variant!r}; expected 'low' or 'full'")
    return variant


_VEL = (0.5, 0.5, 20.0)  # |ydot| m/s, |zdot| m/s, |alphadot| rad/s operating bounds

APPROACH = PrimitiveSpec(
    name="approach", horizon=20, mode=0, learned=False,
    # its designed P-loop converges on the target and so holds still by itself; a hold at the
    # success ball's edge (0.5 mm) let the rigid arm settle back out of it (2 of 16 scripted runs)
    stops_when_done=False,
    low_state_idx=(0, 1), low_action_idx=(0, 1),
    target=(-0.010, 0.004, 0.0, 0.0, 0.0, 0.0),
    reward_weights=(0.0,) * 6, important_idx=1,
    success_idx=(0, 1), success_tol=0.0005,
    transition_idx=(0, 1), transition_tol=0.0005,
    precondition_idx=(1,), precondition_mean=(0.0, 0.010, 0.0, 0.0, 0.0, 0.0), precondition_tol=0.004,
    op_low=(-0.03, 0.0005, -0.05) + tuple(-v for v in _VEL), op_high=(0.03, 0.03, 0.05) + _VEL,
    init_mean=(-0.010, 0.010, 0.0, 0.0, 0.0, 0.0), init_std=(0.0006, 0.0006, 0.0, 0.0, 0.0, 0.0),
    place_mean=(-0.010, 0.010, 0.0, 0.0, 0.0), place_std=(0.0, 0.0, 0.0, 0.0, 0.0),
    action_low=(-0.03, -0.03), action_high=(0.03, 0.03), default_action=(0.0, 0.0),
)

CONTACT = PrimitiveSpec(
    name="contact", horizon=6, mode=1, learned=False,
    low_state_idx=(1,), low_action_idx=(1,),
    target=(-0.010, 0.0, 0.0, 0.0, 0.0, 0.0),
    reward_weights=(0.0,) * 6, important_idx=1,
    success_idx=(1,), success_tol=0.0005,
    transition_idx=(1,), transition_tol=0.0005,
    # touching the surface (|z| < 0.5 mm) above fit's start (|y + 10 mm| < 2 mm): inside fit's
    # pre-condition; contact moves z only, so y is approach's (within 0.5 mm of -10 mm)
    success_low=(-0.012,) + UNBOUNDED_LOW[1:], success_high=(-0.008,) + UNBOUNDED_HIGH[1:],
    precondition_idx=(0, 1), precondition_mean=APPROACH.target, precondition_tol=0.001,
    # the tip touches the surface (success) before the descent has loaded the wrist spring
    # (its job, which the tip state does not show): contact runs its whole designed descent
    stops_when_done=False,
    op_low=(-0.03, -0.002, -0.1) + tuple(-v for v in _VEL), op_high=(0.03, 0.03, 0.1) + _VEL,
    init_mean=APPROACH.target, init_std=(0.0,) * 6,
    place_mean=(-0.010, 0.004, 0.0, 0.0, 0.0), place_std=(0.0,) * 5,
    action_low=(-0.03, -0.03), action_high=(0.03, 0.03), default_action=(0.0, 0.0),
)

FIT = PrimitiveSpec(
    name="fit", horizon=15, mode=1, learned=True,
    low_state_idx=(0, 3), low_action_idx=(0,),
    target=(0.0, -0.0015, 0.0, 0.0, 0.0, 0.0),
    reward_weights=(1.0 / 0.003**2, 0.0, 0.0, 0.0, 0.0, 0.0), important_idx=0,
    # the peg fits: tip within 1 mm (transition 1.5 mm) of the hole axis AND in the hole
    # (z < IN_HOLE_Z); y alone passed a peg hovering over the hole (z > 0)
    success_idx=(0,), success_tol=0.001,
    transition_idx=(0,), transition_tol=0.0015,
    success_low=_z_below(IN_HOLE_Z)[0], success_high=_z_below(IN_HOLE_Z)[1],
    # on the surface (|z| < 0.5 mm: pressed down, the constraint fit relies on) near the start point
    precondition_idx=(0, 1), precondition_mean=(-0.010, 0.0, 0.0, 0.0, 0.0, 0.0), precondition_tol=0.003,
    precondition_low=(-_BIG, -0.0005) + UNBOUNDED_LOW[2:], precondition_high=(_BIG, 0.0005) + UNBOUNDED_HIGH[2:],
    op_low=(-0.02, -0.005, -0.3) + tuple(-v for v in _VEL), op_high=(0.008, 0.005, 0.3) + _VEL,
    init_mean=(-0.01003, -0.00003, -0.00003, 0.0, 0.0, 0.0), init_std=(0.00047, 0.00001, 0.00004, 0.0, 0.0, 0.0),
    place_mean=(-0.010, 0.0, 0.0, 0.0017, 0.0), place_std=(0.0005, 0.0, 0.0, 0.0002, 0.0),
    action_low=(-0.04, -0.02), action_high=(0.04, 0.02), default_action=(0.0, 0.0),
)

ALIGN = PrimitiveSpec(
    name="align", horizon=10, mode=1, learned=True,
    low_state_idx=(2, 5), low_action_idx=(0,),
    target=(0.0, -0.002, 0.0, 0.0, 0.0, 0.0),
    reward_weights=(0.0, 0.0, 1.0 / 0.03**2, 0.0, 0.0, 0.0), important_idx=2,
    # upright (|alpha| < 0.02 rad, transition 0.025) with the tip still in the hole
    success_idx=(2,), success_tol=0.02,
    transition_idx=(2,), transition_tol=0.025,
    success_low=_z_below(IN_HOLE_Z)[0], success_high=_z_below(IN_HOLE_Z)[1],
    # the peg fitted: tip in the hole within 2 mm of the axis (covers fit's transition,
    # |y| < 1.5 mm and z < IN_HOLE_Z, so every fit that may go on is accepted)
    precondition_idx=(0,), precondition_mean=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), precondition_tol=0.002,
    precondition_low=_z_below(IN_HOLE_Z)[0], precondition_high=_z_below(IN_HOLE_Z)[1],
    op_low=(-0.003, -0.008, -0.3) + tuple(-v for v in _VEL), op_high=(0.003, 0.0005, 0.1) + _VEL,
    init_mean=(-0.00007, -0.00176, -0.07305, 0.0, 0.0, 0.0), init_std=(0.00002, 0.00027, 0.00777, 0.0, 0.0, 0.0),
    place_mean=(-0.00008, -0.00163, -0.00065, 0.00029, -0.07625),
    place_std=(0.00009, 0.00033, 0.0001, 0.0003, 0.00997),
    action_low=(-0.03, -0.02), action_high=(0.03, 0.02), default_action=(0.0, 0.0),
)

INSERTION = PrimitiveSpec(
    name="insertion", horizon=10, mode=1, learned=True,
    low_state_idx=(1, 4), low_action_idx=(0, 1),
    target=(0.0, -0.015, 0.0, 0.0, 0.0, 0.0),
    reward_weights=(0.0, 1.0 / 0.005**2, 0.0, 0.0, 0.0, 0.0), important_idx=1,
    success_idx=(1,), success_tol=0.001,
    transition_idx=(1,), transition_tol=0.001,
    # on α about align's target, wider than align's transition (|α| < 0.025 rad), with the tip in
    # the hole (align's success box): every successful align may go on; y is held to ±3 mm by
    # the operating box (error condition)
    precondition_idx=(2,), precondition_mean=(0.0005, -0.002, 0.0, 0.0, 0.0, 0.0), precondition_tol=0.03,
    precondition_low=_z_below(IN_HOLE_Z)[0], precondition_high=_z_below(IN_HOLE_Z)[1],
    op_low=(-0.003, -0.0165, -0.12) + tuple(-v for v in _VEL), op_high=(0.003, 0.0005, 0.12) + _VEL,
    init_mean=(0.00001, -0.00243, -0.0175, 0.0, 0.0, 0.0), init_std=(0.00001, 0.00018, 0.00162, 0.0, 0.0, 0.0),
    place_mean=(0.00002, -0.00214, -0.00016, 0.0, -0.01839),
    place_std=(0.00001, 0.00019, 0.00002, 0.00001, 0.00196),
    # lateral ±5 mm/s: in the 0.1 mm slot a sideways push of 10 mm/s (0.5 mm of arm travel per
    # step) jams the descending peg within T (docs/model.md, "Insertion's lateral bound")
    action_low=(-0.005, -0.04), action_high=(0.005, 0.04), default_action=(0.0, 0.0),
)

PRIMITIVES: dict[str, PrimitiveSpec] = {
    s.name: s for s in (APPROACH, CONTACT, FIT, ALIGN, INSERTION)
}


def get_spec(name: str) -> PrimitiveSpec:
    """Spec by name; ValueError for an unknown name."""
    if name not in PRIMITIVES:
        raise ValueError(f"unknown primitive {name!r}; expected one of {tuple(PRIMITIVES)}")
    return PRIMITIVES[name]


def _full_obs(obs, what: str = "obs") -> jnp.ndarray:
    """``obs`` as an array of trailing shape (6,) [y, z, alpha, ydot, zdot, alphadot];
    ValueError otherwise (JAX would clamp out-of-range indices silently)."""
    obs = jnp.asarray(obs)
    if obs.shape[-1:] != (6,):
        raise ValueError(f"{what} must have trailing shape (6,) [y, z, alpha, ydot, zdot, alphadot], "
                         f"got {obs.shape}")
    return obs


def _dist(obs, ref, idx):
    obs = _full_obs(obs)
    i = jnp.asarray(idx)
    return jnp.linalg.norm(obs[..., i] - jnp.asarray(ref, obs.dtype)[i], axis=-1)


def _inside(obs, low, high):
    """obs strictly inside the open box (low, high): obs (..., 6) -> bool (...)."""
    obs = _full_obs(obs)
    lo = jnp.asarray(low, obs.dtype)
    hi = jnp.asarray(high, obs.dtype)
    return jnp.all((obs > lo) & (obs < hi), axis=-1)


def precondition(spec: PrimitiveSpec, obs) -> jnp.ndarray:
    """Pre-condition C_pre (Sec. III-B): ||(obs - x_init)[pre_idx]|| < delta_init and obs
    inside (precondition_low, precondition_high). obs (..., 6) -> bool (...)."""
    return ((_dist(obs, spec.precondition_mean, spec.precondition_idx) < spec.precondition_tol)
            & _inside(obs, spec.precondition_low, spec.precondition_high))


def success(spec: PrimitiveSpec, obs) -> jnp.ndarray:
    """Success condition C_suc (Sec. III-B) on x_T: ||(obs - x_d)[success_idx]|| < delta_suc
    and obs inside (success_low, success_high). obs (..., 6) -> bool (...)."""
    return ((_dist(obs, spec.target, spec.success_idx) < spec.success_tol)
            & _inside(obs, spec.success_low, spec.success_high))


def error(spec: PrimitiveSpec, obs) -> jnp.ndarray:
    """True where obs leaves the operating box [op_low, op_high] (or is not finite).
    obs (..., 6) -> bool (...)."""
    obs = _full_obs(obs)
    lo = jnp.asarray(spec.op_low, obs.dtype)
    hi = jnp.asarray(spec.op_high, obs.dtype)
    inside = jnp.all((obs >= lo) & (obs <= hi), axis=-1)
    return ~inside | ~jnp.all(jnp.isfinite(obs), axis=-1)


def transition(spec: PrimitiveSpec, obs) -> jnp.ndarray:
    """Transition e (Sec. III-B) on x_T: ||(obs - x_d)[transition_idx]|| < delta, obs inside
    the success box, and not :func:`error`. True -> go to the next primitive; False -> back
    to the pre-condition. obs (..., 6) -> bool (...)."""
    return ((_dist(obs, spec.target, spec.transition_idx) < spec.transition_tol)
            & _inside(obs, spec.success_low, spec.success_high) & ~error(spec, obs))


def done(spec: PrimitiveSpec, obs) -> jnp.ndarray:
    """The primitive's job is done: its :func:`success` condition where
    ``spec.stops_when_done``, never otherwise. obs (..., 6) -> bool (...)."""
    ok = success(spec, obs)
    return ok if spec.stops_when_done else jnp.zeros_like(ok)


def hold_while_done(done_now, action):
    """The stop rule of every primitive, one control step.

    A primitive holds still (its command is zero velocity) at every step before
    which its :func:`done` condition holds, and acts again at a step before
    which it does not: held at the edge of its tolerance, a peg that settles
    back out under the wrist's spring (align: by up to 1 mrad, 2 of 16 scripted
    pushes at 20 Hz) gets its controller back instead of ending out of the
    tolerance. The condition is evaluated by the caller (on the noise-free
    state in simulation, on the observation on a robot) so that one rule
    serves a fixed spec and a spec picked per step.

    Args:
      done_now: (...) bool, :func:`done` on the state before this step.
      action: (..., F) the controller's command (full or selected dims).
    Returns:
      (held (...) bool: this step holds still, action (..., F): zero where held).
    """
    held = jnp.asarray(done_now, bool)
    action = jnp.asarray(action)
    return held, jnp.where(held[..., None], jnp.zeros_like(action), action)


def reward(spec: PrimitiveSpec, obs) -> jnp.ndarray:
    """Saturating reward exp(-1/2 (x - x_d)^T W (x - x_d)); obs (..., 6) -> (...)."""
    obs = _full_obs(obs)
    e = obs - jnp.asarray(spec.target, obs.dtype)
    return jnp.exp(-0.5 * jnp.sum(jnp.asarray(spec.reward_weights, obs.dtype) * e * e, axis=-1))


def embed_action(spec: PrimitiveSpec, u_low, variant: str = "low") -> jnp.ndarray:
    """Full action (2,) from the learned dims ``u_low`` (len(action_idx(variant)),);
    unlearned dims get ``spec.default_action``."""
    idx = spec.action_idx(variant)
    u_low = jnp.asarray(u_low)
    if u_low.shape[-1:] != (len(idx),):
        raise ValueError(f"{spec.name}/{variant}: expected action shape ({len(idx)},), got {u_low.shape}")
    full = jnp.broadcast_to(jnp.asarray(spec.default_action, u_low.dtype), u_low.shape[:-1] + (2,))
    return full.at[..., jnp.asarray(idx)].set(u_low)


def project_obs(spec: PrimitiveSpec, obs, variant: str = "low") -> jnp.ndarray:
    """State of the variant's system: obs (..., 6) -> (..., len(state_idx))."""
    return _full_obs(obs)[..., jnp.asarray(spec.state_idx(variant))]
