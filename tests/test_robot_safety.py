"""Safety layer, run log, replay and observer on the kinematic test arm (no MJX, no jax jit)."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest

from softpeg_jax.robot.interface import (
    ConnectionLost,
    Pose,
    RobotError,
    RobotInterface,
    StalePose,
    WorkspaceExit,
)
from softpeg_jax.robot.kinematic import KinematicArm, KinematicBackend
from softpeg_jax.robot.replay import ReplayBackend
from softpeg_jax.fileio import atomic_save_npz, atomic_write_json
from softpeg_jax.robot.runlog import RunLog, read_log
from softpeg_jax.robot.safety import SafeRobot, SafetyConfig
from softpeg_jax.robot.skills import Observer

CFG = SafetyConfig(period=0.2, v_max=(0.02, 0.02), a_max=(0.1, 0.1), stale_periods=2.0, max_step_fraction=1.0)


def events(path, name=None):
    return [r for r in read_log(path) if r["kind"] == "event" and (name is None or r["event"] == name)]


def test_backends_implement_the_interface(tmp_path):
    assert isinstance(KinematicBackend(), RobotInterface)
    with RunLog(tmp_path / "l.jsonl") as log:
        assert isinstance(SafeRobot(KinematicBackend(), CFG, log), RobotInterface)


def test_velocity_and_acceleration_clamps(tmp_path):
    b = KinematicBackend()
    log = RunLog(tmp_path / "robot_log.jsonl")
    with SafeRobot(b, CFG, log) as r:
        r.sleep_until(0.2)
        sent = r.send_velocity(1.0, -1.0)  # 1 m/s: far over v_max, and a jump from rest
        # from rest, one period allows a_max * period = 0.02 m/s
        np.testing.assert_allclose(sent, [0.02, -0.02])
        r.sleep_until(0.3)
        sent = r.send_velocity(-1.0, 0.0)  # reversal: limited by a_max * 0.1 s per axis
        np.testing.assert_allclose(sent, [0.01, -0.01])
        assert b.sent[-1][1:] == pytest.approx((0.01, -0.01))
        for k in range(4, 12):
            r.sleep_until(0.1 * k)
            sent = r.send_velocity(5.0, 5.0)
        np.testing.assert_allclose(sent, [0.02, 0.02])  # settles at v_max, never above
        assert max(abs(v) for _, vy, vz in b.sent for v in (vy, vz)) <= 0.02 + 1e-12
    log.close()
    clamps = events(tmp_path / "robot_log.jsonl", "clamp")
    assert clamps and clamps[0]["cmd_raw"] == [1.0, -1.0] and clamps[0]["cmd"] == [0.02, -0.02]
    assert b.sent[-1][1:] == (0.0, 0.0)  # stopped on exit


def test_non_finite_command_stops(tmp_path):
    b = KinematicBackend()
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, CFG, log) as r:
        r.send_velocity(0.01, 0.0)
        with pytest.raises(RobotError, match="non-finite"):
            r.send_velocity(float("nan"), 0.0)
        assert b.sent[-1][1:] == (0.0, 0.0)


def test_workspace_exit_stops_and_raises(tmp_path):
    b = KinematicBackend(KinematicArm(y=0.0, z=0.05))
    cfg = SafetyConfig(period=0.1, box_low=(-0.01, 0.0, -1.0), box_high=(0.01, 0.1, 1.0))
    log = RunLog(tmp_path / "l.jsonl")
    with pytest.raises(WorkspaceExit, match="left the workspace box"):
        with SafeRobot(b, cfg, log) as r:
            t = 0.0
            for _ in range(200):
                r.send_velocity(0.03, 0.0)
                t += 0.1
                r.sleep_until(t)
    log.close()
    assert b.arm.pose().y > 0.01  # it did leave the box
    assert b.sent[-1][1:] == (0.0, 0.0)
    stops = [e["reason"] for e in events(tmp_path / "l.jsonl", "stop")]
    assert "workspace exit" in stops


class FrozenPose(KinematicBackend):
    """Mocap that stops updating after ``freeze_at`` seconds."""

    def __init__(self, freeze_at):
        super().__init__()
        self.freeze_at, self._last = freeze_at, None

    def latest_pose(self):
        if self.arm.t <= self.freeze_at or self._last is None:
            self._last = self.arm.pose()
        return self._last


def test_watchdog_stops_on_stale_pose(tmp_path):
    b = FrozenPose(freeze_at=0.5)
    log = RunLog(tmp_path / "l.jsonl")
    with pytest.raises(StalePose, match="old"):
        with SafeRobot(b, CFG, log) as r:
            t = 0.0
            for _ in range(20):
                r.send_velocity(0.01, 0.0)
                t += 0.2
                r.sleep_until(t)
    log.close()
    # stopped once the pose was older than 2 periods (0.4 s): at t = 1.0 at the latest
    assert b.sent[-1][1:] == (0.0, 0.0)
    assert max(t for t, vy, _ in b.sent if vy != 0.0) <= 0.9 + 1e-9
    assert events(tmp_path / "l.jsonl", "watchdog")[0]["reason"] == "stale pose"


class StampedPose(KinematicBackend):
    """Mocap whose poses carry a bad time stamp (NaN, or ahead of the clock)."""

    def __init__(self, stamp):
        super().__init__()
        self.stamp = stamp

    def latest_pose(self):
        p = self.arm.pose()
        return Pose(self.stamp(p.t), p.y, p.z, p.alpha)


@pytest.mark.parametrize("stamp, message", [(lambda t: float("nan"), "not finite"),
                                            (lambda t: t + 100.0, "in the future")])
def test_watchdog_stops_on_a_bad_pose_stamp(tmp_path, stamp, message):
    """A NaN stamp, or one far ahead of the backend's clock, never looks fresh."""
    b = StampedPose(stamp)
    with pytest.raises(StalePose, match=message):
        with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, CFG, log) as r:
            r.send_velocity(0.01, 0.0)
    assert not [c for c in b.sent if c[1] != 0.0]  # nothing but stops reached the arm
    assert "clock" in CFG.pose_problem(Pose(0.0, 0.0, 0.0, 0.0), float("nan"))  # a failed clock
    b = StampedPose(lambda t: t + 0.1)  # a small lead (within the limit) is fine
    with RunLog(tmp_path / "m.jsonl") as log, SafeRobot(b, CFG, log) as r:
        assert r.send_velocity(0.01, 0.0)[0] == pytest.approx(0.01)


