"""One primitive on an arm: the skill configuration, observations, results, and the
fixed-rate rollout of a learned primitive.

- **fit / align / insertion** (soft wrist, velocity control): ``T`` steps at the
  fixed rate of ``obs -> policy(obs) -> send_velocity`` (:func:`run_primitive`);
  at a step whose observation meets the primitive's done condition (its
  success) it sends zero velocity (``primitives.hold_while_done``, the
  simulator's rule); the error condition (or a workspace-box exit from the safety
  layer) aborts the primitive; after ``T`` steps the transition condition decides
  (the skill graph, :mod:`.skills`, goes on or retries).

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

A :class:`LoadedPolicy` is a deployable controller with the ``T`` and the rate
it was trained at.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from softpeg_jax.names import LEARNED

from .interface import Pose, RobotError, WorkspaceExit


#: T of the paper's real-robot experiment at 5 Hz (Sec. V-B).
REAL_ROBOT_HORIZONS = {"fit": 10, "align": 10, "insertion": 15}

Controller = Callable[[np.ndarray], np.ndarray]


def load_primitives():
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
    prims = load_primitives()
    spec = prims.get_spec(name)
    robot.log.event(robot.now(), "primitive_start", primitive=name, horizon=horizon)
    obs_l, act_l, t_obs, t_cmd = [], [], [], []
    status, reason = None, ""
    progress = ProgressCheck(spec, cfg)  # the important state must not go the wrong way
    try:
        robot.set_wrist(bool(spec.mode))
        tick = robot.now()
        stopped = False  # the primitive's done condition held before this step: it holds still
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
            stopped, action = prims.hold_while_done(prims.done(spec, obs), _action(controller, obs, name, robot))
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


def ended_before_first_step(robot, name: str, status: str, reason: str, obs=None) -> PrimitiveResult:
    """The result (logged) of a primitive that ended before its first command."""
    extra = {} if obs is None else {"final_obs": obs}
    robot.log.event(robot.now(), "primitive_end", primitive=name, status=status, reason=reason, **extra)
    observed = np.zeros((0, 6)) if obs is None else np.asarray(obs)[None]
    return PrimitiveResult(name, status, observed, np.zeros((0, 2)), reason)


def workspace_error(robot, name: str, e: WorkspaceExit) -> PrimitiveResult:
    """The result of a primitive that left the box before its first observation: the error condition."""
    return ended_before_first_step(robot, name, "error", str(e))


def warm_up(controllers: dict | None = None) -> None:
    """Call the learned primitives' conditions (and the pure ``controllers`` given)
    once, before the arm moves: first calls compile (about a second), which would
    otherwise delay a primitive's first step. The skill graph warms the conditions
    only (a caller's controller may keep state); the restored and the fresh
    policies are warmed when they are built."""
    prims = load_primitives()
    for p in LEARNED:
        spec = prims.get_spec(p)
        obs = np.asarray(spec.target, dtype=np.float64)
        for cond in (prims.precondition, prims.error, prims.transition, prims.success):
            bool(cond(spec, obs))
        if controllers and p in controllers:
            np.asarray(controllers[p](obs))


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
