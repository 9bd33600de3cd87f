"""Planar (y-z) compliant-wrist peg-in-hole model for MJX.

Coordinates: world y is lateral, z is up, the hole surface top is z = 0 and the
hole axis is at y = ``params.hole_y``. Units are SI (metres, radians, seconds,
kilograms, newtons).

Bodies and joints (qpos order)::

    arm   : slide arm_y, slide arm_z      (absolute wrist-point position, m)
    wrist : slide wrist_y, slide wrist_z, hinge wrist_a (about world +x, rad)
            -> gripper box + peg box are ONE rigid body hanging below the
               wrist point; the peg tip centre is ``peg_length + gripper_height``
               below the wrist point.

The arm is driven by two force-limited motors that track an integrated velocity
command with a PD law (see :mod:`softpeg_jax.envs.peg_env`). The wrist is a
spring-damper in (y, z, alpha); joint ranges with stiff ``solreflimit`` are the
"frames" that stop the springs over-extending. Rigid/soft mode swaps the wrist
stiffness and damping in the ``mjx.Model`` pytree (``apply_params``).

Static things (timestep, control rate, geometry that sets array shapes) live in
:class:`PegConfig`; everything a sweep varies is an array leaf of
:class:`PegParams` so it can be ``vmap``-ed together with the state.
"""

from __future__ import annotations

import dataclasses
import numbers

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from softpeg_jax.checks import check_count, concrete
from softpeg_jax.mjx_import import quiet_mjx

quiet_mjx()  # imports mujoco.mjx without its optional-package messages

import mujoco  # noqa: E402
from mujoco import mjx  # noqa: E402

# qpos / qvel indices
ARM_Y, ARM_Z, WRIST_Y, WRIST_Z, WRIST_A = 0, 1, 2, 3, 4
WRIST_DOFS = (WRIST_Y, WRIST_Z, WRIST_A)
MODE_RIGID, MODE_SOFT = 0, 1


