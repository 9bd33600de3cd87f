"""The pre-designed primitives and moves of the skill graph on an arm.

- **approach** (rigid wrist): pre-designed position control to the approach
  target above the surface, ``PRIMITIVES['approach'].target`` (10 mm beside the
  hole, as on the paper's UR5).
- **contact** (soft wrist): descend at ``contact_speed`` until the tip touches
  the surface (contact transition condition), then keep descending ``press``
  metres so the springs are loaded (the paper's "desired position z_d so that the
  tip touches the ground when switching to the soft mode").
- **lift**: the recovery move back inside the workspace box, on the way back to
  a pre-condition.
- **check_command_axes**: the command-axis crawl before a primitive that went the
  wrong way is tried again.

Every pre-designed move (approach, the contact descent, the recovery lift)
checks its progress toward its goal and raises
:class:`~.interface.MoveDiverged` (arm stopped) when the distance grows for a
few control ticks or stops shrinking, instead of driving for the whole
``move_timeout``.
"""

from __future__ import annotations

import numpy as np

from .interface import ProgressMonitor, WorkspaceExit
from .rollout import Observer, PrimitiveResult, SkillConfig, load_primitives, next_tick, workspace_error


def approach(robot, cfg: SkillConfig, observer: Observer) -> PrimitiveResult:
    """Rigid wrist; position control to the approach target. A workspace exit: status 'error'."""
    try:
        return _approach(robot, cfg, observer)
    except WorkspaceExit as e:
        return workspace_error(robot, "approach", e)


def _approach(robot, cfg: SkillConfig, observer: Observer) -> PrimitiveResult:
    prims = load_primitives()
    spec = prims.get_spec("approach")
    robot.log.event(robot.now(), "primitive_start", primitive="approach")
    robot.set_wrist(False)
    robot.move_to(spec.target[0], spec.target[1], tol=0.5 * spec.transition_tol, timeout=cfg.move_timeout)
    observer.reset()
    obs = observer(robot.latest_pose())
    ok = bool(prims.transition(spec, obs))
    status = "transition" if ok else "fail"
    robot.log.event(robot.now(), "primitive_end", primitive="approach", status=status, final_obs=obs)
    return PrimitiveResult("approach", status, obs[None], np.zeros((0, 2)),
                           "" if ok else "approach target not reached")


def contact(robot, cfg: SkillConfig, observer: Observer) -> PrimitiveResult:
    """Soft wrist; descend until the tip touches the surface, then press ``cfg.press``.
    A workspace exit: status 'error'."""
    try:
        return _contact(robot, cfg, observer)
    except WorkspaceExit as e:
        return workspace_error(robot, "contact", e)


def _contact(robot, cfg: SkillConfig, observer: Observer) -> PrimitiveResult:
    prims = load_primitives()
    spec = prims.get_spec("contact")
    robot.log.event(robot.now(), "primitive_start", primitive="contact")
    robot.set_wrist(True)
    y_hold = spec.target[0]
    t0 = tick = robot.now()
    touched_at = None
    obs_l, act_l = [], []
    dt = cfg.period / 4
    # progress before the touch: the height above the surface must shrink
    mon = ProgressMonitor("contact descent")
    while True:
        obs = observer(robot.latest_pose())
        obs_l.append(obs)
        now = robot.now()
        if touched_at is None and bool(prims.transition(spec, obs)):
            touched_at = now
        if touched_at is None:
            mon.check(robot, abs(float(obs[1]) - float(spec.target[1])), now)
        if touched_at is not None and now - touched_at >= cfg.press / cfg.contact_speed:
            break
        if now - t0 > cfg.contact_timeout:
            robot.stop(reason="contact: timeout")
            robot.log.event(now, "primitive_end", primitive="contact", status="fail", final_obs=obs)
            return PrimitiveResult("contact", "fail", np.asarray(obs_l), np.asarray(act_l).reshape(-1, 2),
                                   "no surface contact within the timeout")
        act_l.append(robot.send_velocity(2.0 * (y_hold - obs[0]), -cfg.contact_speed, primitive="contact"))
        tick = next_tick(robot, tick, dt)
        robot.sleep_until(tick)
    robot.stop(reason="contact: pressed")
    observer.reset()
    obs = observer(robot.latest_pose())
    ok = bool(prims.transition(spec, obs)) or abs(obs[1] - spec.target[1]) < spec.precondition_tol
    status = "transition" if ok else "fail"
    robot.log.event(robot.now(), "primitive_end", primitive="contact", status=status, final_obs=obs)
    return PrimitiveResult("contact", status, np.asarray(obs_l + [obs]), np.asarray(act_l).reshape(-1, 2))


def lift(robot, cfg: SkillConfig) -> None:
    """The recovery move (workspace box relaxed): stop, straight up to ``cfg.lift`` m
    above the tip or the surface, whichever is higher (out of the hole), then
    sideways back inside the workspace box (:meth:`SafeRobot.recovery_goal`, 5 mm
    inside; the height is capped the same way), so the next move starts inside the
    box and repeated recoveries do not climb. ``robot`` is a :class:`SafeRobot`.

    Raises:
      MoveDiverged: a recovery move diverged or stalled (arm stopped).
      WorkspaceExit: the pose is not finite (lost tracking).
    """
    with robot.recover_motion():
        robot.stop(reason="lift")
        p = robot.latest_pose()
        goal = robot.recovery_goal(p.y, p.z, cfg.lift)
        robot.log.event(robot.now(), "recover", start=[p.y, p.z], goal=list(goal))
        if abs(goal[1] - p.z) > 1e-3:
            # straight up: height alone (the soft wrist may swing the tip sideways as the
            # peg leaves the hole; that is neither commanded against nor divergence)
            robot.move_to(p.y, goal[1], tol=1e-3, timeout=cfg.move_timeout, axes="z")
        if abs(goal[0] - p.y) > 1e-3:
            robot.move_to(goal[0], goal[1], tol=1e-3, timeout=cfg.move_timeout)


def check_command_axes(robot, spec) -> None:
    """Rigid wrist: crawl each command axis of ``spec``'s learned actions a few mm and back
    (:func:`~.bringup.crawl`), up in the air after the recovery lift.

    Raises:
      AxisMismatch: an axis moved the pose the wrong way (arm stopped).
    """
    from .bringup import AXES, CheckConfig, crawl

    axes = [AXES[j] for j in spec.low_action_idx if j < 2] or list(AXES)
    robot.log.event(robot.now(), "axis_check", primitive=spec.name, axes=axes)
    robot.set_wrist(False)
    cfg = CheckConfig(travel=0.002)
    for a in axes:
        fwd = crawl(robot, a, +1.0, cfg)
        crawl(robot, a, -1.0, cfg, travel=fwd["moved"])
