"""Safety layer, always on: wraps any backend.

:class:`SafeRobot` is itself a :class:`~.interface.RobotInterface`; the runner and
the learner only ever talk to it. What it guarantees:

- **Velocity clamp**: each command axis is clipped to ``|v| <= v_max``.
- **Acceleration clamp**: a command differs from the previous one by at most
  the per-step limit ``min(a_max * period, max_step_fraction * v_max)`` per axis,
  scaled by the share of a period since the previous command (so it acts at every
  rate). Stopping is exempt: :meth:`stop` always sends zero at once.
- **Workspace box** on (y, z, alpha): a pose outside it stops the arm and raises
  :class:`~.interface.WorkspaceExit` (the skill graph's error condition: the
  runner then goes back to the pre-condition, through :meth:`recover_motion`,
  which moves with the box check relaxed to the recovery box).
- **Watchdog**: a pose older than ``stale_periods`` control periods (2 by
  default), one stamped that far in the future or with a non-finite time
  stamp, or a dropped connection stops the arm and raises
  :class:`~.interface.StalePose` / :class:`~.interface.ConnectionLost`. Every
  command checks first; on a real-time backend a background thread also checks
  every half period, so the arm stops even if the main loop hangs (it also
  stops the arm when no new command came for ``stale_periods`` periods).
- **First pose**: entering the context waits (bounded, ``first_pose_timeout``
  s of wall time on a real-time backend) for the first fresh pose, and raises
  :class:`~.interface.StalePose` naming the wait if none came.
- **Malformed pose messages** (a backend's ``pose_fault()``) stop the arm and
  raise :class:`~.interface.BadPose` at the next pose read or watchdog tick.
- **Stop on exit**: used as a context manager it stops the arm on any exception,
  including ``KeyboardInterrupt`` (Ctrl-C), and on normal exit.
- Everything (ticks, clamps, trips, exceptions) goes to the :class:`~.runlog.RunLog`.

The limits themselves are a :class:`~.safety_limits.SafetyConfig`, which refuses
limits that would void these guarantees.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from .interface import (
    BadPose,
    ConnectionLost,
    Pose,
    RobotError,
    SafetyTripped,
    StalePose,
    WorkspaceExit,
    ProgressMonitor,
    servo_to,
)
from .runlog import RunLog
from .safety_limits import SafetyConfig

@dataclass
class _State:
    last_cmd: np.ndarray = field(default_factory=lambda: np.zeros(2))
    last_cmd_t: float | None = None
    moving: bool = False
    tripped: str | None = None
    trip_detail: str | None = None


class SafeRobot:
    """Wraps a backend with clamps, workspace box, watchdog and stop-on-exit."""

    def __init__(self, backend, config: SafetyConfig, log: RunLog, *, watchdog_thread: bool | None = None,
                 first_pose_timeout: float = 5.0):
        """Args:
          backend: any :class:`~.interface.RobotInterface`.
          config: the limits.
          log: where ticks and events go.
          watchdog_thread: run the background watchdog (default: on real-time backends).
          first_pose_timeout: s (wall time) that entering the context waits for the
            first fresh pose on a real-time backend; a simulated backend is checked once.
        """
        if not (first_pose_timeout >= 0 and np.isfinite(first_pose_timeout)):
            raise ValueError(f"first_pose_timeout must be finite and >= 0, got {first_pose_timeout}")
        self.first_pose_timeout = float(first_pose_timeout)
        #: None before any stop; True when the last stop reached the backend; False when it
        #: raised (``stop_error`` says why): the arm may then still be moving.
        self.stop_delivered: bool | None = None
        self.stop_error: str | None = None
        self.backend = backend
        self.config = config
        self.log = log
        self.simulated = bool(backend.simulated)
        self._s = _State()
        self._lock = threading.RLock()
        self._thread_on = (not self.simulated) if watchdog_thread is None else watchdog_thread
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self._check_box = True
        self._last_good: Pose | None = None  # the last pose with finite coordinates
        self._bad_frame_t: float | None = None
        #: frames with a non-finite coordinate that were skipped
        self.bad_frames = 0
        #: None until the final stop was checked; True when the arm's own state confirmed it
        #: (fresh poses showed it still; on a simulated backend, a delivered stop); False:
        #: sent, not confirmed (``stop_confirm_detail`` says what was seen).
        self.stop_confirmed: bool | None = None
        self.stop_confirm_detail: str | None = None
        #: backend time of the last stop sent, and of entering the context
        self.stop_sent_at: float | None = None
        self.started_at: float | None = None

    # --- lifecycle -----------------------------------------------------------------
    def __enter__(self):
        """Wait for the first fresh pose (:meth:`wait_for_pose`), then start the watchdog.

        Raises:
          StalePose: no fresh pose within ``first_pose_timeout`` (arm stopped).
          BadPose, ConnectionLost: as from :meth:`latest_pose`.
        """
        self.started_at = self._now_safe()
        self.log.event(self.started_at, "start", backend=type(self.backend).__name__,
                       safety=self.config.__dict__)
        try:
            self.wait_for_pose(self.first_pose_timeout)
        except BaseException as e:
            self.__exit__(type(e), e, None)
            raise
        if self._thread_on and self._thread is None:
            self._thread = threading.Thread(target=self._watchdog_loop, name="robot-watchdog", daemon=True)
            self._thread.start()
        return self

    def wait_for_pose(self, timeout: float) -> Pose:
        """Block until the backend has a fresh pose (at most ``timeout`` s of wall time on a
        real-time backend; a simulated one is checked once) and return it. Only its
        freshness is checked here (the box and finiteness at the first use).

        Raises:
          StalePose: none within ``timeout`` (the message names the last problem).
          BadPose, ConnectionLost: a malformed pose message, or no connection.
        """
        import time

        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                fault = self._pose_fault()
                if fault is None and self.backend.connected:
                    pose = self.backend.latest_pose()
                    problem = self.config.pose_problem(pose, self.now())
                    if problem is None:
                        self.log.event(self.now(), "first_pose", pose=pose.to_json())
                        return pose
            if fault is not None or not self.backend.connected or self.simulated or time.monotonic() >= deadline:
                break
            time.sleep(0.01)
        if fault is not None or not self.backend.connected:
            return self.latest_pose()  # raises BadPose / ConnectionLost with the reason
        source = getattr(self.backend, "pose_source", "the backend")
        self._trip("stale pose", problem=problem)
        raise StalePose(f"no fresh pose from {source} within {timeout:g} s of connecting ({problem}); "
                        "is the pose stream publishing?")

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.log.event(self._now_safe(), "exception", type=exc_type.__name__, message=str(exc))
        self._halt.set()
        if self._thread is not None:
            self._thread.join(timeout=2 * self.config.period + 1.0)
        try:
            self.stop(reason="exit" if exc_type is None else f"exit on {exc_type.__name__}")
            self.confirm_stop()
        except Exception as e:
            self.log.event(self._now_safe(), "stop_failed", error=f"{type(e).__name__}: {e}")
            if exc_type is None:
                raise
            # keep the original error; the failed stop is in the log (and the message says why)
        except KeyboardInterrupt:  # a second Ctrl-C while confirming: the stop was sent
            if self.stop_confirmed is None:
                self.stop_confirmed, self.stop_confirm_detail = False, "interrupted while confirming"
            if exc_type is None:
                raise
        finally:
            self.log.event(self._now_safe(), "end")
        return False  # never swallow

    # --- interface -----------------------------------------------------------------
    def now(self) -> float:
        return self.backend.now()

    @property
    def connected(self) -> bool:
        return self.backend.connected

    def sleep_until(self, t: float) -> None:
        self.backend.sleep_until(t)

    def close(self) -> None:
        self.stop(reason="close")
        self.backend.close()

    def set_wrist(self, soft: bool) -> None:
        self.check()
        self.log.event(self.now(), "wrist", soft=bool(soft))
        self.backend.set_wrist(soft)

    def latest_pose(self) -> Pose:
        """The latest pose, checked: fresh, connected, inside the workspace box."""
        with self._lock:
            if self._s.tripped is not None:
                cls = {"connection lost": ConnectionLost, "stale pose": StalePose,
                       "bad pose message": BadPose}.get(self._s.tripped, SafetyTripped)
                detail = f" ({self._s.trip_detail})" if self._s.trip_detail else ""
                raise cls(f"watchdog stopped the arm: {self._s.tripped}{detail}")
            fault = self._pose_fault()
            if fault is not None:
                self._trip("bad pose message", problem=fault)
                raise BadPose(f"{fault}; arm stopped")
            if not self.backend.connected:
                self._trip("connection lost")
                raise ConnectionLost("connection to the arm dropped; arm stopped")
            pose = self.backend.latest_pose()
            now = self.now()
            problem = self.config.pose_problem(pose, now)
            if problem is not None:
                self._trip("stale pose", problem=problem)
                raise StalePose(f"{problem}; arm stopped")
            if not np.all(np.isfinite(pose.as_array())):  # lost tracking: checked even with the box relaxed
                pose = self._skip_bad_frame(pose, now)
            else:
                self._last_good = pose
            if self._check_box and not self.config.inside(pose):
                self.stop(reason="workspace exit", pose=pose.to_json())
                raise WorkspaceExit(f"pose {pose.as_array().round(4).tolist()} left the workspace box; arm stopped")
            return pose

    def check(self) -> Pose:
        return self.latest_pose()

    def coordinate_name(self, name: str) -> str:
        """A task coordinate with its source, e.g. ``y (mocap -x)`` (the backend's
        ``describe_coordinate``, where it has one)."""
        describe = getattr(self.backend, "describe_coordinate", None)
        where = describe(name) if callable(describe) else None
        return f"{name} ({where})" if where else name

    def _skip_bad_frame(self, pose: Pose, now: float) -> Pose:
        """A frame with a non-finite coordinate (lost tracking) is skipped: the last finite
        pose stands in for it while that is fresh (the stale limit bounds the wait for the
        next good frame). Then, or without a finite pose before it, stop and raise
        :class:`~.interface.WorkspaceExit` naming the lost coordinate(s)."""
        lost = [self.coordinate_name(n) for n, v in zip(("y", "z", "alpha"), pose.as_array()) if not np.isfinite(v)]
        what = f"pose {', '.join(lost)} {'is' if len(lost) == 1 else 'are'} not finite (tracking lost?)"
        good = self._last_good
        if good is not None and self.config.pose_problem(good, now) is None:
            if self._bad_frame_t != pose.t:
                self._bad_frame_t = pose.t
                self.bad_frames += 1
                self.log.event(now, "bad_frame", lost=lost, pose=pose.to_json(), using=good.to_json())
            return good
        if good is None:
            why = what
        else:
            why = (f"{what} for {now - good.t:.3f} s: no finite pose within the stale limit "
                   f"({self.config.stale_after:.3f} s)")
        self.stop(reason="non-finite pose", pose=pose.to_json(), lost=lost)
        raise WorkspaceExit(f"{why}; arm stopped")

    def send_velocity(self, ydot: float, zdot: float, **log_extra) -> np.ndarray:
        """Clamp and send; returns the command actually sent."""
        with self._lock:
            pose = self.latest_pose()
            raw = np.array([ydot, zdot], dtype=np.float64)
            if not np.all(np.isfinite(raw)):
                self.stop(reason="non-finite command", cmd_raw=raw.tolist())
                raise RobotError(f"non-finite velocity command {raw.tolist()}; arm stopped")
            now = self.now()
            v_max = np.asarray(self.config.v_max)
            cmd = np.clip(raw, -v_max, v_max)
            # per-step limit from the period (min(a_max * period, max_step_fraction * v_max)), scaled by
            # the share of a period since the last command (a full period after a stop)
            dt = self.config.period if self._s.last_cmd_t is None else min(now - self._s.last_cmd_t, self.config.period)
            dv = self.config.step_limit * ((dt / self.config.period) if dt > 0 else 0.0)  # a NaN clock: dv = 0
            cmd = np.clip(cmd, self._s.last_cmd - dv, self._s.last_cmd + dv)
            if not np.all(np.isfinite(cmd)):  # the limits are checked finite; this is the last line of defence
                self.stop(reason="non-finite clamped command", cmd_raw=raw.tolist(), cmd=cmd.tolist())
                raise RobotError(f"clamped velocity command {cmd.tolist()} is not finite; arm stopped")
            if not np.allclose(cmd, raw):
                self.log.event(now, "clamp", cmd_raw=raw.tolist(), cmd=cmd.tolist())
            self.backend.send_velocity(float(cmd[0]), float(cmd[1]))
            self._s.last_cmd, self._s.last_cmd_t = cmd, now
            self._s.moving = bool(np.any(cmd != 0.0))
            self.log.tick(now, pose, cmd, **log_extra)
            return cmd

    def stop(self, reason: str = "stop", **fields) -> None:
        """Zero velocity at once. The next command is clamped against zero with a full
        period's allowance (``a_max * period``), as a command held for that period
        (not against dt = 0, which would clamp it to 0)."""
        with self._lock:
            self._s.last_cmd = np.zeros(2)
            self._s.last_cmd_t = None
            self._s.moving = False
            try:
                self.backend.stop()
            except BaseException as e:
                self.stop_delivered, self.stop_error = False, f"{type(e).__name__}: {e}"
                self.log.event(self._now_safe(), "stop", reason=reason, delivered=False, error=self.stop_error,
                               **fields)
                raise
            self.stop_delivered, self.stop_error = True, None
            self.stop_sent_at = self._now_safe()
            self.log.event(self.stop_sent_at, "stop", reason=reason, delivered=True, **fields)

    def confirm_stop(self, timeout: float | None = None, still_speed: float = 0.002) -> bool:
        """Whether the arm's own state confirms the last stop: two consecutive fresh poses,
        received after the stop was sent, at most ``still_speed`` m/s apart. Waits up to
        ``timeout`` s of wall time (default: 1 s or 5 control periods, whichever is longer).
        On a simulated backend a delivered stop is confirmed (the model applied it). Sets
        :attr:`stop_confirmed` and :attr:`stop_confirm_detail`, logs ``stop_confirmed``."""
        import time

        if self.stop_delivered is not True:
            self.stop_confirmed, self.stop_confirm_detail = False, "the zero-velocity command was not sent"
            return False
        if self.simulated:
            self.stop_confirmed, self.stop_confirm_detail = True, "simulated backend: the model applied it"
            self.log.event(self._now_safe(), "stop_confirmed", confirmed=True, detail=self.stop_confirm_detail)
            return True
        timeout = max(1.0, 5 * self.config.period) if timeout is None else timeout
        t_sent = self.stop_sent_at
        deadline = time.monotonic() + timeout
        prev, frames, speed = None, 0, None
        ok = False
        while time.monotonic() < deadline:
            try:
                p = self.backend.latest_pose() if self.backend.connected else None
            except Exception:  # noqa: BLE001 - a failing backend confirms nothing
                p = None
            if p is not None and t_sent is not None and p.t > t_sent and np.all(np.isfinite(p.as_array()[:2])):
                if prev is None or p.t > prev.t:
                    frames += 1
                    if prev is not None:
                        speed = float(np.hypot(*(p.as_array()[:2] - prev.as_array()[:2])) / (p.t - prev.t))
                        if speed <= still_speed:
                            ok = True
                            break
                    prev = p
            time.sleep(0.005)
        waited = timeout if not ok else None
        if ok:
            detail = f"the pose stopped changing ({1e3 * speed:.1f} mm/s)"
        elif frames == 0:
            detail = f"no fresh pose in {waited:g} s after the zero-velocity command"
        elif speed is None:
            detail = f"only one fresh pose in {waited:g} s after the zero-velocity command"
        else:
            detail = f"the pose still moved at {1e3 * speed:.1f} mm/s {waited:g} s after the zero-velocity command"
        self.stop_confirmed, self.stop_confirm_detail = ok, detail
        self.log.event(self._now_safe(), "stop_confirmed", confirmed=ok, detail=detail)
        return ok

    def move_to(self, y: float, z: float, tol: float | None = None, timeout: float = 10.0, *,
                axes: str = "yz") -> bool:
        """Pre-designed position control, by velocity servoing through the clamps, at 4x
        the control rate, with a progress check (:class:`~.interface.ProgressMonitor`:
        moving away from the goal for 3 ticks, or no progress for 1 s, stops the move).

        Args:
          y, z: goal in the task frame (m).
          tol: m (default ``config.servo_tol``).
          timeout: s of backend time.
          axes: ``"yz"``, or ``"z"`` for a vertical move to height ``z`` (y not
            servoed; see :func:`~.interface.servo_to`).

        Returns:
          True if reached within ``tol``, False on the time-out (arm stopped).

        Raises:
          MoveDiverged: the move diverged or stalled (arm stopped); and the errors of
          :meth:`latest_pose` / :meth:`send_velocity`.
        """
        tol = self.config.servo_tol if tol is None else tol
        self.log.event(self.now(), "move_to", target=[y, z], tol=tol, axes=axes)
        what = f"move to (y, z) = ({1e3 * y:.1f}, {1e3 * z:.1f}) mm" if axes == "yz" else f"move to z = {1e3 * z:.1f} mm"
        ok = servo_to(self, y, z, tol=tol, timeout=timeout, gain=self.config.servo_gain,
                      period=self.config.period / 4, monitor=ProgressMonitor(what), axes=axes)
        self.log.event(self.now(), "move_to_done", reached=ok)
        return ok

    def recovery_goal(self, y: float, z: float, lift: float, margin: float = 0.005) -> tuple[float, float]:
        """Where a recovery move from (y, z) goes: ``lift`` m above the tip or above the
        surface (z = 0), whichever is higher (a peg in the hole comes out of it), then
        inside the workspace box shrunk by ``margin`` m per side (less where the box is
        narrower), so that the next move starts with the box check on. Returns (y, z) in m."""
        lo, hi = np.asarray(self.config.box_low[:2]), np.asarray(self.config.box_high[:2])
        m = np.minimum(margin, 0.25 * (hi - lo))
        goal = np.clip(np.array([y, max(z, 0.0) + lift]), lo + m, hi - m)
        return float(goal[0]), float(goal[1])

    def recover_motion(self):
        """Context in which the workspace box is not enforced (for the move back to the
        pre-condition after a workspace exit; velocity clamps and the watchdog stay on)."""
        robot = self

        class _Ctx:
            def __enter__(self_):
                robot._check_box = False

            def __exit__(self_, *exc):
                robot._check_box = True
                return False

        return _Ctx()

    # --- internals -----------------------------------------------------------------
    def _now_safe(self) -> float:
        try:
            return float(self.backend.now())
        except Exception:  # noqa: BLE001 - logging must not mask the real error
            return float("nan")

    def _pose_fault(self) -> str | None:
        fault = getattr(self.backend, "pose_fault", None)
        return fault() if callable(fault) else None

    def _trip(self, reason: str, **fields) -> None:
        """Stop and latch: every later pose read or command raises (the run ends)."""
        self._s.tripped = reason
        self._s.trip_detail = fields.get("problem")
        self.stop(reason=reason, **fields)
        self.log.event(self._now_safe(), "watchdog", reason=reason, **fields)

    def _watchdog_loop(self) -> None:
        half = self.config.period / 2
        while not self._halt.wait(half):
            with self._lock:
                if not self._s.moving:
                    continue
                now = self._now_safe()
                reason, problem = None, None
                if not self.backend.connected:
                    reason = "connection lost"
                elif (problem := self._pose_fault()) is not None:
                    reason = "bad pose message"
                else:
                    if (problem := self.config.pose_problem(self.backend.latest_pose(), now)) is not None:
                        reason = "stale pose"
                    elif self._s.last_cmd_t is not None and now - self._s.last_cmd_t > self.config.stale_after:
                        reason = "no command refresh"
                        problem = f"no new command for {now - self._s.last_cmd_t:.3f} s"
                if reason is not None:
                    try:
                        self._trip(reason, **({} if problem is None else {"problem": problem}))
                    except Exception as e:  # noqa: BLE001 - keep watching; the main loop sees `tripped`
                        self.log.event(now, "watchdog_stop_failed", error=repr(e))