class Dropping(KinematicBackend):
    def __init__(self):
        super().__init__()
        self.up = True

    @property
    def connected(self):
        return self.up


def test_connection_drop_stops(tmp_path):
    b = Dropping()
    with RunLog(tmp_path / "l.jsonl") as log:
        with pytest.raises(ConnectionLost):
            with SafeRobot(b, CFG, log) as r:
                r.send_velocity(0.01, 0.0)
                b.up = False
                r.send_velocity(0.01, 0.0)
    assert b.sent[-1][1:] == (0.0, 0.0)
    assert [s[1] for s in b.sent].count(0.01) == 1  # the second command never went out


@pytest.mark.parametrize("exc", [KeyboardInterrupt, ValueError])
def test_any_exception_or_ctrl_c_stops(tmp_path, exc):
    b = KinematicBackend()
    log = RunLog(tmp_path / "l.jsonl")
    with pytest.raises(exc):
        with SafeRobot(b, CFG, log) as r:
            r.send_velocity(0.01, 0.01)
            raise exc("boom")
    log.close()
    assert b.sent[-1][1:] == (0.0, 0.0)
    ev = events(tmp_path / "l.jsonl", "exception")
    assert ev and ev[0]["type"] == exc.__name__


class WallClockArm(KinematicBackend):
    """Kinematic arm advanced in real time, pose frozen on request (for the watchdog thread)."""

    simulated = False

    def __init__(self):
        import time

        super().__init__()
        self._t0 = time.monotonic()
        self.frozen = None

    def now(self):
        import time

        return time.monotonic() - self._t0

    def latest_pose(self):
        p = self.arm.pose()
        return self.frozen or Pose(self.now(), p.y, p.z, p.alpha)


