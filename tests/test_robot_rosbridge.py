"""The rosbridge backend against a local rosbridge-protocol server (tests/rosbridge_fixture.py).

roslibpy connects for real (websocket on 127.0.0.1); behind the server is the
kinematic arm (softpeg_jax.robot.kinematic, real time, fast). Every stop is
verified on what the SERVER received: a zero twist (and the stop service call).
"""

from __future__ import annotations

import dataclasses
import socket
import time

import numpy as np
import pytest

from rosbridge_fixture import RosbridgeFixture, drive
from softpeg_jax import cli
from softpeg_jax.robot import skills
from softpeg_jax.robot.interface import (
    BadPose,
    ConnectionFailed,
    ConnectionLost,
    MoveDiverged,
    RobotError,
    StalePose,
    WorkspaceExit,
)
from softpeg_jax.robot.kinematic import KinematicArm
from softpeg_jax.robot.rosbridge import MalformedPose, RosbridgeBackend, RosbridgeConfig, pose_from_msg
from softpeg_jax.robot.runlog import RunLog, read_log
from softpeg_jax.robot.safety import SafeRobot, SafetyConfig

# non-trivial frames: task y = world -y, z = world +z, alpha about world +x; hole away from the origin
BASE = RosbridgeConfig(
    host="127.0.0.1", port=1, connect_timeout=3.0, pose_topic="/mocap/gripper/pose",
    cmd_topic="/arm/twist_cmd", cmd_type="geometry_msgs/TwistStamped", wrist_service="/wrist/set_soft",
    stop_service="/arm/stop", pose_y_axis="-y", pose_z_axis="+z", alpha_axis="+x",
    hole_position=(0.5, 0.1, 0.2), cmd_y_axis="-y", cmd_z_axis="+z", reconnect_grace=5.0)
SAFE = SafetyConfig(period=0.1, v_max=(0.03, 0.03), a_max=(10.0, 10.0), stale_periods=2.0,
                    max_step_fraction=1.0)


@pytest.fixture
def bridge():
    fx = RosbridgeFixture(BASE, KinematicArm(y=0.0, z=0.02)).start()
    cfg = dataclasses.replace(BASE, port=fx.port)
    backend = RosbridgeBackend(cfg)
    assert fx.wait_for(lambda: backend.latest_pose() is not None), "no pose arrived"
    yield fx, backend
    backend.close()
    fx.close()


def _zero_after(fx, t0, conn=None):
    return any(np.allclose(v, 0.0) and t >= t0 and (conn is None or c == conn) for t, c, v in fx.twists())


def test_pose_and_twist_mapping_and_wrist_service(bridge, tmp_path):
    fx, b = bridge
    p = b.latest_pose()
    y, z = fx.arm.tip()
    assert (p.y, p.z, p.alpha) == pytest.approx((y, z, fx.arm.alpha), abs=1e-4)
    # a tilted pose round-trips through the quaternion
    fx.arm.alpha = 0.2
    assert pose_from_msg(b.cfg, fx.pose_msg(), 0.0).alpha == pytest.approx(0.2)
    fx.arm.alpha = 0.0
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SAFE, log) as r:
        r.set_wrist(True)
        assert fx.arm.soft
        r.send_velocity(0.01, -0.005)
        assert fx.wait_for(lambda: fx.twists() and np.allclose(fx.twists()[-1][2], [0.01, -0.005]))
        msg = fx.ops("publish", BASE.cmd_topic)[-1]["msg"]
        assert msg["header"]["frame_id"] == "base_link"
        assert msg["twist"]["linear"]["y"] == pytest.approx(-0.01)  # task y = world -y
        r.set_wrist(False)
        assert not fx.arm.soft
    calls = [c["args"]["data"] for c in fx.ops("call_service", BASE.wrist_service)]
    assert calls == [True, False]
    assert fx.ops("advertise", BASE.cmd_topic) and fx.ops("subscribe", BASE.pose_topic)