@dataclasses.dataclass(frozen=True)
class PegConfig:
    """Static configuration (hashable; closed over by jitted functions).

    Attributes:
      control_hz: control rate, Hz (paper: 20 Hz).
      timestep: physics timestep, s. ``substeps = round(1 / (control_hz * timestep))``.
      peg_length: peg length, m.  gripper_height/width: gripper box, m.
      peg_mass / gripper_mass / arm_mass: kg.
      wrist_range_y / wrist_range_z: wrist slide frame, +- m.
      wrist_range_a: wrist rotation frame, +- rad.
      rigid_stiffness: (y N/m, z N/m, alpha N*m/rad) of the locked (rigid) wrist.
      rigid_damping: (N*s/m, N*s/m, N*m*s/rad) of the locked wrist.
      arm_kp, arm_kd: PD gains of the arm servo (N/m, N*s/m).
      arm_force_limit: arm motor force limit, N (this is what keeps the frames
        from being over-driven: see docs/model.md).
      arm_windup: max distance the integrated arm target may lead the arm, m.
      action_limit: |ydot_d|, |zdot_d| clip bound of env.step, m/s.
      contact_solref: (timeconst s, dampratio) of the peg-hole contact pairs.
      contact_solimp: (dmin, dmax, width m) impedance of the peg-hole contact
        pairs (MuJoCo's midpoint 0.5 and power 2). The default (0.2, 0.95,
        1e-4) gives d = 0.2 at zero penetration, 0.575 at 50 um, 0.9 at about
        80 um and 0.95 from 0.1 mm on: softer than MuJoCo's default (0.9, 0.95,
        0.001) below ~80 um, a little stiffer from 0.1 to 1 mm. A light, steady
        side contact then rests micrometres deep instead of a fraction of one,
        where MJX's box-box contact set came and went (see docs/model.md,
        "Resting contacts").
      limit_solref: (timeconst s, dampratio) of the wrist frames (joint ranges).
      limit_solimp: solimp of the wrist frames (stiffer than MuJoCo's default
        0.9 0.95 0.001 so the frames hold under the largest commands).
      solver_iterations / ls_iterations: MJX Newton solver iterations.
      start_offset_y: skill-graph start, peg tip lateral offset from the hole
        centre, m (paper: 10 mm away from the hole centre).
      start_height: skill-graph start, peg tip height above the surface, m.
      start_noise: uniform +- noise on the start tip position, m.
      surface_half_len: half length of each surface block beside the slot, m.
      settle_substeps: substeps run by reset/reset_to to settle contacts.
    """

    control_hz: float = 20.0
    timestep: float = 0.002
    peg_length: float = 0.04
    gripper_height: float = 0.01
    gripper_width: float = 0.03
    peg_mass: float = 0.03
    gripper_mass: float = 0.15
    arm_mass: float = 1.0
    wrist_range_y: float = 0.005
    wrist_range_z: float = 0.005
    wrist_range_a: float = 0.35
    rigid_stiffness: tuple[float, float, float] = (20000.0, 20000.0, 10.0)
    rigid_damping: tuple[float, float, float] = (60.0, 60.0, 0.03)
    arm_kp: float = 4000.0
    arm_kd: float = 120.0
    arm_force_limit: float = 20.0
    arm_windup: float = 0.002
    action_limit: float = 0.05
    contact_solref: tuple[float, float] = (0.004, 1.0)
    contact_solimp: tuple[float, float, float] = (0.2, 0.95, 0.0001)
    limit_solref: tuple[float, float] = (0.004, 1.0)
    limit_solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)
    solver_iterations: int = 6
    ls_iterations: int = 8
    start_offset_y: float = -0.010
    start_height: float = 0.010
    start_noise: float = 0.001
    surface_half_len: float = 0.03
    settle_substeps: int = 25

    def __post_init__(self):
        counts = ("solver_iterations", "ls_iterations", "settle_substeps")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in counts:
                check_count(f"PegConfig.{f.name}", v, low=0 if f.name == "settle_substeps" else 1)
                continue
            vals = v if isinstance(v, tuple) else (v,)
            if not vals or any(isinstance(x, (bool, np.bool_)) or not isinstance(x, numbers.Real)
                               or not np.isfinite(x) for x in vals):
                raise ValueError(f"PegConfig.{f.name} must be finite number(s), got {v!r}")
        for f, n in (("rigid_stiffness", 3), ("rigid_damping", 3), ("contact_solref", 2), ("contact_solimp", 3),
                     ("limit_solref", 2), ("limit_solimp", 3)):
            if len(getattr(self, f)) != n:
                raise ValueError(f"PegConfig.{f} takes {n} values, got {getattr(self, f)!r}")
        for f in ("control_hz", "timestep", "peg_length", "gripper_height", "gripper_width", "peg_mass",
                  "gripper_mass", "arm_mass", "wrist_range_y", "wrist_range_z", "wrist_range_a",
                  "arm_kp", "arm_force_limit", "arm_windup", "action_limit", "surface_half_len"):
            if getattr(self, f) <= 0:
                raise ValueError(f"PegConfig.{f} must be > 0, got {getattr(self, f)}")
        for f in ("arm_kd", "start_height"):
            if getattr(self, f) < 0:
                raise ValueError(f"PegConfig.{f} must be >= 0, got {getattr(self, f)}")
        if self.start_noise < 0:
            raise ValueError(f"PegConfig.start_noise must be >= 0, got {self.start_noise}")
        if min(self.rigid_stiffness) <= 0 or min(self.rigid_damping) < 0:
            raise ValueError("PegConfig: rigid_stiffness must be > 0 and rigid_damping >= 0, "
                             f"got {self.rigid_stiffness} / {self.rigid_damping}")
        if self.substeps < 1:
            raise ValueError("PegConfig: timestep longer than one control period")
        if abs(self.substeps * self.timestep * self.control_hz - 1.0) > 1e-6:
            raise ValueError(
                f"PegConfig: the control period 1/control_hz = {1 / self.control_hz:g} s is not a whole number "
                f"of timesteps ({self.timestep:g} s): {self.substeps} substeps would make it {self.dt:g} s")
        if min(self.limit_solref[0], self.contact_solref[0]) < 2 * self.timestep:
            raise ValueError("PegConfig: solref timeconst must be >= 2 * timestep")
        for f in ("contact_solimp", "limit_solimp"):
            dmin, dmax, width = getattr(self, f)
            if not (1e-4 <= dmin <= dmax <= 0.9999 and width > 0):  # MuJoCo clips d to [1e-4, 0.9999]
                raise ValueError(f"PegConfig.{f} = {getattr(self, f)!r}: need 1e-4 <= dmin <= dmax <= 0.9999 "
                                 "and width > 0")

    @property
    def substeps(self) -> int:
        """Physics substeps per control period."""
        return int(round(1.0 / (self.control_hz * self.timestep)))

    @property
    def dt(self) -> float:
        """Control period, s."""
        return self.substeps * self.timestep

    @property
    def tip_offset(self) -> float:
        """Distance from the wrist point down to the peg tip centre, m."""
        return self.peg_length + self.gripper_height

    @property
    def body_mass(self) -> float:
        """Gripper + peg mass carried by the wrist, kg."""
        return self.peg_mass + self.gripper_mass


