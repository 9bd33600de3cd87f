"""Policy folders meet the robot: the settings reader, the rate/variant choice of
``softpeg robot run``, compilation before the arm moves, help and start-up."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from softpeg_jax import cli
from softpeg_jax.robot import cli_args


def _sweep_folder(d, **config):
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"primitives": ["fit", "align", "insertion"], **config}))
    return d


ROBOT_PRESET = {"variants": ["low_pos", "full_pos"],
                "train": {"control_hz": 5.0, "horizons": {"fit": 10, "align": 10, "insertion": 15}}}


def test_run_settings_of_old_and_new_training_runs_and_of_learning_sessions(tmp_path):
    from softpeg_jax.robot.runinfo import choose_variant, read_run_settings

    old = read_run_settings(_sweep_folder(tmp_path / "old", variants=["low", "full"]))
    assert (old.kind, old.control_hz, old.horizons, old.variants) == \
        ("sweep", 20.0, {"fit": 15, "align": 10, "insertion": 10}, ("low", "full"))
    new = read_run_settings(_sweep_folder(tmp_path / "new", **ROBOT_PRESET))
    assert (new.control_hz, new.horizons, new.variants) == \
        (5.0, {"fit": 10, "align": 10, "insertion": 15}, ("low_pos", "full_pos"))
    s = tmp_path / "session" / "fit"
    s.mkdir(parents=True)
    (s / "learn.json").write_text(json.dumps({"config": {"variant": "low_pos", "horizon": 10}, "trials": []}))
    (s / "policy_001.npz").write_bytes(b"")
    learn = read_run_settings(tmp_path / "session")
    assert (learn.kind, learn.control_hz, learn.horizons["fit"], learn.variants, learn.primitives) == \
        ("learn", 5.0, 10, ("low_pos",), ("fit",))
    with pytest.raises(ValueError, match="neither a training run folder"):
        read_run_settings(tmp_path)
    with pytest.raises(ValueError, match="control_hz"):
        read_run_settings(_sweep_folder(tmp_path / "bad", train={"control_hz": "fast"}))
    assert choose_variant(old, None) == "low" and choose_variant(new, None) == "low_pos"
    with pytest.raises(ValueError, match="--position-only needs the low_pos variant"):
        choose_variant(old, True)


def _resolved(argv):
    args = cli.build_parser().parse_args(argv)
    assert cli_args.check_run_args(args) is None
    return args, cli_args.resolve(args)


def test_robot_run_takes_rate_horizons_and_variant_from_the_folder(tmp_path):
    run = str(_sweep_folder(tmp_path / "robot", **ROBOT_PRESET))
    args, err = _resolved(["robot", "run", "--backend", "sim", "--run", run])
    assert err is None and args.rate == 5.0 and args.variant == "low_pos"
    assert args.horizons == {"fit": 10, "align": 10, "insertion": 15}
    args, err = _resolved(["robot", "run", "--backend", "sim", "--run", run, "--horizon", "fit=4", "--rate", "5"])
    assert err is None and args.horizons["fit"] == 4
    old = str(_sweep_folder(tmp_path / "old", variants=["low", "low_pos"]))
    args, err = _resolved(["robot", "run", "--backend", "sim", "--run", old])
    assert err is None and args.rate == 20.0 and args.variant == "low"


def test_robot_run_refuses_a_rate_or_variant_mismatch_in_one_line(tmp_path, capsys):
    run = str(_sweep_folder(tmp_path / "robot", **ROBOT_PRESET))
    for flags, message in ((["--rate", "20"], "trained at 5 Hz"),
                           (["--no-position-only"], "needs the low variant")):
        rc = cli.main(["robot", "run", "--backend", "sim", "--run", run, *flags])
        err = capsys.readouterr().err
        assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, err


def test_help_shows_the_defaults(capsys):
    with pytest.raises(SystemExit):
        cli.main(["robot", "run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    for shown in ("--port PORT rosbridge websocket port (default: 9090)", "after a failed attempt (default: 2)",
                  "ydot,zdot (default: 0.03,0.03)", "(default: y=+x,z=+z,alpha=+y)"):
        assert shown in out, shown


def test_mjx_is_imported_without_the_warp_messages():
    code = ("import softpeg_jax.robot.learn; "
            "import sys; print('mjx' if 'mujoco.mjx' in sys.modules else 'no mjx')")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "mjx" and "warp" not in p.stdout + p.stderr, (p.stdout, p.stderr)


def test_restoring_a_policy_needs_no_sweep_code():
    code = ("import sys; sys.modules['softpeg_jax.sweep'] = None\n"  # any import of the sweep package fails
            "from softpeg_jax.checkpoint import CheckpointError\n"
            "from softpeg_jax.deploy import restore_policy\n"
            "try:\n    restore_policy('/nonexistent/run', 'fit')\n"
            "except CheckpointError as e:\n    print('refused:', e)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("refused: run folder /nonexistent/run does not exist"), p.stdout


class RealTimeArm:
    """The kinematic arm on the wall clock (a real-time backend: compilation takes arm time)."""

    simulated = False

    def __init__(self, y, z):
        from softpeg_jax.robot.kinematic import KinematicArm, KinematicBackend

        self.inner = KinematicBackend(KinematicArm(y, z))
        self.t0 = time.monotonic()

    def now(self):
        return time.monotonic() - self.t0

    def _advance(self):
        dt = self.now() - self.inner.arm.t
        if dt > 0:
            self.inner.arm.advance(dt)

    def latest_pose(self):
        self._advance()
        return self.inner.arm.pose()

    def send_velocity(self, ydot, zdot):
        self._advance()
        self.inner.send_velocity(ydot, zdot)

    def set_wrist(self, soft):
        self.inner.set_wrist(soft)

    def stop(self):
        self.send_velocity(0.0, 0.0)

    def sleep_until(self, t):
        dt = t - self.now()
        if dt > 0:
            time.sleep(dt)

    def move_to(self, *a, **k):
        raise NotImplementedError

    connected = True

    def close(self):
        self.stop()


def test_learning_trials_compile_their_policy_before_the_arm_moves(tmp_path):
    """On a real-time arm, every step of a learning trial (step 0 included) holds its command
    for its period: the policy is compiled before the trial starts, not at its first step."""
    import jax

    from softpeg_jax.robot.learn import LearnConfig, RobotLearner
    from softpeg_jax.robot.runlog import RunLog
    from softpeg_jax.robot.safety import SafeRobot, SafetyConfig
    from softpeg_jax.robot.skills import SkillConfig

    jax.config.update("jax_enable_x64", True)
    learner = RobotLearner(tmp_path, LearnConfig(primitive="fit", horizon=3, n_basis=3, trials=1))
    learner._learn_step = lambda key, *a: (a[-1], jax.numpy.asarray(0.0))  # no GP fit: only the trial
    safe = SafetyConfig(period=0.2, a_max=(0.5, 0.5), stale_periods=3.0)
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(RealTimeArm(-0.01, 0.006), safe, log) as r:
        for _ in range(2):
            learner.run_next_trial(r, {}, {}, SkillConfig(rate=5.0))
    with np.load(tmp_path / "fit" / "trial_001.npz") as z:
        assert str(z["kind"]) == "policy"
        assert z["valid"].all(), z["held"]
        assert z["held"] == pytest.approx(0.2, abs=0.05)
    meta = json.loads((tmp_path / "fit" / "learn.json").read_text())
    assert meta["control_hz"] == 5.0
