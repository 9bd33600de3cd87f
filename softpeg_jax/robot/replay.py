"""Replay backend: plays back the poses of a logged run (``robot_log.jsonl``).

The clock starts at the first logged pose; :meth:`sleep_until` jumps it
forward; :meth:`latest_pose` returns the last logged pose measured at or before
``now()``. Commands are recorded (``sent``) and are not fed back: the poses are
open loop, as logged. Once the log runs out the pose goes stale and the safety
watchdog stops the run, as it would on a frozen mocap stream. Use it to check
the runner/safety pipeline offline and to compare a policy's commands with the
logged ones (:meth:`logged_command_at`).
"""

from __future__ import annotations

import bisect
from pathlib import Path

from .interface import Pose, VelocityServoMixin
from .runlog import read_log

LOG_NAME = "robot_log.jsonl"
_EPS = 1e-9  # s: logged stamps are sums of float periods


def find_log(path: str | Path) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / LOG_NAME
    if not p.is_file():
        raise FileNotFoundError(f"no robot log to replay at {p} (expected a {LOG_NAME} or a folder holding one)")
    return p


class ReplayBackend(VelocityServoMixin):
    simulated = True

    def __init__(self, log_path: str | Path):
        self.path = find_log(log_path)
        records = read_log(self.path)
        ticks = [r for r in records if r.get("kind") == "tick" and r.get("pose") is not None]
        if not ticks:
            raise ValueError(f"{self.path} has no logged poses to replay")
        poses = sorted({tuple(r["pose"]) for r in ticks})
        self._poses = [Pose(*p) for p in poses]
        self._pose_t = [p.t for p in self._poses]
        self._cmds = sorted((r["t"], tuple(r["cmd"])) for r in ticks)
        self._cmd_t = [c[0] for c in self._cmds]
        self.t = self._pose_t[0]
        self.sent: list[tuple[float, float, float]] = []
        self.wrist_calls: list[bool] = []

    @property
    def end_time(self) -> float:
        return self._pose_t[-1]

    def now(self) -> float:
        return self.t

    def latest_pose(self) -> Pose | None:
        i = bisect.bisect_right(self._pose_t, self.t + _EPS) - 1
        return self._poses[i] if i >= 0 else None

    def logged_command_at(self, t: float) -> tuple[float, float] | None:
        i = bisect.bisect_right(self._cmd_t, t + _EPS) - 1
        return self._cmds[i][1] if i >= 0 else None

    def send_velocity(self, ydot: float, zdot: float) -> None:
        self.sent.append((self.t, float(ydot), float(zdot)))

    def set_wrist(self, soft: bool) -> None:
        self.wrist_calls.append(bool(soft))

    def stop(self) -> None:
        self.sent.append((self.t, 0.0, 0.0))

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)

    @property
    def connected(self) -> bool:
        return True

    def close(self) -> None:
        pass