def test_too_large_command_is_clamped_on_the_wire(bridge, tmp_path):
    fx, b = bridge
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SAFE, log) as r:
        r.send_velocity(1.0, -2.0)  # 1 m/s, 2 m/s requested
        assert fx.wait_for(lambda: len(fx.twists()) >= 1)
        time.sleep(0.05)
    received = [v for _, _, v in fx.twists()]
    np.testing.assert_allclose(received[0], [0.03, -0.03])
    assert max(np.abs(received).max(), 0) <= 0.03 + 1e-12
    np.testing.assert_allclose(received[-1], 0.0)  # stopped on exit


def test_watchdog_stops_when_the_mocap_stream_freezes(bridge, tmp_path):
    fx, b = bridge
    log = RunLog(tmp_path / "l.jsonl")
    with pytest.raises((StalePose, RobotError)):
        with SafeRobot(b, SAFE, log) as r:
            drive(r, (0.005, 0.0), 0.3)
            t_pause = time.monotonic()
            fx.pause_poses()
            drive(r, (0.005, 0.0), 2.0)  # must not get far
    log.close()
    assert fx.wait_for(lambda: _zero_after(fx, t_pause))
    moving_after = [t - t_pause for t, _, v in fx.twists() if t > t_pause and not np.allclose(v, 0.0)]
    # stale after 2 periods (0.2 s); allow scheduling slack
    assert not moving_after or max(moving_after) < 0.2 + 0.15
    assert any(e.get("event") == "watchdog" for e in read_log(tmp_path / "l.jsonl"))


def test_watchdog_thread_stops_a_hung_main_loop(bridge, tmp_path):
    fx, b = bridge
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SAFE, log) as r:
        r.send_velocity(0.005, 0.0)
        t_pause = time.monotonic()
        fx.pause_poses()
        time.sleep(0.6)  # the main loop "hangs": no calls at all
        assert _zero_after(fx, t_pause), "the watchdog thread did not stop the arm"
        with pytest.raises(RobotError, match="watchdog"):
            r.send_velocity(0.005, 0.0)


def test_workspace_exit_stops_the_arm(bridge, tmp_path):
    fx, b = bridge
    box = dataclasses.replace(SAFE, box_low=(-0.05, -0.03, -0.8), box_high=(0.006, 0.1, 0.8))
    with pytest.raises(WorkspaceExit):
        with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, box, log) as r:
            drive(r, (0.02, 0.0), 3.0)
    assert fx.arm.tip()[0] > 0.006
    assert fx.wait_for(lambda: np.allclose(fx.twists()[-1][2], 0.0))
    assert fx.ops("call_service", BASE.stop_service)


def test_disconnect_stops_the_arm_after_reconnecting(bridge, tmp_path):
    fx, b = bridge
    log = RunLog(tmp_path / "l.jsonl")
    with pytest.raises(ConnectionLost):
        with SafeRobot(b, SAFE, log) as r:
            drive(r, (0.005, 0.0), 0.3)
            t_drop = time.monotonic()
            fx.drop_connections()
            drive(r, (0.005, 0.0), 3.0)
    log.close()
    # roslibpy reconnects (connection 2); the stop reaches the server there
    assert fx.wait_for(lambda: _zero_after(fx, t_drop, conn=2), timeout=6.0)
    assert [c for c in fx.ops("call_service", BASE.stop_service) if c["conn"] == 2]
    assert not [v for t, c, v in fx.twists() if c == 2 and not np.allclose(v, 0.0)], \
        "a motion command was sent after the connection dropped"
    ev = [e for e in read_log(tmp_path / "l.jsonl") if e.get("event") == "watchdog"]
    assert ev and ev[0]["reason"] == "connection lost"