def test_background_watchdog_stops_a_hung_loop(tmp_path):
    """The main loop commands motion and then hangs (no more calls): the thread stops the arm."""
    import time

    b = WallClockArm()
    cfg = SafetyConfig(period=0.05)
    with RunLog(tmp_path / "l.jsonl") as log:
        with SafeRobot(b, cfg, log) as r:
            r.send_velocity(0.005, 0.0)
            b.frozen = b.latest_pose()
            time.sleep(0.4)  # > 2 periods + watchdog tick
            assert b.sent[-1][1:] == (0.0, 0.0)
            with pytest.raises(RobotError, match="watchdog"):
                r.send_velocity(0.005, 0.0)
    assert events(tmp_path / "l.jsonl", "watchdog")


def test_observer_finite_differences():
    o = Observer()
    x0 = o(Pose(0.0, 0.0, 0.0, 0.0))
    np.testing.assert_allclose(x0, 0.0)
    x1 = o(Pose(0.2, 0.002, -0.001, 0.01))
    np.testing.assert_allclose(x1[3:], [0.01, -0.005, 0.05])
    x2 = o(Pose(0.2, 0.002, -0.001, 0.01))  # same mocap frame again: estimate kept
    np.testing.assert_allclose(x2[3:], x1[3:])


def test_log_is_whole_lines_and_atomic_files(tmp_path):
    p = tmp_path / "robot_log.jsonl"
    with RunLog(p) as log:
        log.tick(0.0, Pose(0.0, 1.0, 2.0, 3.0), [0.1, 0.2])
        log.event(0.1, "x", arr=np.arange(3))
    recs = read_log(p)
    assert recs[0]["pose"] == [0.0, 1.0, 2.0, 3.0] and recs[1]["arr"] == [0, 1, 2]
    with open(p, "ab") as f:
        f.write(b'{"t": 1')  # a killed writer
    with pytest.raises(ValueError, match="truncated"):
        read_log(p)
    atomic_write_json(tmp_path / "a.json", {"k": 1})
    atomic_save_npz(tmp_path / "b.npz", x=np.ones(2))
    assert json.loads((tmp_path / "a.json").read_text()) == {"k": 1}
    assert sorted(os.listdir(tmp_path)) == ["a.json", "b.npz", "robot_log.jsonl"]  # no temp files left


def test_replay_plays_back_a_logged_run(tmp_path):
    b = KinematicBackend(KinematicArm(y=0.0, z=0.05))
    with RunLog(tmp_path / "robot_log.jsonl") as log, SafeRobot(b, CFG, log) as r:
        t = 0.0
        for k in range(10):
            r.send_velocity(0.01, -0.005)
            t += 0.2
            r.sleep_until(t)
    logged = [(rec["pose"], rec["cmd"]) for rec in read_log(tmp_path / "robot_log.jsonl") if rec["kind"] == "tick"]
    rb = ReplayBackend(tmp_path)  # the folder holding robot_log.jsonl
    out = RunLog(tmp_path / "replay" / "robot_log.jsonl")
    seen = []
    with pytest.raises(StalePose):  # the log runs out -> the watchdog stops the replay
        with SafeRobot(rb, CFG, out) as r:
            t = r.now()
            for k in range(20):
                seen.append(r.latest_pose().to_json())
                r.send_velocity(*rb.logged_command_at(r.now()))
                t += 0.2
                r.sleep_until(t)
    out.close()
    assert seen[:10] == [p for p, _ in logged]
    assert [list(c[1:]) for c in rb.sent[:10]] == [c for _, c in logged]
    assert rb.sent[-1][1:] == (0.0, 0.0)


def test_replay_missing_log_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no robot log"):
        ReplayBackend(tmp_path / "nope")


