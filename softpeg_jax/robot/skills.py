"""Skill runner: approach -> contact -> fit -> align -> insertion on any robot interface.

The primitives, their targets and their conditions (pre-condition, error =
outside the operating range, transition) come from
:mod:`softpeg_jax.envs.primitives`, the same data the simulator trains on.

- **approach** (rigid wrist): pre-designed position control to the approach
  target above the surface, ``PRIMITIVES['approach'].target`` (10 mm beside the
  hole, as on the paper's UR5).
- **contact** (soft wrist): descend at ``contact_speed`` until the tip touches
  the surface (contact transition condition), then keep descending ``press``
  metres so the springs are loaded (the paper's "desired position z_d so that the
  tip touches the ground when switching to the soft mode").
- **fit / align / insertion** (soft wrist, velocity control): ``T`` steps at the
  fixed rate of ``obs -> policy(obs) -> send_velocity``; once the primitive's
  done condition (its success) holds on an observation, it sends zero velocity
  for the rest of ``T`` (``primitives.hold_when_done``, the simulator's rule);
  the error condition (or a
  workspace-box exit from the safety layer) aborts the primitive; after ``T``
  steps the transition condition decides: next primitive, or back to the
  pre-condition and retry (up to ``max_retries``).

"Back to the pre-condition" on a real arm: stop, lift ``lift`` metres and move
back inside the workspace box (box relaxed for this move only, see
:func:`lift`), then re-run approach, contact and the earlier learned
primitives, which is how the pre-condition of a primitive is reached in the
first place (a failed contact is retried through approach, too).

Every pre-designed move (approach, the contact descent, the recovery lift)
checks its progress toward its goal and raises
:class:`~.interface.MoveDiverged` (arm stopped) when the distance grows for a
few control ticks or stops shrinking, instead of driving for the whole
``move_timeout``.

Each learned step records how long its command was held (from the command to
the next pose read); a step held outside ``[1 - hold_tol, 1 + hold_tol]``
control periods, or whose command went out more than ``hold_tol`` periods
after its pose was read, is marked invalid (``PrimitiveResult.valid``) and is
left out of the learner's training data.

Observations are the full ``[y, z, alpha, ydot, zdot, alphadot]``: positions
from the pose, velocities by finite differences of consecutive *distinct*
poses (their own timestamps; a repeated pose keeps the previous estimate). With
``position_only`` the runner deploys the ``*_pos`` policy variants, whose state
is positions only, so the velocity estimates are not used by the policy
(they are still logged).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from softpeg_jax.names import LEARNED, ORDER

from .interface import Pose, ProgressMonitor, RobotError, WorkspaceExit

#: T of the paper's real-robot experiment at 5 Hz (Sec. V-B).
REAL_ROBOT_HORIZONS = {"fit": 10, "align": 10, "insertion": 15}

Controller = Callable[[np.ndarray], np.ndarray]


def _primitives():
    """:mod:`softpeg_jax.envs.primitives`, imported on first use (it imports jax and MJX)."""
    from softpeg_jax.envs import primitives

    return primitives


@dataclass(frozen=True)
class SkillConfig:
    """How the skill graph runs.

    Attributes:
      rate: control rate of the learned primitives (Hz).
      position_only: deploy the ``*_pos`` variants.
      max_retries: retries per primitive after a failed attempt.
      horizons: per-primitive T override; else the policy's T.
      contact_speed: m/s of the contact descent.
      press: m pressed past first touch.
      contact_timeout, move_timeout: s.
      lift: m lifted before going back to a pre-condition.
      hold_tol: fraction of a period a step's hold may deviate and still be training data.
      on_failure: 'stop' the graph, or 'continue' to the next primitive (evaluation).
      progress_check, wrong_way, wrong_way_angle, wrong_way_slack, wrong_way_angle_slack,
        wrong_way_time: the learned primitives' progress check (:class:`ProgressCheck`).
    """

    rate: float = 5.0
    position_only: bool = False
    max_retries: int = 2
    horizons: dict = field(default_factory=dict)  # per-primitive T override; else the policy's T
    contact_speed: float = 0.005  # m/s
    press: float = 0.002  # m pressed past first touch
    contact_timeout: float = 6.0  # s
    move_timeout: float = 15.0  # s
    lift: float = 0.008  # m, before going back to a pre-condition
    hold_tol: float = 0.25  # fraction of a control period
    on_failure: str = "stop"  # 'stop' the graph, or 'continue' to the next primitive (evaluation)
    # progress check of the learned primitives (ProgressCheck): stop when the important state
    # is farther from the target than at the start by wrong_way (m; wrong_way_angle rad for
    # alpha), or by more than the slack for longer than wrong_way_time s
    progress_check: bool = True
    wrong_way: float = 0.003
    wrong_way_angle: float = 0.1
    wrong_way_slack: float = 0.0005
    wrong_way_angle_slack: float = 0.02
    wrong_way_time: float = 0.5

    def __post_init__(self):
        if self.rate <= 0:
            raise ValueError(f"rate must be > 0 Hz, got {self.rate}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.on_failure not in ("stop", "continue"):
            raise ValueError(f"on_failure must be 'stop' or 'continue', got {self.on_failure!r}")
        for k, v in self.horizons.items():
            if k not in LEARNED or int(v) < 1:
                raise ValueError(f"bad horizon override {k}={v}")

    @property
    def period(self) -> float:
        return 1.0 / self.rate

    @property
    def variant(self) -> str:
        return "low_pos" if self.position_only else "low"


class Observer:
    """Pose -> full observation (6,) with finite-difference velocities."""

    def __init__(self):
        self.prev: Pose | None = None
        self.vel = np.zeros(3)

    def reset(self) -> None:
        self.prev, self.vel = None, np.zeros(3)

    def __call__(self, pose: Pose) -> np.ndarray:
        p = pose.as_array()
        if self.prev is not None and pose.t > self.prev.t:
            self.vel = (p - self.prev.as_array()) / (pose.t - self.prev.t)
            self.prev = pose
        elif self.prev is None:
            self.prev = pose
        return np.concatenate([p, self.vel])


@dataclass
class PrimitiveResult:
    """One execution of a primitive.

    Attributes:
      name, status ('transition' | 'fail' | 'error'), reason.
      obs: (n+1, 6) observations (n, or 0, when it ended before observing again).
      actions: (n, 2) commands actually sent (after the safety clamps), m/s, each
        followed by an observation.
      held: (n,) s each command was held before the next pose read (NaN: unknown).
      valid: (n,) bool, the step was held for its period (training data).
    """

    name: str
    status: str  # 'transition' | 'fail' | 'error'
    obs: np.ndarray  # (n+1, 6)
    actions: np.ndarray  # (n, 2) commands actually sent (after the safety clamps)
    reason: str = ""
    held: np.ndarray | None = None
    valid: np.ndarray | None = None
    #: the progress check stopped it: the important state went the wrong way
    wrong_way: bool = False

    def __post_init__(self):
        n = len(self.actions)
        if self.held is None:
            self.held = np.full(n, np.nan)
        if self.valid is None:
            self.valid = np.ones(n, bool)

    @property
    def n_steps(self) -> int:
        return len(self.actions)


@dataclass
class RobotGraphResult:
    """The skill graph on an arm: ``attempts[name]`` counts every execution of each
    primitive (the re-runs on the way back to a pre-condition included);
    ``results`` holds them in order."""

    success: bool
    attempts: dict
    results: list  # PrimitiveResult per execution, in order
    failed_at: str | None = None


def next_tick(robot, tick: float, period: float) -> float:
    """The deadline after ``tick``: ``tick + period``, or now if the loop is already
    past it (an overrun, logged). A late step is followed by one full period, not
    by a burst of catch-up commands sent back to back."""
    tick += period
    now = robot.now()
    if now > tick:
        robot.log.event(now, "overrun", late=now - tick)
        return now
    return tick


def _action(controller: Controller, obs, name: str, robot) -> np.ndarray:
    action = np.asarray(controller(obs), dtype=np.float64)
    if action.shape != (2,):
        robot.stop(reason=f"{name}: bad policy output", shape=list(action.shape))
        raise RobotError(f"the {name} policy returned an action of shape {action.shape}, expected (2,) "
                         "[ydot, zdot]; arm stopped")
    return action


class ProgressCheck:
    """The progress check of a learned primitive: its important state must not go the wrong
    way. With d the distance of the important state from its target and d0 that at the
    primitive's first observation, it trips when ``d - d0`` exceeds ``cfg.wrong_way`` (m;
    ``cfg.wrong_way_angle`` rad for alpha), or exceeds the slack (pose noise) on every
    observation for longer than ``max(cfg.wrong_way_time, 2 periods)``.
    Checked beside the done rule, on the same observations."""

    def __init__(self, spec, cfg: SkillConfig):
        self.i = int(spec.important_idx)
        self.target = float(spec.target[self.i])
        angle = self.i == 2
        self.limit = cfg.wrong_way_angle if angle else cfg.wrong_way
        self.slack = cfg.wrong_way_angle_slack if angle else cfg.wrong_way_slack
        self.time = max(cfg.wrong_way_time, 2 * cfg.period)
        self.unit, self.scale = ("rad", 1.0) if angle else ("mm", 1e3)
        self.name = ("y", "z", "alpha")[self.i] if self.i < 3 else f"state {self.i}"
        self.on = cfg.progress_check
        self.d0: float | None = None
        self.since: float | None = None
        self.tripped = False

    def problem(self, obs, t: float) -> str | None:
        if not self.on:
            return None
        d = abs(float(obs[self.i]) - self.target)
        if self.d0 is None:
            self.d0 = d
            return None
        away = d - self.d0
        if away <= self.slack:
            self.since = None
            return None
        self.since = t if self.since is None else self.since
        if away > self.limit or t - self.since > self.time:
            self.tripped = True
            return (f"moving the wrong way: {self.name} is {self.scale * away:.3g} {self.unit} farther from its "
                    f"target than at the start ({self.scale * d:.3g} vs {self.scale * self.d0:.3g} {self.unit}), "
                    f"for {t - self.since:.2f} s")
        return None


def _sleep_checking(robot, tick: float, progress: ProgressCheck, period: float) -> str | None:
    """``robot.sleep_until(tick)`` in quarter periods, with the progress check on the pose
    between them (a wrong-way motion is stopped within a step, not at its end). Returns
    the check's problem, or None. The pose read is the safety layer's (fresh, in the box)."""
    if progress.on:
        for part in (0.75, 0.5, 0.25):  # a bounded number of checks, each at most once
            t = tick - part * period
            if robot.now() < t:
                robot.sleep_until(t)
                why = progress.problem(robot.latest_pose().as_array(), robot.now())
                if why is not None:
                    return why
    robot.sleep_until(tick)
    return None


def run_primitive(robot, name: str, controller: Controller, horizon: int, cfg: SkillConfig,
                  observer: Observer) -> PrimitiveResult:
    """``horizon`` steps of ``controller`` at ``cfg.rate``; conditions from the primitive spec.
    A workspace exit (from the first pose read on) is the error condition: status 'error'."""
    prims = _primitives()
    spec = prims.get_spec(name)
    robot.log.event(robot.now(), "primitive_start", primitive=name, horizon=horizon)
    obs_l, act_l, t_obs, t_cmd = [], [], [], []
    status, reason = None, ""
    progress = ProgressCheck(spec, cfg)  # the important state must not go the wrong way
    try:
        robot.set_wrist(bool(spec.mode))
        tick = robot.now()
        stopped = False  # the primitive's done condition held: it holds still for the rest of T
        for k in range(horizon):
            obs = observer(robot.latest_pose())
            t_obs.append(robot.now())
            obs_l.append(obs)
            if bool(prims.error(spec, obs)):
                status, reason = "error", f"outside the operating range of {name} at step {k}"
                break
            if (wrong := progress.problem(obs, t_obs[-1])) is not None:
                status, reason = "error", f"{name} at step {k}: {wrong}"
                break
            was_stopped = stopped
            stopped, action = prims.hold_when_done(stopped, prims.done(spec, obs), _action(controller, obs, name, robot))
            stopped, action = bool(stopped), np.asarray(action, np.float64)
            if stopped and not was_stopped:
                robot.log.event(robot.now(), "primitive_done", primitive=name, step=int(k), obs=obs)
            sent = robot.send_velocity(action[0], action[1], primitive=name, step=k, obs=obs, cmd_raw=action)
            t_cmd.append(robot.now())
            act_l.append(sent)
            tick = next_tick(robot, tick, cfg.period)
            if (wrong := _sleep_checking(robot, tick, progress, cfg.period)) is not None:
                status, reason = "error", f"{name} during step {k}: {wrong}"
                break
        else:
            obs_l.append(observer(robot.latest_pose()))
            t_obs.append(robot.now())
    except WorkspaceExit as e:
        status, reason = "error", str(e)
    n = min(len(act_l), len(obs_l) - 1) if obs_l else 0  # steps followed by an observation
    act_l, t_cmd = act_l[:n], t_cmd[:n]
    held = np.array([t_obs[k + 1] - t_cmd[k] for k in range(n)], dtype=np.float64)
    late = np.array([t_cmd[k] - t_obs[k] for k in range(n)], dtype=np.float64)
    valid = (np.abs(held - cfg.period) <= cfg.hold_tol * cfg.period) & (late <= cfg.hold_tol * cfg.period)
    for k in np.flatnonzero(~valid):
        robot.log.event(robot.now(), "step_not_held", primitive=name, step=int(k), held=float(held[k]),
                        late=float(late[k]), period=cfg.period)
    final = obs_l[-1] if obs_l else None  # None: the box was left before the first observation
    if status is None:
        ok = bool(prims.transition(spec, final))
        status = "transition" if ok else "fail"
        if not ok:
            reason = f"transition condition not met at T (error {np.abs(final - np.asarray(spec.target))[spec.important_idx]:.4g})"
    if status != "transition":
        robot.stop(reason=f"{name}: {status}")
    robot.log.event(robot.now(), "primitive_end", primitive=name, status=status, reason=reason, final_obs=final,
                    success=final is not None and bool(prims.success(spec, final)))
    return PrimitiveResult(name, status, np.asarray(obs_l).reshape(-1, 6), np.asarray(act_l).reshape(-1, 2), reason,
                           held=held, valid=valid, wrong_way=progress.tripped)


def _ended_before_first_step(robot, name: str, status: str, reason: str, obs=None) -> PrimitiveResult:
    """The result (logged) of a primitive that ended before its first command."""
    extra = {} if obs is None else {"final_obs": obs}
    robot.log.event(robot.now(), "primitive_end", primitive=name, status=status, reason=reason, **extra)
    observed = np.zeros((0, 6)) if obs is None else np.asarray(obs)[None]
    return PrimitiveResult(name, status, observed, np.zeros((0, 2)), reason)


def _workspace_error(robot, name: str, e: WorkspaceExit) -> PrimitiveResult:
    """The result of a primitive that left the box before its first observation: the error condition."""
    return _ended_before_first_step(robot, name, "error", str(e))


def approach(robot, cfg: SkillConfig, observer: Observer) -> PrimitiveResult:
    """Rigid wrist; position control to the approach target. A workspace exit: status 'error'."""
    try:
        return _approach(robot, cfg, observer)
    except WorkspaceExit as e:
        return _workspace_error(robot, "approach", e)


def _approach(robot, cfg: SkillConfig, observer: Observer) -> PrimitiveResult:
    prims = _primitives()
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
        return _workspace_error(robot, "contact", e)


def _contact(robot, cfg: SkillConfig, observer: Observer) -> PrimitiveResult:
    prims = _primitives()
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


def reach_start(robot, primitive: str, policies: dict, horizons: dict, cfg: SkillConfig,
                observer: Observer, results: list | None = None) -> bool:
    """Run approach, contact and the learned primitives before ``primitive``; True if all
    transitioned (the pre-condition of ``primitive`` is then checked by the caller)."""
    results = [] if results is None else results
    for res_fn in (approach, contact):
        r = res_fn(robot, cfg, observer)
        results.append(r)
        if r.status != "transition":
            return False
    for p in LEARNED[: LEARNED.index(primitive)]:
        r = run_primitive(robot, p, policies[p], horizons[p], cfg, observer)
        results.append(r)
        if r.status != "transition":
            return False
    return True


def warm_up(controllers: dict | None = None) -> None:
    """Call the learned primitives' conditions (and the pure ``controllers`` given)
    once, before the arm moves: first calls compile (about a second), which would
    otherwise delay a primitive's first step. The skill graph warms the conditions
    only (a caller's controller may keep state); the restored and the fresh
    policies are warmed when they are built."""
    prims = _primitives()
    for p in LEARNED:
        spec = prims.get_spec(p)
        obs = np.asarray(spec.target, dtype=np.float64)
        for cond in (prims.precondition, prims.error, prims.transition, prims.success):
            bool(cond(spec, obs))
        if controllers and p in controllers:
            np.asarray(controllers[p](obs))


def _attempts(results: list) -> dict:
    return {p: sum(r.name == p for r in results) for p in ORDER}


def run_robot_skill_graph(robot, policies: dict, horizons: dict, cfg: SkillConfig) -> RobotGraphResult:
    """The whole graph on an arm (host loop), with conditions and retries.

    Args:
      robot: the :class:`~.safety.SafeRobot` (or any robot interface with a ``log``).
      policies: ``{primitive: controller}``, obs (6,) -> command (2,) m/s, for
        fit, align, insertion; compiled already (their first call is not warmed here).
      horizons: ``{primitive: T}``.
      cfg: the run's :class:`SkillConfig`.

    Returns:
      :class:`RobotGraphResult`.

    Raises:
      ValueError: a learned primitive has no policy.
      RobotError: the safety layer stopped the arm (MoveDiverged, StalePose, ...).
    """
    prims = _primitives()
    missing = [p for p in LEARNED if p not in policies]
    if missing:
        raise ValueError(f"no policy for primitive(s) {missing}")
    warm_up()
    observer = Observer()
    results: list[PrimitiveResult] = []
    graph_ok = True
    failed_at = None
    # n1, n2: a failed approach or contact goes back through approach
    fails = {"approach": 0, "contact": 0}
    while True:
        r = approach(robot, cfg, observer)
        results.append(r)
        if r.status == "transition":
            r = contact(robot, cfg, observer)
            results.append(r)
            if r.status == "transition":
                break
        fails[r.name] += 1
        if fails[r.name] > cfg.max_retries:
            attempts = _attempts(results)
            robot.log.event(robot.now(), "graph_end", success=False, failed_at=r.name, attempts=attempts)
            return RobotGraphResult(False, attempts, results, r.name)
        robot.log.event(robot.now(), "back_to_precondition", primitive=r.name, attempt=fails[r.name])
        lift(robot, cfg)
    # n3..n5
    for i, p in enumerate(LEARNED):
        spec = prims.get_spec(p)
        done = False
        wrong_ways = 0
        for attempt in range(cfg.max_retries + 1):
            if attempt > 0:  # back to the pre-condition
                last = results[-1] if results else None
                went_wrong = last is not None and last.name == p and last.wrong_way
                wrong_ways += went_wrong
                if wrong_ways >= 2:  # the axes were checked after the first: the policy drives it so
                    robot.log.event(robot.now(), "no_retry", primitive=p, reason="wrong way twice")
                    break
                robot.log.event(robot.now(), "back_to_precondition", primitive=p, attempt=attempt)
                lift(robot, cfg)
                if went_wrong:  # never repeat a wrong-way motion: check its command axes first
                    check_command_axes(robot, spec)
                sub: list = []
                reached = reach_start(robot, p, policies, horizons, cfg, observer, sub)
                results.extend(sub)
                if not reached:
                    continue
            try:
                obs0 = observer(robot.latest_pose())
            except WorkspaceExit as e:  # the error condition, before the first step
                results.append(_workspace_error(robot, p, e))
                continue
            satisfied = bool(prims.precondition(spec, obs0))
            robot.log.event(robot.now(), "precondition", primitive=p, satisfied=satisfied, obs=obs0)
            if not satisfied:  # as in the simulated graph: the hand-over did not hold
                results.append(_ended_before_first_step(robot, p, "fail", "pre-condition not met at the start",
                                                        obs0))
                continue
            r = run_primitive(robot, p, policies[p], horizons[p], cfg, observer)
            results.append(r)
            if r.status == "transition":
                done = True
                break
        if not done:
            graph_ok = False
            failed_at = failed_at or p
            if cfg.on_failure == "stop":
                break
    robot.stop(reason="graph end")
    attempts = _attempts(results)
    robot.log.event(robot.now(), "graph_end", success=graph_ok, failed_at=failed_at, attempts=attempts)
    return RobotGraphResult(graph_ok, attempts, results, failed_at)


# --------------------------------------------------------------------------- policies


@dataclass
class LoadedPolicy:
    """A deployable controller: obs (6,) -> command (2,) m/s, already compiled.

    Attributes:
      controller: the policy as a host function.
      horizon: T it was trained with (steps).
      control_hz: rate it was trained at (Hz).
      source: where it came from (for the run log).
    """

    controller: Controller
    horizon: int
    control_hz: float
    source: str


def warmed(policies: dict) -> dict:
    """Call each ``{primitive: LoadedPolicy}`` once on its primitive's target (the first
    call compiles; it must not happen while the arm moves). Returns ``policies``."""
    warm_up({p: lp.controller for p, lp in policies.items()})
    return policies


def horizons_for(policies: dict, cfg: SkillConfig) -> dict:
    """``{primitive: T}``: ``cfg.horizons`` where given, else each policy's own."""
    return {p: int(cfg.horizons.get(p, policies[p].horizon)) for p in LEARNED}


__all__ = ["SkillConfig", "Observer", "ProgressCheck", "check_command_axes", "run_primitive", "next_tick", "warm_up", "run_robot_skill_graph",
           "RobotGraphResult", "PrimitiveResult", "reach_start", "approach",
           "contact", "lift", "warmed", "horizons_for", "LoadedPolicy",
           "REAL_ROBOT_HORIZONS"]