def test_approach_and_contact_over_ros(bridge, tmp_path):
    fx, b = bridge
    cfg = skills.SkillConfig(rate=10.0)
    # This test is about the skills over ROS, not the watchdog (tested above):
    # allow 1 s of pose silence so that a loaded CI machine's scheduling gaps
    # (the fake arm publishes from a thread of this process) do not trip it.
    safe = dataclasses.replace(SAFE, a_max=(0.5, 0.5), stale_periods=10.0)
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, safe, log) as r:
        obs = skills.Observer()
        assert skills.approach(r, cfg, obs).status == "transition"
        res = skills.contact(r, cfg, obs)
        assert res.status == "transition"
    assert [c["args"]["data"] for c in fx.ops("call_service", BASE.wrist_service)] == [False, True]
    y, z = fx.arm.tip()
    assert y == pytest.approx(-0.010, abs=1e-3) and z == pytest.approx(0.0, abs=1e-4)
    assert fx.arm.arm[1] < -0.001  # the arm pressed below the tip (springs loaded)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_bridge_names_host_and_port(capsys, tmp_path):
    port = _free_port()
    with pytest.raises(ConnectionFailed, match=f"127.0.0.1:{port}"):
        RosbridgeBackend(dataclasses.replace(BASE, port=port, connect_timeout=1.0))
    rc = cli.main(["robot", "learn", "--primitive", "fit", "--backend", "rosbridge", "--host", "127.0.0.1",
                   "--port", str(port), "--connect-timeout", "1", "--out", str(tmp_path / "s")])
    assert rc == 2
    assert f"127.0.0.1:{port}" in capsys.readouterr().err
    # a failed connect leaves no session behind: a retry with other settings in the same --out is allowed
    assert not (tmp_path / "s" / "fit" / "learn.json").exists()
    rc = cli.main(["robot", "learn", "--primitive", "fit", "--backend", "rosbridge", "--host", "127.0.0.1",
                   "--port", str(port), "--connect-timeout", "1", "--n-basis", "4", "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert rc == 2 and f"127.0.0.1:{port}" in err and "different config" not in err, err


# --------------------------------------------------------------------------- faults on the wire


import contextlib
import json


@contextlib.contextmanager
def _bridge(arm=None, wait=True, **fx_kw):
    fx = RosbridgeFixture(BASE, arm or KinematicArm(y=0.0, z=0.02), **fx_kw).start()
    backend = RosbridgeBackend(dataclasses.replace(BASE, port=fx.port))
    try:
        if wait:
            assert fx.wait_for(lambda: backend.latest_pose() is not None), "no pose arrived"
        yield fx, backend
    finally:
        backend.close()
        fx.close()


def test_the_first_pose_of_a_slow_5_hz_stream_is_waited_for(tmp_path):
    """Entering the safety layer right after connecting waits for the first fresh pose,
    so the first command does not meet 'no pose received'."""
    with _bridge(wait=False, pose_hz=5.0, first_pose_delay=0.5) as (fx, b):
        assert b.latest_pose() is None
        with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, dataclasses.replace(SAFE, period=0.2), log) as r:
            sent = r.send_velocity(0.005, 0.0)
        assert sent[0] == pytest.approx(0.005)
    assert [e for e in read_log(tmp_path / "l.jsonl") if e.get("event") == "first_pose"]


def test_no_first_pose_is_a_clear_error_after_a_bounded_wait(tmp_path):
    with _bridge(wait=False) as (fx, b):
        fx.pause_poses()
        t0 = time.monotonic()
        with pytest.raises(StalePose, match=r"no fresh pose from /mocap/gripper/pose .* within 0.5 s"):
            with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SAFE, log, first_pose_timeout=0.5):
                pass
        assert time.monotonic() - t0 < 2.0
    assert not [v for _, _, v in fx.twists() if not np.allclose(v, 0.0)]


def _learn_session(out, horizon=3):
    """A robot learning session folder with an (untrained) policy for each learned primitive."""
    import jax
    import jax.numpy as jnp

    from softpeg_jax.trainer.trained import TrainedPolicy
    from softpeg_jax.policy import init_policy
    from softpeg_jax.robot.learn import LearnConfig, save_policy
    from softpeg_jax.fileio import atomic_write_json

    for p in skills.LEARNED:
        cfg = LearnConfig(primitive=p, horizon=horizon, n_basis=3)
        tcfg = cfg.train_config()
        D = len(tcfg.dims.state_idx)
        params = TrainedPolicy(init_policy(jax.random.PRNGKey(0), tcfg.policy_spec, jnp.zeros(D), jnp.eye(D)),
                               jnp.zeros(D), jnp.ones(D))
        (out / p).mkdir(parents=True)
        atomic_write_json(out / p / "learn.json", {"config": cfg.identity(), "control_hz": 5.0, "trials": []})
        save_policy(out / p / "policy_001.npz", params)
    return out


