"""``softpeg robot learn``: PILCO for one primitive on the arm, one trial at a time (resumable)."""

from __future__ import annotations

import sys

from softpeg_jax.robot.cli_outcome import exit_code, normal_end, stopped


def prepare(args):
    """The learner (a saved session checked) and the earlier primitives' policies, before
    connecting; returns the job ``(backend, safety) -> exit code``."""
    from softpeg_jax.robot.learn import LearnConfig, RobotLearner
    from softpeg_jax.robot.policies import earlier_policies
    from softpeg_jax.robot.rollout import SkillConfig

    lcfg = LearnConfig(primitive=args.primitive, variant=args.variant, random_trials=args.random_trials,
                       trials=args.trials, horizon=args.horizon, seed=args.seed, n_basis=args.n_basis,
                       gp_steps=args.gp_steps, opt_steps=args.opt_steps, opt_restarts=args.opt_restarts)
    cfg = SkillConfig(rate=args.rate, position_only=args.variant.endswith("_pos"))
    horizons: dict = {}
    learner = RobotLearner(args.out, lcfg, control_hz=args.rate)  # checks a saved session; writes nothing
    prev = earlier_policies(args.primitive, args.out, args.run_dir, args.variant, horizons, control_hz=args.rate)
    return lambda backend, safety: learn(args, backend, safety, learner, prev, horizons, cfg)


def learn(args, backend, safety, learner, prev, horizons, cfg) -> int:
    """The session's remaining trials on ``backend`` behind the safety layer; returns the exit code."""
    from pathlib import Path

    from softpeg_jax.robot.runlog import RunLog
    from softpeg_jax.robot.safety import SafeRobot

    log = RunLog(Path(args.out) / "robot_log.jsonl")
    robot = SafeRobot(backend, safety, log, first_pose_timeout=getattr(args, "first_pose_timeout", 5.0))
    try:
        with robot:
            while True:
                info = learner.run_next_trial(robot, prev, horizons, cfg)
                if info is None:
                    break
                print(f"{args.primitive} trial {info['trial']} ({info['kind']}): {info['status']}, "
                      f"error {info['error']:.4g}, predicted return {info['predicted_return']:.4g}", flush=True)
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - the safety layer's (3) or another error (4)
        print(stopped(robot, e, log.path, "; saved trials are kept, re-run to resume"), file=sys.stderr)
        return exit_code(e, robot)
    finally:
        log.close()
    print(f"{args.primitive}: {learner.cfg.n_total} trials in {learner.dir}")
    return normal_end(robot, 0, log.path)