@struct.dataclass
class PegParams:
    """Sweep-variable parameters, all array leaves (scalars or fixed shapes).

    Attributes:
      wrist_stiffness: (3,) soft-mode wrist stiffness (y N/m, z N/m, alpha N*m/rad).
      wrist_damping: (3,) soft-mode wrist damping (N*s/m, N*s/m, N*m*s/rad).
      clearance: () hole width minus peg width, m.
      friction: () sliding friction coefficient of the peg-hole contacts.
      hole_y: () hole centre lateral position in the world, m.
      hole_depth: () slot depth below the surface, m.
      peg_width: () peg width, m.
      obs_noise: (6,) std of Gaussian observation noise on [y, z, a, yd, zd, ad].
    """

    wrist_stiffness: jax.Array
    wrist_damping: jax.Array
    clearance: jax.Array
    friction: jax.Array
    hole_y: jax.Array
    hole_depth: jax.Array
    peg_width: jax.Array
    obs_noise: jax.Array


def default_params(config: PegConfig | None = None, dtype=None) -> PegParams:
    """Nominal parameters (peg 10 mm, clearance 0.1 mm, soft wrist).

    ``dtype`` defaults to JAX's default float (float64 under jax_enable_x64).
    """
    del config  # defaults do not depend on the static config today
    f = lambda x: jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))
    return PegParams(
        wrist_stiffness=f([1000.0, 1000.0, 0.4]),
        wrist_damping=f([8.0, 8.0, 0.004]),
        clearance=f(0.0001),
        friction=f(0.5),
        hole_y=f(0.0),
        hole_depth=f(0.015),
        peg_width=f(0.01),
        obs_noise=f(np.zeros(6)),
    )


_VECTOR_FIELDS = {"wrist_stiffness": 3, "wrist_damping": 3, "obs_noise": 6}
_PARAM_FIELDS = ("wrist_stiffness", "wrist_damping", "clearance", "friction", "hole_y",
                 "hole_depth", "peg_width", "obs_noise")
_PARAM_BOUNDS = (  # (field, test, text) on concrete values; every field must also be finite
    ("wrist_stiffness", lambda a: a > 0, "> 0"),
    ("wrist_damping", lambda a: a >= 0, ">= 0"),
    ("clearance", lambda a: a > 0, "> 0"),
    ("friction", lambda a: a >= 0, ">= 0"),
    ("hole_depth", lambda a: a > 0, "> 0"),
    ("peg_width", lambda a: a > 0, "> 0"),
    ("obs_noise", lambda a: a >= 0, ">= 0"),
)


def params_batch_shape(params: PegParams) -> tuple[int, ...]:
    """The leading (vmap) axes shared by every field of ``params``; () for one
    parameter set. Raises ValueError naming the field whose shape is wrong
    (a vector field without its trailing (3,) / (6,), or batch axes that differ
    between fields). Shapes only: works on tracers."""
    batch = {}
    for name in _PARAM_FIELDS:
        x = getattr(params, name, None)
        if x is None:
            raise ValueError(f"PegParams.{name} is missing")
        shape = tuple(np.shape(x))
        n = _VECTOR_FIELDS.get(name)
        if n is not None:
            if not shape or shape[-1] != n:
                raise ValueError(f"PegParams.{name} must have trailing shape ({n},), got {shape}")
            shape = shape[:-1]
        batch[name] = shape
    if len(set(batch.values())) > 1:
        raise ValueError("PegParams fields have different batch shapes: "
                         + ", ".join(f"{k} {v}" for k, v in batch.items()))
    return batch["wrist_stiffness"]


def validate_params(params: PegParams) -> PegParams:
    """Check parameters; raises ValueError naming the field. Returns ``params``.

    Shapes always (:func:`params_batch_shape`: single or batched parameters,
    the same leading axes on every field); values (finite, the bounds of
    :class:`PegParams`) for concrete fields (skipped for tracers, inside
    ``jit``/``vmap``).
    """
    params_batch_shape(params)
    for name in _PARAM_FIELDS:
        a = concrete(getattr(params, name))
        if a is not None and not np.all(np.isfinite(np.asarray(a, dtype=np.float64))):
            raise ValueError(f"PegParams.{name} must be finite, got {a}")
    for name, ok, text in _PARAM_BOUNDS:
        a = concrete(getattr(params, name))
        if a is not None and not np.all(ok(np.asarray(a, dtype=np.float64))):
            raise ValueError(f"PegParams.{name} must be {text}, got {a}")
    return params