def _ros_flags(port):
    return ["--backend", "rosbridge", "--host", "127.0.0.1", "--port", str(port), "--pose-topic", BASE.pose_topic,
            "--cmd-topic", BASE.cmd_topic, "--wrist-service", BASE.wrist_service, "--stop-service", BASE.stop_service,
            "--pose-axes", "y=-y,z=+z,alpha=+x", "--cmd-axes", "y=-y,z=+z", "--hole", "0.5,0.1,0.2"]


def test_robot_run_deploys_a_learning_session_over_a_5_hz_pose_stream(tmp_path, capsys):
    """``softpeg robot run --run <robot learn folder>`` against a 5 Hz pose stream works from the
    first start, at the session's rate (5 Hz) and position-only variant, without a --rate flag."""
    run_dir = _learn_session(tmp_path / "session")
    fx = RosbridgeFixture(BASE, KinematicArm(y=0.0, z=0.02), pose_hz=5.0).start()
    try:
        # stale-periods 5: room for a loaded CI machine's scheduling; the first start is what is tested
        rc = cli.main(["robot", "run", *_ros_flags(fx.port), "--run", str(run_dir), "--retries", "0",
                       "--stale-periods", "5", "--out", str(tmp_path / "out")])
    finally:
        fx.close()
    err = capsys.readouterr().err
    assert rc in (0, 1), err
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [p["name"] for p in summary["primitives"]][:3] == ["approach", "contact", "fit"], summary
    pol = [x for x in read_log(tmp_path / "out" / "robot_log.jsonl") if x.get("event") == "policies"][0]
    assert pol["rate"] == 5.0 and pol["position_only"] is True
    assert "Traceback" not in err


def test_a_sign_flipped_command_axis_stops_the_recovery_lift_at_once(tmp_path):
    """With z flipped, the lift drives down: it stops within a fraction of a second,
    not after the whole move timeout."""
    with _bridge(arm=KinematicArm(y=0.0, z=0.03), cmd_flip="z") as (fx, b):
        safe = dataclasses.replace(SAFE, period=0.2, a_max=(0.3, 0.3), stale_periods=5.0)
        cfg = skills.SkillConfig(rate=5.0, move_timeout=4.0)
        z0 = fx.arm.tip()[1]
        t0 = time.monotonic()
        with pytest.raises(MoveDiverged, match="moving away from the goal"):
            with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, safe, log) as r:
                skills.lift(r, cfg)
        assert time.monotonic() - t0 < 1.5
        assert fx.wait_for(lambda: np.allclose(fx.twists()[-1][2], 0.0))
        assert z0 - fx.arm.tip()[1] < 0.012  # went the wrong way only briefly


@pytest.mark.parametrize("fault, message", [("zero_quaternion", "quaternion is all zeros"),
                                            ("no_pose", "no 'pose'"),
                                            ("string_field", "not a number")])
def test_a_malformed_pose_message_stops_the_arm_with_one_clear_error(tmp_path, capfd, fault, message):
    with _bridge() as (fx, b):
        with pytest.raises(BadPose, match=message):
            with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SAFE, log) as r:
                drive(r, (0.005, 0.0), 0.3)
                t_fault = time.monotonic()
                fx.inject(fault)
                drive(r, (0.005, 0.0), 3.0)
        assert fx.wait_for(lambda: _zero_after(fx, t_fault))
        first_zero = min(t for t, _, v in fx.twists() if t >= t_fault and np.allclose(v, 0.0))
        assert first_zero - t_fault < 1.0
        # the mocap sends nothing usable: the stop is sent but cannot be confirmed
        assert r.stop_delivered and r.stop_confirmed is False
    out = capfd.readouterr()
    assert "Traceback" not in out.err + out.out