def test_bad_safety_config_is_rejected():
    with pytest.raises(ValueError, match="box"):
        SafetyConfig(box_low=(0, 0, 0), box_high=(1, -1, 1))
    with pytest.raises(ValueError, match="box"):
        SafetyConfig(box_low=(-1, float("nan"), -1))
    with pytest.raises(ValueError, match="period"):
        SafetyConfig(period=0)
    nan, inf = float("nan"), float("inf")
    for bad, name in ((dict(v_max=(nan, 0.03)), "v_max"), (dict(v_max=(inf, inf)), "v_max"),
                      (dict(a_max=(0.3, nan)), "a_max"), (dict(v_max=(0.03,)), "v_max"),
                      (dict(period=nan), "period"), (dict(stale_periods=inf), "stale_periods"),
                      (dict(period=1e300), "period"), (dict(stale_periods=1000.0), "watchdog"),
                      (dict(servo_gain=nan), "servo_gain")):
        with pytest.raises(ValueError, match=name):
            SafetyConfig(**bad)


def test_a_nan_limit_cannot_reach_the_arm(tmp_path):
    """The limits are checked when the config is built; even a config smuggled past
    that check (object.__setattr__) never sends a NaN: the clamped command is checked."""
    cfg = SafetyConfig()
    object.__setattr__(cfg, "a_max", (float("nan"), 0.3))
    b = KinematicBackend(KinematicArm(y=0.0, z=0.05))
    with pytest.raises(RobotError, match="not finite"):
        with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, cfg, log) as r:
            r.send_velocity(0.5, 0.5)
    assert all(np.isfinite(c[1:]).all() for c in b.sent) and b.sent[-1][1:] == (0.0, 0.0)


# --------------------------------------------------------------------------- stops, latching, step scheduling


def test_first_command_after_a_stop_is_not_zeroed(tmp_path):
    """A stop must not restart the acceleration clock at dt = 0, or the command right after
    it (every primitive's first step after contact's press, every retry) would be clamped to 0
    and held for a period."""
    b = KinematicBackend()
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, CFG, log) as r:
        r.send_velocity(0.01, 0.0)
        r.stop(reason="pressed")
        sent = r.send_velocity(0.015, -0.005)  # same instant as the stop
        np.testing.assert_allclose(sent, [0.015, -0.005])  # within a_max * period = 0.02 of 0
        sent = r.send_velocity(-0.02, 0.0)  # no time since the last command: no change allowed
        np.testing.assert_allclose(sent, [0.015, -0.005])


def test_a_stale_pose_found_by_the_main_loop_is_latched(tmp_path):
    b = FrozenPose(freeze_at=0.1)
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, CFG, log) as r:
        r.latest_pose()  # the last pose the mocap sends
        r.sleep_until(1.0)
        with pytest.raises(StalePose):
            r.send_velocity(0.01, 0.0)
        b.freeze_at = 1e9  # the pose is fresh again: the trip still holds
        with pytest.raises(StalePose, match="watchdog stopped the arm"):
            r.send_velocity(0.01, 0.0)
    assert not [c for c in b.sent if c[1] != 0.0]


class NanPose(KinematicBackend):
    def latest_pose(self):
        p = self.arm.pose()
        return Pose(p.t, float("nan"), p.z, p.alpha)


def test_a_non_finite_pose_is_an_error_even_with_the_box_relaxed(tmp_path):
    """Lost tracking is named as such, and recovery (box relaxed) never servoes to NaN."""
    b = NanPose()
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, CFG, log) as r:
        with pytest.raises(WorkspaceExit, match="not finite"):
            r.send_velocity(0.01, 0.0)
        with r.recover_motion(), pytest.raises(WorkspaceExit, match="not finite"):
            r.latest_pose()
    assert not [c for c in b.sent if c[1] != 0.0]


class _Clock:
    """A robot stand-in with a settable clock and an event log, for the step scheduling."""

    def __init__(self, t):
        self.t, self.events = t, []
        self.log = self

    def now(self):
        return self.t

    def event(self, t, name, **fields):
        self.events.append((name, fields))