def check_one_param_set(params: PegParams) -> PegParams:
    """:func:`validate_params`, and the batch shape must be ``()``: the env
    functions take ONE parameter set (vmap over a batch). Returns ``params``."""
    validate_params(params)
    batch = params_batch_shape(params)
    if batch != ():
        raise ValueError(f"PegParams has batch shape {batch}: the env functions take one "
                         "parameter set (vmap over the batch)")
    return params


def check_mode(mode) -> None:
    """Raise ValueError unless a concrete wrist ``mode`` is 0 (rigid) or 1 (soft)
    (an integer array of any shape; tracers: only the dtype is checked)."""
    if not jnp.issubdtype(jnp.result_type(mode), jnp.integer):
        raise ValueError(f"wrist mode must be an integer 0 (rigid) or 1 (soft), got dtype {jnp.result_type(mode)}")
    a = concrete(mode)
    if a is not None and not np.all((a == MODE_RIGID) | (a == MODE_SOFT)):
        raise ValueError(f"wrist mode must be 0 (rigid) or 1 (soft), got {a}")


def mjcf_xml(config: PegConfig) -> str:
    """MJCF of the scene. Geometry sizes/positions are placeholders that
    :func:`apply_params` overwrites from :class:`PegParams` every step."""
    c = config
    p = default_params()
    w, clr, depth = float(p.peg_width), float(p.clearance), float(p.hole_depth)
    hw = 0.5 * (w + clr)
    s = c.surface_half_len
    gh, gw, pl = c.gripper_height, c.gripper_width, c.peg_length
    ry, rz, ra = c.wrist_range_y, c.wrist_range_z, c.wrist_range_a
    ls = " ".join(map(str, c.limit_solref))
    li = " ".join(map(str, c.limit_solimp))
    cs = " ".join(map(str, c.contact_solref))
    ci = " ".join(map(str, c.contact_solimp))
    f = float(p.friction)
    return f"""
<mujoco model="softpeg_planar">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{c.timestep}" gravity="0 0 -9.81" integrator="Euler" cone="pyramidal"
          iterations="{c.solver_iterations}" ls_iterations="{c.ls_iterations}">
    <flag eulerdamp="enable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" rgba="0.7 0.7 0.7 1"/>
    <joint armature="0"/>
  </default>
  <worldbody>
    <light pos="0 -0.1 0.3" dir="0 0.3 -1"/>
    <camera name="side" pos="0.25 0.0 0.01" xyaxes="0 1 0 0 0 1" fovy="25"/>
    <geom name="hole_left" type="box" size="0.01 {s/2} {depth/2}" pos="0 {-hw - s/2} {-depth/2}" rgba="0.55 0.45 0.35 1"/>
    <geom name="hole_right" type="box" size="0.01 {s/2} {depth/2}" pos="0 {hw + s/2} {-depth/2}" rgba="0.55 0.45 0.35 1"/>
    <geom name="hole_bottom" type="box" size="0.01 {s + hw} 0.005" pos="0 0 {-depth - 0.005}" rgba="0.45 0.35 0.25 1"/>
    <body name="arm" pos="0 0 0" gravcomp="1">
      <joint name="arm_y" type="slide" axis="0 1 0"/>
      <joint name="arm_z" type="slide" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{c.arm_mass}" diaginertia="1e-3 1e-3 1e-3"/>
      <geom name="arm_vis" type="box" size="0.006 0.02 0.008" pos="0 0 0.012" rgba="0.3 0.3 0.8 0.6" mass="0"/>
      <body name="wrist" pos="0 0 0">
        <joint name="wrist_y" type="slide" axis="0 1 0" range="{-ry} {ry}" solreflimit="{ls}" solimplimit="{li}" stiffness="1000" damping="8"/>
        <joint name="wrist_z" type="slide" axis="0 0 1" range="{-rz} {rz}" solreflimit="{ls}" solimplimit="{li}" stiffness="1000" damping="8"/>
        <joint name="wrist_a" type="hinge" axis="1 0 0" range="{-ra} {ra}" solreflimit="{ls}" solimplimit="{li}" stiffness="0.4" damping="0.004"/>
        <geom name="gripper" type="box" size="0.006 {gw/2} {gh/2}" pos="0 0 {-gh/2}" mass="{c.gripper_mass}" rgba="0.3 0.3 0.3 1"/>
        <geom name="peg" type="box" size="0.005 {w/2} {pl/2}" pos="0 0 {-gh - pl/2}" mass="{c.peg_mass}" rgba="0.85 0.6 0.2 1"/>
        <site name="tip" pos="0 0 {-gh - pl}" size="0.001"/>
      </body>
    </body>
  </worldbody>
  <contact>
    <pair geom1="peg" geom2="hole_left" condim="3" friction="{f} {f} 0.005 0.0001 0.0001" solref="{cs}" solimp="{ci}"/>
    <pair geom1="peg" geom2="hole_right" condim="3" friction="{f} {f} 0.005 0.0001 0.0001" solref="{cs}" solimp="{ci}"/>
    <pair geom1="peg" geom2="hole_bottom" condim="3" friction="{f} {f} 0.005 0.0001 0.0001" solref="{cs}" solimp="{ci}"/>
  </contact>
  <actuator>
    <motor name="arm_y" joint="arm_y" ctrlrange="{-c.arm_force_limit} {c.arm_force_limit}"/>
    <motor name="arm_z" joint="arm_z" ctrlrange="{-c.arm_force_limit} {c.arm_force_limit}"/>
  </actuator>
</mujoco>
"""


