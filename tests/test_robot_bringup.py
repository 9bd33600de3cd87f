"""Bring-up (``softpeg robot check``), honest stop reports, the progress check of learned
primitives, and the pose-stream faults, against the test rosbridge server
(tests/rosbridge_fixture.py) with the kinematic arm behind it; the sim backend end to end.

Motion is checked on what the SERVER's arm did (``fx.arm``) and received (``fx.twists()``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
import types

import numpy as np
import pytest

from rosbridge_fixture import RosbridgeFixture, drive
from softpeg_jax import cli
from softpeg_jax.robot import bringup, skills
from softpeg_jax.robot.interface import AxisMismatch, StalePose, WorkspaceExit
from softpeg_jax.robot.kinematic import KinematicArm, KinematicBackend
from softpeg_jax.robot.rosbridge import RosbridgeBackend, RosbridgeConfig
from softpeg_jax.robot.runlog import RunLog, read_log
from softpeg_jax.robot.safety import SafeRobot, SafetyConfig

BASE = RosbridgeConfig(
    host="127.0.0.1", port=1, connect_timeout=3.0, pose_topic="/mocap/gripper/pose",
    cmd_topic="/arm/twist_cmd", cmd_type="geometry_msgs/TwistStamped", wrist_service="/wrist/set_soft",
    pose_y_axis="-y", pose_z_axis="+z", alpha_axis="+x", hole_position=(0.5, 0.1, 0.2),
    cmd_y_axis="-y", cmd_z_axis="+z", reconnect_grace=1.0)
RATE5 = SafetyConfig(period=0.2)  # the defaults at 5 Hz


def events(path, name):
    return [r for r in read_log(path) if r.get("event") == name]


@contextlib.contextmanager
def bridge(arm=None, cfg=BASE, **fx_kw):
    fx = RosbridgeFixture(cfg, arm or KinematicArm(y=-0.01, z=0.01), **fx_kw).start()
    backend = RosbridgeBackend(dataclasses.replace(cfg, port=fx.port))
    try:
        assert fx.wait_for(lambda: backend.latest_pose() is not None), "no pose arrived"
        yield fx, backend
    finally:
        backend.close()
        fx.close()


def ros_flags(port, hole="0.5,0.1,0.2"):
    return ["--backend", "rosbridge", "--host", "127.0.0.1", "--port", str(port), "--pose-topic", BASE.pose_topic,
            "--cmd-topic", BASE.cmd_topic, "--wrist-service", BASE.wrist_service,
            "--pose-axes", "y=-y,z=+z,alpha=+x", "--cmd-axes", "y=-y,z=+z", f"--hole={hole}"]


# --------------------------------------------------------------------------- 1. robot check


def test_robot_check_measures_the_surface_and_writes_a_calibration_that_run_takes(tmp_path, capsys):
    """End to end against the test server: the hole given 2 mm too high is corrected from the
    measured surface; every step says what it does and what it measured."""
    out = tmp_path / "cal.json"
    fx = RosbridgeFixture(BASE, KinematicArm(y=-0.01, z=0.01)).start()
    try:
        rc = cli.main(["robot", "check", *ros_flags(fx.port, hole="0.5,0.1,0.202"), "--out", str(out)])
    finally:
        fx.close()
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    for step in ("[stream]", "[axes] task y", "[axes] task z", "[surface]", "calibration written"):
        assert step in cap.out, (step, cap.out)
    cal = json.loads(out.read_text())
    assert cal["surface_z_measured"] == pytest.approx(-0.002, abs=3e-4)
    assert cal["hole"] == pytest.approx([0.5, 0.1, 0.2], abs=3e-4)
    assert cal["cmd_axes"] == {"y": "-y", "z": "+z"} and cal["pose_rate_hz"] > 20
    assert not list(tmp_path.glob("*.tmp*"))  # written atomically, nothing left over
    # robot run / learn take it; an explicit flag that differs is refused in one line
    data = bringup.read_calibration(out, "rosbridge")
    assert data["hole"] == cal["hole"]
    from softpeg_jax.robot import cli_args

    args = cli.build_parser().parse_args(["robot", "learn", "--primitive", "fit", "--backend", "rosbridge",
                                          "--out", str(tmp_path / "s"), "--calibration", str(out)])
    assert cli_args.apply_calibration(args) is None
    rc_cfg = cli_args.rosbridge_config(args)
    assert rc_cfg.hole_position == tuple(cal["hole"]) and (rc_cfg.cmd_y_axis, rc_cfg.pose_y_axis) == ("-y", "-y")
    rc = cli.main(["robot", "run", *ros_flags(1, hole="0.5,0.1,0.3"), "--run", str(tmp_path),
                   "--calibration", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "--hole differs from the calibration" in err and len(err.strip().splitlines()) == 1, err
    rc = cli.main(["robot", "run", "--backend", "sim", "--untrained", "--calibration", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "measured on the rosbridge backend, not sim" in err, err


@pytest.mark.parametrize("axis", ["y", "z"])
def test_robot_check_refuses_a_flipped_axis_in_half_a_second_and_3_mm(tmp_path, capsys, axis):
    out = tmp_path / "cal.json"
    fx = RosbridgeFixture(BASE, KinematicArm(y=-0.01, z=0.01), cmd_flip=axis).start()
    try:
        start = fx.arm.tip().copy()
        rc = cli.main(["robot", "check", *ros_flags(fx.port), "--out", str(out)])
        i = "yz".index(axis)
        moving = [(t, v) for t, _, v in fx.twists() if v[i] != 0.0]
        stops = [t for t, _, v in fx.twists() if np.allclose(v, 0.0) and moving and t > moving[0][0]]
        wrong = abs(fx.arm.tip()[i] - start[i])
    finally:
        fx.close()
    err = capsys.readouterr().err
    assert rc == 3, err
    assert "AxisMismatch" in err and f"sign of {axis} in --cmd-axes" in err and "no calibration written" in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert stops[0] - moving[0][0] < 0.5, stops[0] - moving[0][0]  # refused within half a second
    assert wrong < 0.003, wrong  # and less than 3 mm of motion the wrong way
    assert not out.exists()


@pytest.mark.slow
def test_robot_check_runs_end_to_end_on_the_sim_backend(tmp_path, capsys):
    out = tmp_path / "cal.json"
    rc = cli.main(["robot", "check", "--backend", "sim", "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    cal = json.loads(out.read_text())
    assert cal["backend"] == "sim" and abs(cal["surface_z_measured"]) < 5e-4, cal["surface_z_measured"]
    assert "[axes] task y" in cap.out and "[surface] contact" in cap.out


def test_ctrl_c_during_the_check_stops_the_arm_and_writes_nothing(tmp_path, capsys, monkeypatch):
    out = tmp_path / "cal.json"
    real = bringup.find_surface

    def interrupted(robot, *a, **k):
        drive(robot, (0.0, -0.002), 0.2, 0.05)  # moving when Ctrl-C comes
        raise KeyboardInterrupt

    monkeypatch.setattr(bringup, "find_surface", interrupted)
    fx = RosbridgeFixture(BASE, KinematicArm(y=-0.01, z=0.01)).start()
    try:
        rc = cli.main(["robot", "check", *ros_flags(fx.port), "--out", str(out)])
        assert fx.wait_for(lambda: np.allclose(fx.twists()[-1][2], 0.0))
    finally:
        fx.close()
    err = capsys.readouterr().err
    assert rc == 130 and "arm stopped (confirmed" in err and "interrupted (Ctrl-C)" in err, err
    assert not out.exists() and real is not bringup.find_surface


def test_a_failed_graph_prints_the_reason(tmp_path, capsys, monkeypatch):
    from softpeg_jax.robot import cli_run

    failed = skills.RobotGraphResult(False, {"fit": 1}, [skills.PrimitiveResult(
        "fit", "fail", np.zeros((1, 6)), np.zeros((0, 2)), "pre-condition not met at the start")], "fit")
    monkeypatch.setattr(skills, "run_robot_skill_graph", lambda *a, **k: failed)
    args = types.SimpleNamespace(out=str(tmp_path / "out"), rate=5.0)
    pols = {p: skills.LoadedPolicy(lambda obs: np.zeros(2), 3, 5.0, "test") for p in skills.LEARNED}
    rc = cli_run.run_graph(args, KinematicBackend(), RATE5, skills.SkillConfig(rate=5.0), pols)
    assert rc == 1
    assert "failed at fit (pre-condition not met at the start)" in capsys.readouterr().out


def test_a_failed_check_leaves_an_existing_calibration_untouched(tmp_path, capsys):
    out = tmp_path / "cal.json"
    out.write_text('{"kind": "old"}')
    fx = RosbridgeFixture(BASE, KinematicArm(y=-0.01, z=0.01), cmd_flip="y").start()
    try:
        assert cli.main(["robot", "check", *ros_flags(fx.port), "--out", str(out)]) == 3
    finally:
        fx.close()
    capsys.readouterr()
    assert out.read_text() == '{"kind": "old"}'
    with pytest.raises(ValueError, match="not a softpeg robot calibration"):
        bringup.read_calibration(out, "rosbridge")


# --------------------------------------------------------------------------- 2. honest stop reports


def test_a_hung_bridge_is_reported_as_sent_not_confirmed(tmp_path, capsys, monkeypatch):
    """Frozen bridge (socket open, nothing read): the stop goes to the socket, but no pose
    confirms it: 'sent, not confirmed' with the time, exit 5, summary.json says so."""
    from softpeg_jax.robot import cli_run

    with bridge(pose_hz=5.0) as (fx, b):
        def graph(robot, *a, **k):
            drive(robot, (0.005, 0.0), 0.6, 0.2)
            fx.freeze()
            drive(robot, (0.005, 0.0), 3.0, 0.2)

        monkeypatch.setattr(skills, "run_robot_skill_graph", graph)
        args = types.SimpleNamespace(out=str(tmp_path / "out"), rate=5.0)
        pols = {p: skills.LoadedPolicy(lambda obs: np.zeros(2), 3, 5.0, "test") for p in skills.LEARNED}
        rc = cli_run.run_graph(args, b, RATE5, skills.SkillConfig(rate=5.0), pols)
        unread_zero = [m for m in fx.unread if m.get("op") == "publish" and m["topic"] == BASE.cmd_topic
                       and np.allclose(fx.task_velocity(m["msg"]), 0.0)]
        last_read = fx.twists()[-1][2]
    err = capsys.readouterr().err
    assert rc == 5, err
    assert "sent at t = " in err and "not confirmed" in err and "StalePose" in err, err
    assert len(err.strip().splitlines()) == 1 and "delivered" not in err, err
    assert unread_zero and not np.allclose(last_read, 0.0)  # the server never got it
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["stop_delivered"] is True and summary["stop_confirmed"] is False


def test_a_stop_the_arm_obeys_is_confirmed_by_its_poses(tmp_path):
    with bridge() as (fx, b):
        with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, RATE5, log) as r:
            drive(r, (0.005, 0.0), 0.4, 0.2)
        assert r.stop_confirmed is True and "stopped changing" in r.stop_confirm_detail
    assert events(tmp_path / "l.jsonl", "stop_confirmed")[-1]["confirmed"] is True


def test_a_bridge_gone_for_good_is_not_delivered_exit_6_said_once(tmp_path, capsys, monkeypatch):
    from softpeg_jax.robot import cli_run

    fx = RosbridgeFixture(BASE, KinematicArm(y=-0.01, z=0.01)).start()
    b = RosbridgeBackend(dataclasses.replace(BASE, port=fx.port))
    assert fx.wait_for(lambda: b.latest_pose() is not None)

    def graph(robot, *a, **k):
        drive(robot, (0.005, 0.0), 0.3, 0.1)
        fx.close()
        drive(robot, (0.005, 0.0), 3.0, 0.1)

    monkeypatch.setattr(skills, "run_robot_skill_graph", graph)
    args = types.SimpleNamespace(out=str(tmp_path / "out"), rate=10.0)
    pols = {p: skills.LoadedPolicy(lambda obs: np.zeros(2), 3, 10.0, "test") for p in skills.LEARNED}
    try:
        rc = cli_run.run_graph(args, b, SafetyConfig(period=0.1), skills.SkillConfig(rate=10.0), pols)
    finally:
        b.close()
    err = capsys.readouterr().err
    assert rc == 6, err
    assert err.count("NOT delivered") == 1 and err.count("unreachable") == 1 and len(err) < 300, err


# --------------------------------------------------------------------------- 3. progress check


def test_a_learned_primitive_going_the_wrong_way_stops_and_the_recovery_checks_the_axis(tmp_path):
    """With task y flipped after the contact, fit drives the wrong way: its progress check stops it
    within 3 mm or 0.5 s of wrong way, and the recovery (after the lift) refuses the axis in a
    crawl instead of approaching along it again."""
    with bridge(arm=KinematicArm(y=0.0, z=0.02), pose_hz=50.0) as (fx, b):
        safe = SafetyConfig(period=0.2, stale_periods=5.0)
        cfg = skills.SkillConfig(rate=5.0, max_retries=2)
        flipped = {}

        def fit(obs):
            if not flipped:  # the sign error shows from fit's first step on
                fx.flip_axis("y")
                flipped["y"] = fx.arm.tip()[0]
            return np.array([0.01, 0.0])  # toward the hole (+y)

        pols = {"fit": fit, "align": lambda o: np.zeros(2), "insertion": lambda o: np.zeros(2)}
        log_path = tmp_path / "l.jsonl"
        with pytest.raises(AxisMismatch, match="sign of y"):
            with RunLog(log_path) as log, SafeRobot(b, safe, log) as r:
                skills.run_robot_skill_graph(r, pols, {"fit": 10, "align": 3, "insertion": 3}, cfg)
        y_min = min(rec["pose"][1] for rec in read_log(log_path) if rec["kind"] == "tick")
    ends = [e for e in events(log_path, "primitive_end") if e["primitive"] == "fit"]
    assert ends and "moving the wrong way" in ends[0]["reason"], ends
    assert events(log_path, "axis_check")
    # no approach after the wrong-way fit: the axis check came first and refused
    starts = [e["primitive"] for e in events(log_path, "primitive_start")]
    assert starts.count("approach") == 1, starts
    assert flipped["y"] - y_min < 0.0045, flipped["y"] - y_min  # fit's wrong way plus the refused crawl


def test_the_progress_check_is_quiet_on_progress_and_trips_on_time():
    from softpeg_jax.envs import primitives as prims

    spec = prims.get_spec("fit")
    pc = skills.ProgressCheck(spec, skills.SkillConfig(rate=5.0))
    obs = np.zeros(6)
    for k, y in enumerate((-0.010, -0.008, -0.005, -0.002)):  # toward the target: fine
        obs[0] = y
        assert pc.problem(obs, 0.2 * k) is None
    pc = skills.ProgressCheck(spec, skills.SkillConfig(rate=5.0))
    seen = []
    for k, y in enumerate((-0.010, -0.0107, -0.0108, -0.0109, -0.011)):  # 1 mm the wrong way, slowly
        obs[0] = y
        seen.append(pc.problem(obs, 0.2 * k))
    assert seen[:4] == [None] * 4 and "wrong way" in seen[4] and pc.tripped


# --------------------------------------------------------------------------- 4. faults as documented


def test_one_nan_frame_is_skipped_and_a_lost_coordinate_is_named(tmp_path):
    with bridge(pose_hz=5.0) as (fx, b):
        with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, RATE5, log) as r:
            drive(r, (0.002, 0.0), 0.6, 0.2)
            fx.nan_coordinate("y", frames=1)  # mocap y is task -y
            drive(r, (0.002, 0.0), 1.0, 0.2)  # goes on
            skills.lift(r, skills.SkillConfig(rate=5.0))  # the lift too
            assert r.bad_frames == 1
            fx.nan_coordinate("y", frames=None)  # lost for good
            t0 = time.monotonic()
            with pytest.raises(WorkspaceExit, match=r"pose y \(mocap -y\) is not finite") as exc:
                drive(r, (0.002, 0.0), 3.0, 0.2)
            assert time.monotonic() - t0 < 1.0  # bounded by the stale limit (0.6 s)
            assert "nan, nan" not in str(exc.value)
    assert events(tmp_path / "l.jsonl", "bad_frame")


def test_one_dropped_frame_at_5_hz_does_not_trip_the_default_stale_limit(tmp_path):
    with bridge(pose_hz=5.0) as (fx, b):
        with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, RATE5, log) as r:
            drive(r, (0.002, 0.0), 0.6, 0.2)
            for _ in range(3):
                fx.drop_frames(1)
                drive(r, (0.002, 0.0), 0.8, 0.2)
    assert not events(tmp_path / "l.jsonl", "watchdog")
    assert SafetyConfig().stale_after - 2 * SafetyConfig().period >= SafetyConfig().period


def test_the_acceleration_clamp_acts_at_the_5_hz_defaults(tmp_path):
    b = KinematicBackend(KinematicArm(y=0.0, z=0.05))
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, RATE5, log) as r:
        r.stop()
        r.sleep_until(0.002)
        assert r.send_velocity(0.03, 0.0)[0] == pytest.approx(0.0225)  # not 0 -> 30 mm/s in one step
        r.sleep_until(0.202)
        assert r.send_velocity(0.03, 0.0)[0] == pytest.approx(0.03)
        sent = []
        for k in range(2, 7):
            r.sleep_until(0.002 + 0.2 * k)
            sent.append(r.send_velocity(-0.03, 0.0)[0])
    assert sent[:4] == pytest.approx([0.0075, -0.015, -0.03, -0.03])  # a reversal takes 3 steps
    assert np.all(np.abs(np.diff([c[1] for c in b.sent[1:-1]])) <= 0.0225 + 1e-12)


def test_the_per_step_limit_acts_at_every_rate():
    for hz in (0.5, 1.0, 5.0):
        assert SafetyConfig(period=1 / hz).step_limit == pytest.approx([0.0225, 0.0225])  # 0.75 v_max
    assert SafetyConfig(period=0.05).step_limit == pytest.approx([0.015, 0.015])  # a_max * period at 20 Hz


def test_the_acceleration_clamp_on_the_wire_at_5_hz(tmp_path):
    with bridge(pose_hz=50.0) as (fx, b):
        with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, RATE5, log) as r:
            drive(r, (0.03, 0.0), 0.4, 0.2)
            drive(r, (-0.03, 0.0), 0.8, 0.2)
        assert fx.wait_for(lambda: np.allclose(fx.twists()[-1][2], 0.0))
        ys = [v[0] for _, _, v in fx.twists()]
    moving = ys[:-1]  # the last is the stop (exempt)
    assert max(np.abs(np.diff([0.0] + moving))) <= 0.0225 + 1e-9, ys


# --------------------------------------------------------------------------- 5. messages, reconnect


def test_parser_errors_are_one_line_and_name_the_flag_once(capsys):
    for argv, message in ((["--hole", "1,2"], "argument --hole: expected 3 comma-separated numbers"),
                          (["--port", "70000"], "argument --port: expected an integer port")):
        with pytest.raises(SystemExit) as exc:
            cli.main(["robot", "run", "--backend", "rosbridge", "--run", ".", *argv])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and message in err, err
        assert len(err.strip().splitlines()) == 1 and "usage:" not in err and "--hole: --hole" not in err, err
    ros = ["--backend", "rosbridge", "--run", "."]
    sim = ["--backend", "sim", "--untrained"]
    for flags, message in ((ros + ["--cmd-axes", "y=+x,z=+x"], "--cmd-axes: "),
                           (ros + ["--pose-axes", "y=+x,z=+x,alpha=+y"], "--pose-axes: "),
                           (sim + ["--v-max=0,0.03"], "--v-max: "), (sim + ["--a-max=0.3,0"], "--a-max: "),
                           (sim + ["--rate", "0.1"], "--rate: ")):
        rc = cli.main(["robot", "run", *flags])
        err = capsys.readouterr().err
        assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, (flags, err)
    with pytest.raises(SystemExit):
        cli.main(["robot", "check", "--help"])
    assert "usage:" in capsys.readouterr().out


def test_the_command_topic_is_advertised_again_before_the_zero_twist_after_a_reconnect(tmp_path):
    with bridge(cfg=dataclasses.replace(BASE, reconnect_grace=5.0)) as (fx, b):
        with pytest.raises(Exception):
            with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SafetyConfig(period=0.1), log) as r:
                drive(r, (0.005, 0.0), 0.3, 0.1)
                fx.drop_connections()
                drive(r, (0.005, 0.0), 3.0, 0.1)
        assert fx.wait_for(lambda: [m for m in fx.received if m["conn"] == 2 and m["op"] == "publish"
                                    and m["topic"] == BASE.cmd_topic], timeout=6.0)
        second = [m for m in fx.received if m["conn"] == 2 and m.get("topic") == BASE.cmd_topic]
    assert second[0]["op"] == "advertise", [m["op"] for m in second]
    assert np.allclose(fx.task_velocity(second[1]["msg"]), 0.0)