def test_a_late_step_is_followed_by_one_full_period_not_a_burst():
    from softpeg_jax.robot.skills import next_tick

    clock = _Clock(0.05)
    assert next_tick(clock, 0.0, 0.2) == pytest.approx(0.2)  # on time: the next deadline
    clock.t = 0.81  # a step that took 0.8 s (a first-call compilation)
    tick = next_tick(clock, 0.2, 0.2)
    assert tick == pytest.approx(0.81) and clock.events[0][0] == "overrun"  # start now, no catch-up
    assert next_tick(clock, tick, 0.2) == pytest.approx(1.01)


class _LeavesTheBox:
    """A robot whose every pose read is a workspace exit (after set_wrist)."""

    def __init__(self):
        self.stops, self.t = 0, 0.0
        self.log = _Clock(0.0)

    def now(self):
        return self.t

    def set_wrist(self, soft):
        pass

    def latest_pose(self):
        raise WorkspaceExit("pose left the workspace box; arm stopped")

    def move_to(self, y, z, tol=None, timeout=10.0):
        self.latest_pose()

    def stop(self, reason="", **fields):
        self.stops += 1


def test_a_workspace_exit_at_a_primitives_first_read_is_its_error_condition():
    """Nothing observed yet is not an IndexError: run_primitive, approach and contact report
    the error condition, instead of ending the run."""
    from softpeg_jax.robot.skills import Observer, SkillConfig, approach, contact, run_primitive

    robot, cfg = _LeavesTheBox(), SkillConfig()
    res = run_primitive(robot, "fit", lambda obs: np.zeros(2), 3, cfg, Observer())
    assert res.status == "error" and "workspace" in res.reason and res.obs.shape == (0, 6) and robot.stops
    for fn in (approach, contact):
        res = fn(robot, cfg, Observer())
        assert res.status == "error" and "workspace" in res.reason


def test_a_bad_policy_output_stops_the_arm_with_a_clear_error(tmp_path):
    from softpeg_jax.robot.skills import Observer, SkillConfig, run_primitive

    b = KinematicBackend(KinematicArm(y=-0.01, z=0.004))
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, CFG, log) as r:
        with pytest.raises(RobotError, match=r"shape \(3,\), expected \(2,\)"):
            run_primitive(r, "fit", lambda obs: np.zeros(3), 3, SkillConfig(), Observer())
    assert not [c for c in b.sent if c[1] != 0.0]


def test_comma_lists_may_start_with_a_negative_number():
    from softpeg_jax.cli import join_negative_lists

    argv = ["robot", "run", "--workspace", "-0.02,0.02,-0.01,0.05,-0.5,0.5", "--hole", "-0.3,0.2,0.1",
            "--rate", "5", "--seed", "-3"]
    assert join_negative_lists(argv) == ["robot", "run", "--workspace=-0.02,0.02,-0.01,0.05,-0.5,0.5",
                                         "--hole=-0.3,0.2,0.1", "--rate", "5", "--seed", "-3"]


@pytest.mark.parametrize("exc, code", [(RuntimeError("driver fault"), 4), (KeyboardInterrupt(), 130)])
def test_an_error_outside_the_adapter_still_writes_the_summary(tmp_path, monkeypatch, exc, code):
    """A backend driver's or a policy's own exception: arm stopped, summary.json written,
    exit code 4 (not 1, 'a primitive failed'); Ctrl-C writes it too, exit code 130."""
    import types

    from softpeg_jax.robot import cli_run, skills

    def boom(robot, *a, **k):
        robot.send_velocity(0.01, 0.0)
        raise exc

    monkeypatch.setattr(skills, "run_robot_skill_graph", boom)
    args = types.SimpleNamespace(out=str(tmp_path / "out"), rate=5.0, position_only=True)
    b = KinematicBackend()
    pols = {p: skills.LoadedPolicy(lambda obs: np.zeros(2), 3, 5.0, "test") for p in skills.LEARNED}
    assert cli_run.run_graph(args, b, CFG, skills.SkillConfig(), pols) == code
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["success"] is False and summary["stopped"] == type(exc).__name__
    assert b.sent[-1][1:] == (0.0, 0.0)


# --------------------------------------------------------------------------- moves, recovery, bookkeeping