def build_mj_model(config: PegConfig) -> mujoco.MjModel:
    """Compile the MuJoCo model for ``config``."""
    return mujoco.MjModel.from_xml_string(mjcf_xml(config))


GEOM_LEFT, GEOM_RIGHT, GEOM_BOTTOM = 0, 1, 2  # world geoms are compiled first
GEOM_ARM, GEOM_GRIPPER, GEOM_PEG = 3, 4, 5


def apply_params(config: PegConfig, model: mjx.Model, params: PegParams, mode: jax.Array) -> mjx.Model:
    """Return ``model`` with geometry, friction and wrist stiffness/damping set
    from ``params`` and the wrist ``mode`` (0 rigid, 1 soft). Pure; vmappable.

    ``params`` is ONE parameter set (vmap over a batch); checked by
    :func:`validate_params` (values only when concrete), as is ``mode``.
    """
    check_one_param_set(params)
    check_mode(mode)
    dtype = model.geom_size.dtype
    c = config
    w = params.peg_width.astype(dtype)
    hw = 0.5 * (w + params.clearance.astype(dtype))
    d = params.hole_depth.astype(dtype)
    hy = params.hole_y.astype(dtype)
    s = c.surface_half_len
    geom_size = model.geom_size
    geom_size = geom_size.at[GEOM_LEFT].set(jnp.stack([0.01, s / 2, d / 2]).astype(dtype))
    geom_size = geom_size.at[GEOM_RIGHT].set(jnp.stack([0.01, s / 2, d / 2]).astype(dtype))
    geom_size = geom_size.at[GEOM_BOTTOM].set(jnp.stack([0.01, s + hw, 0.005 + 0 * hw]).astype(dtype))
    geom_size = geom_size.at[GEOM_PEG, 1].set(w / 2)
    geom_pos = model.geom_pos
    geom_pos = geom_pos.at[GEOM_LEFT].set(jnp.stack([0 * hy, hy - hw - s / 2, -d / 2]))
    geom_pos = geom_pos.at[GEOM_RIGHT].set(jnp.stack([0 * hy, hy + hw + s / 2, -d / 2]))
    geom_pos = geom_pos.at[GEOM_BOTTOM].set(jnp.stack([0 * hy, hy, -d - 0.005]))
    mu = params.friction.astype(dtype)
    pair_friction = model.pair_friction.at[:, 0].set(mu).at[:, 1].set(mu)
    soft = mode == MODE_SOFT
    k = jnp.where(soft, params.wrist_stiffness.astype(dtype), jnp.asarray(c.rigid_stiffness, dtype))
    b = jnp.where(soft, params.wrist_damping.astype(dtype), jnp.asarray(c.rigid_damping, dtype))
    jnt_stiffness = model.jnt_stiffness.at[jnp.array(WRIST_DOFS)].set(k)
    dof_damping = model.dof_damping.at[jnp.array(WRIST_DOFS)].set(b)
    # Spring rest length that cancels the gravity sag of gripper+peg on wrist_z.
    qpos_spring = model.qpos_spring.at[WRIST_Z].set(c.body_mass * 9.81 / k[1])
    return model.replace(geom_size=geom_size, geom_pos=geom_pos, pair_friction=pair_friction,
                         jnt_stiffness=jnt_stiffness, dof_damping=dof_damping,
                         qpos_spring=qpos_spring)
