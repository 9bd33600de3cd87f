"""``softpeg robot run``: the skill graph with a policy folder's (or untrained) policies;
``robot_log.jsonl`` and ``summary.json``."""

from __future__ import annotations

import sys

from softpeg_jax.robot.cli_outcome import exit_code, normal_end, stopped


def prepare(args):
    """The run's policies, restored and compiled before connecting; returns the job
    ``(backend, safety) -> exit code``."""
    from softpeg_jax.robot.rollout import SkillConfig

    cfg = SkillConfig(rate=args.rate, position_only=args.variant == "low_pos", max_retries=args.retries,
                      horizons=args.horizons, on_failure="continue" if args.continue_on_failure else "stop")
    if args.untrained:
        from softpeg_jax.robot.policies import fresh_policies

        pols = fresh_policies(cfg.variant, seed=args.seed)
    else:
        from softpeg_jax.robot.policies import load_policies

        pols = load_policies(args.run_dir, args.settings, cfg.variant, session=args.session)
    return lambda backend, safety: run_graph(args, backend, safety, cfg, pols)


def run_graph(args, backend, safety, cfg, pols) -> int:
    """The skill graph on ``backend`` behind the safety layer; writes ``robot_log.jsonl`` and
    ``summary.json`` under ``--out`` and returns the exit code."""
    import time
    from pathlib import Path

    from softpeg_jax.fileio import atomic_write_json
    from softpeg_jax.robot import skills
    from softpeg_jax.robot.rollout import horizons_for
    from softpeg_jax.robot.runlog import RunLog
    from softpeg_jax.robot.safety import SafeRobot

    out = Path(args.out or Path("robot_runs") / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()))
    log = RunLog(out / "robot_log.jsonl")
    robot = SafeRobot(backend, safety, log, first_pose_timeout=getattr(args, "first_pose_timeout", 5.0))
    try:
        with robot:
            log.event(robot.now(), "policies", sources={p: lp.source for p, lp in pols.items()},
                      rate=args.rate, position_only=cfg.position_only)
            res = skills.run_robot_skill_graph(robot, {p: lp.controller for p, lp in pols.items()},
                                               horizons_for(pols, cfg), cfg)
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - the safety layer's (3) or another error (4)
        stopped_by = "KeyboardInterrupt" if isinstance(e, KeyboardInterrupt) else type(e).__name__
        atomic_write_json(out / "summary.json", {
            "success": False, "stopped": stopped_by,
            "message": "interrupted (Ctrl-C)" if isinstance(e, KeyboardInterrupt) else str(e),
            "stop_delivered": robot.stop_delivered, "stop_error": robot.stop_error,
            "stop_confirmed": robot.stop_confirmed, "stop_confirm_detail": robot.stop_confirm_detail,
            "stop_sent_at": _since_start(robot)})
        print(stopped(robot, e, log.path), file=sys.stderr)
        return exit_code(e, robot)
    finally:
        log.close()
    summary = {"success": res.success, "failed_at": res.failed_at, "attempts": res.attempts,
               "primitives": [{"name": r.name, "status": r.status, "n_steps": r.n_steps, "reason": r.reason,
                               "final_obs": r.obs[-1].tolist() if len(r.obs) else None} for r in res.results],
               "stop_delivered": robot.stop_delivered, "stop_confirmed": robot.stop_confirmed,
               "stop_confirm_detail": robot.stop_confirm_detail}
    atomic_write_json(out / "summary.json", summary)
    why = ""
    if not res.success:
        last = [r for r in res.results if r.name == res.failed_at]
        why = f" ({last[-1].reason})" if last and last[-1].reason else ""
    print(f"skill graph {'succeeded' if res.success else 'failed at ' + str(res.failed_at) + why}; "
          f"attempts {res.attempts}; log {log.path}")
    return normal_end(robot, 0 if res.success else 1, log.path)


def _since_start(robot):
    if robot.stop_sent_at is None or robot.started_at is None:
        return None
    return robot.stop_sent_at - robot.started_at