class FlippedAxis(KinematicBackend):
    """The arm executes one command axis with the wrong sign (a frame mapping error)."""

    def __init__(self, axis, arm=None):
        super().__init__(arm)
        self.flip = np.array([-1.0 if axis == "y" else 1.0, -1.0 if axis == "z" else 1.0])

    def send_velocity(self, ydot, zdot):
        super().send_velocity(*(self.flip * [ydot, zdot]))


@pytest.mark.parametrize("axis, move", [("y", "approach"), ("z", "approach"), ("z", "contact")])
def test_a_pre_designed_move_that_diverges_stops_within_a_fraction_of_a_second(tmp_path, axis, move):
    from softpeg_jax.robot.interface import MoveDiverged
    from softpeg_jax.robot.skills import Observer, SkillConfig, approach, contact

    start = (0.03, 0.03) if move == "approach" else (-0.010, 0.004)
    b = FlippedAxis(axis, KinematicArm(*start))
    cfg = SkillConfig(move_timeout=15.0, contact_timeout=6.0)
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SafetyConfig(period=0.2), log) as r:
        with pytest.raises(MoveDiverged, match="moving away"):
            (approach if move == "approach" else contact)(r, cfg, Observer())
        assert r.now() < 1.0  # seconds of arm time, not the 15 s move timeout
    assert b.sent[-1][1:] == (0.0, 0.0)


def test_a_stalled_move_stops_too(tmp_path):
    """Commands that do not move the arm (e.g. pressing into the floor): no progress for 1 s."""
    from softpeg_jax.robot.interface import MoveDiverged

    class Stuck(KinematicBackend):
        def send_velocity(self, ydot, zdot):
            super().send_velocity(0.0, 0.0)

    b = Stuck(KinematicArm(0.0, 0.02))
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SafetyConfig(period=0.2), log) as r:
        with pytest.raises(MoveDiverged, match="no progress"):
            r.move_to(0.0, 0.04, timeout=15.0)
        assert r.now() < 1.5


class SwingingWrist(KinematicBackend):
    """The measured tip jumps 17 mm sideways once the arm rises 0.5 mm: a wound-up compliant
    wrist springing back as the peg leaves the hole."""

    def __init__(self, arm, flip_z=False):
        super().__init__(arm)
        self.z0, self.flip_z = arm.pose().z, flip_z

    def latest_pose(self):
        p = super().latest_pose()
        return dataclasses.replace(p, y=p.y + 0.017) if p.z > self.z0 + 0.0005 else p

    def send_velocity(self, ydot, zdot):
        super().send_velocity(ydot, -zdot if self.flip_z else zdot)


def test_the_recovery_lift_is_not_stopped_by_the_wrist_swinging_the_tip_sideways(tmp_path):
    """The lift goes to a height: the tip's sideways jump is neither servoed against nor taken
    for divergence; a lift whose z axis is flipped still stops within a fraction of a second."""
    from softpeg_jax.robot.interface import MoveDiverged
    from softpeg_jax.robot.skills import SkillConfig, lift

    b = SwingingWrist(KinematicArm(0.0004, -0.0001))
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SafetyConfig(period=0.2), log) as r:
        lift(r, SkillConfig())
        p = r.latest_pose()
        assert abs(p.z - SkillConfig().lift) <= 1e-3 and abs(p.y - 0.0174) < 1e-3
    # from deep in the hole the lift goes above the surface, not 8 mm up inside the hole
    b = KinematicBackend(KinematicArm(0.0, -0.0137))
    with RunLog(tmp_path / "d.jsonl") as log, SafeRobot(b, SafetyConfig(period=0.2), log) as r:
        lift(r, SkillConfig())
        assert abs(r.latest_pose().z - SkillConfig().lift) <= 1e-3
    b = SwingingWrist(KinematicArm(0.0004, -0.0001), flip_z=True)
    with RunLog(tmp_path / "m.jsonl") as log, SafeRobot(b, SafetyConfig(period=0.2), log) as r:
        with pytest.raises(MoveDiverged, match="moving away"):
            lift(r, SkillConfig(move_timeout=15.0))
        assert r.now() < 1.0