def test_pose_messages_are_validated():
    good = RosbridgeFixture(BASE).pose_msg()
    assert np.isfinite(pose_from_msg(BASE, good, 0.0).as_array()).all()
    nan = json.loads(json.dumps(good))
    nan["pose"]["position"]["y"] = float("nan")  # lost tracking: passes as NaN, the safety layer stops on it
    p = pose_from_msg(BASE, nan, 0.0)
    assert np.isnan(p.y) and np.isfinite([p.z, p.alpha]).all()  # only the lost coordinate (task y = mocap -y)
    nan["pose"]["position"] = {**good["pose"]["position"], "x": float("nan")}  # a coordinate the task frame omits
    assert np.isfinite(pose_from_msg(BASE, nan, 0.0).as_array()).all()
    for bad in ({}, {"pose": {"position": {"x": 0, "y": 0}}}, {"pose": None},
                {"pose": {**good["pose"], "orientation": {"x": True, "y": 0, "z": 0, "w": 1}}}):
        with pytest.raises(MalformedPose):
            pose_from_msg(BASE, bad, 0.0)
    with pytest.raises(ValueError, match="alpha axis"):
        dataclasses.replace(BASE, alpha_axis="-y")  # the task y axis itself
    with pytest.raises(ValueError, match="port"):
        dataclasses.replace(BASE, port=70000)


def test_a_drop_for_good_reports_that_the_zero_twist_was_not_delivered(tmp_path, capsys, monkeypatch):
    """After the bridge went away for good, the CLI says the stop was NOT delivered (never
    'arm stopped'), once the reconnection grace is over, not several graces later."""
    import types

    from softpeg_jax.robot import cli_run

    fx = RosbridgeFixture(BASE, KinematicArm(y=0.0, z=0.02)).start()
    b = RosbridgeBackend(dataclasses.replace(BASE, port=fx.port, reconnect_grace=1.0))
    assert fx.wait_for(lambda: b.latest_pose() is not None)
    dropped = {}

    def graph(robot, *a, **k):
        drive(robot, (0.005, 0.0), 0.3)
        fx.close()
        dropped["t"] = time.monotonic()
        drive(robot, (0.005, 0.0), 3.0)

    monkeypatch.setattr(skills, "run_robot_skill_graph", graph)
    args = types.SimpleNamespace(out=str(tmp_path / "out"), rate=10.0)
    pols = {p: skills.LoadedPolicy(lambda obs: np.zeros(2), 3, 10.0, "test") for p in skills.LEARNED}
    try:
        rc = cli_run.run_graph(args, b, SAFE, skills.SkillConfig(rate=10.0), pols)
        elapsed = time.monotonic() - dropped["t"]
    finally:
        b.close()
    err = capsys.readouterr().err
    assert rc == 6, err  # the zero twist could not be sent
    assert "NOT delivered" in err and "arm stopped" not in err, err
    assert elapsed < 1.0 + 2.0, elapsed  # one grace period (1 s), not one per stop
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["stopped"] == "ConnectionLost" and summary["stop_delivered"] is False


def test_bad_cli_numbers_and_partial_axis_mappings_are_refused_in_one_line(capsys):
    for flags, message in ((["--port", "70000"], "port in 1..65535"), (["--port", "0"], "port in 1..65535"),
                           (["--pose-axes", "y=+y,z=+z"], "missing alpha"), (["--cmd-axes", "y=+x"], "missing z"),
                           (["--retries", "-1"], ">= 0"), (["--session", "x"], "integer"),
                           (["--horizon", "fit=0"], "PRIMITIVE=T"), (["--connect-timeout", "nan"], "finite")):
        with pytest.raises(SystemExit) as exc:
            cli.main(["robot", "run", "--backend", "rosbridge", "--run", ".", *flags])
        assert exc.value.code == 2, flags
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (flags, err)
    # axes that parse but do not make a frame: one line, exit code 2
    rc = cli.main(["robot", "run", "--backend", "rosbridge", "--untrained", "--pose-axes", "y=+x,z=+z,alpha=+x"])
    assert rc == 2  # refused before the axes matter (untrained on a real arm)
    capsys.readouterr()