def _zero_policies():
    return {p: (lambda obs: np.zeros(2)) for p in ("fit", "align", "insertion")}


def test_a_workspace_exit_recovery_returns_inside_the_box(tmp_path):
    """The arm starts outside the box in y: the recovery lifts and moves back inside, so the
    next approach succeeds (a straight lift left it outside, and each retry lifted 8 mm more)."""
    from softpeg_jax.robot.skills import SkillConfig, run_robot_skill_graph

    b = KinematicBackend(KinematicArm(y=0.07, z=0.02))
    cfg = SafetyConfig(period=0.2)
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, cfg, log) as r:
        res = run_robot_skill_graph(r, _zero_policies(), {"fit": 1, "align": 1, "insertion": 1},
                                    SkillConfig(max_retries=2))
    names = [(x.name, x.status) for x in res.results]
    assert names[:3] == [("approach", "error"), ("approach", "transition"), ("contact", "transition")], names
    rec = events(tmp_path / "l.jsonl", "recover")[0]
    assert cfg.box_low[0] < rec["goal"][0] < cfg.box_high[0] and rec["goal"][1] <= cfg.box_high[1]


def test_contact_retries_go_through_approach_and_attempts_count_every_run(tmp_path, monkeypatch):
    from softpeg_jax.robot import skills

    real, calls = skills.contact, []

    def flaky(robot, cfg, observer):
        calls.append(1)
        r = real(robot, cfg, observer)
        if len(calls) == 1:
            r.status, r.reason = "fail", "first contact fails (test)"
        return r

    monkeypatch.setattr(skills, "contact", flaky)
    b = KinematicBackend(KinematicArm(y=0.03, z=0.03))
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SafetyConfig(period=0.2), log) as r:
        res = skills.run_robot_skill_graph(r, _zero_policies(), {"fit": 1, "align": 1, "insertion": 1},
                                           skills.SkillConfig(max_retries=1))
    names = [x.name for x in res.results]
    assert names[:4] == ["approach", "contact", "approach", "contact"], names
    # fit (zero policy, T = 1) fails and is retried once: through approach and contact again
    assert names.count("approach") == res.attempts["approach"] == 3
    assert res.attempts["fit"] == names.count("fit")


def test_a_step_not_held_for_its_period_is_marked_and_not_training_data(tmp_path):
    """A controller whose first call takes 1 s (a compilation): step 0's command is held only
    a moment; it is marked invalid, logged, and the learner's data leave it out."""
    from softpeg_jax.robot.skills import Observer, SkillConfig, run_primitive

    b = KinematicBackend(KinematicArm(y=-0.01, z=0.0))
    first = []

    def slow_first(obs):
        if not first:
            first.append(1)
            b.arm.advance(1.0)  # time passes while the arm holds the previous command
        return np.array([0.001, -0.001])

    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SafetyConfig(period=0.2), log) as r:
        res = run_primitive(r, "fit", slow_first, 4, SkillConfig(), Observer())
    assert res.valid.tolist() == [False, True, True, True], res.held
    assert res.held[1:] == pytest.approx(0.2)
    assert [e["step"] for e in events(tmp_path / "l.jsonl", "step_not_held")] == [0]


def test_the_learner_leaves_invalid_steps_out_of_the_gp_data(tmp_path):
    from softpeg_jax.robot.learn import LearnConfig, RobotLearner

    learner = RobotLearner(tmp_path, LearnConfig(primitive="fit", horizon=3, n_basis=3))
    assert not (tmp_path / "fit").exists()  # nothing written before the first trial
    obs = np.zeros((4, 6))
    obs[:, 0] = [0.0, 0.001, 0.002, 0.003]
    trial = dict(obs=obs, actions=np.full((3, 2), 0.005), valid=np.array([False, True, True]))
    X, Y, M, _, _ = learner.dataset([trial])
    assert M[:3].tolist() == [False, True, True]
    assert learner.dataset([{k: v for k, v in trial.items() if k != "valid"}])[2][:3].tolist() == [True] * 3
