"""``softpeg robot check``: the guided bring-up (:mod:`.bringup`) and its calibration file."""

from __future__ import annotations

import sys

from softpeg_jax.robot.cli_outcome import exit_code, stop_state, stopped


def prepare(args):
    """The check settings; returns the job ``(backend, safety) -> exit code``."""
    from softpeg_jax.robot.bringup import CheckConfig

    ccfg = CheckConfig(crawl_speed=args.crawl_speed, travel=args.travel, descent_speed=args.descent_speed,
                       max_descent=args.max_descent)  # each checked > 0 by its flag
    return lambda backend, safety: check(args, backend, safety, ccfg)


def check(args, backend, safety, ccfg) -> int:
    """``softpeg robot check``: the bring-up steps, then the calibration file (only if all passed)."""
    from pathlib import Path

    from softpeg_jax.robot import bringup
    from softpeg_jax.robot.runlog import RunLog
    from softpeg_jax.robot.safety import SafeRobot

    out = Path(args.out)
    log = RunLog(out.with_name(out.stem + "_log.jsonl"))
    robot = SafeRobot(backend, safety, log, first_pose_timeout=args.first_pose_timeout)
    print(f"softpeg robot check: {args.backend} backend, control rate {args.rate:g} Hz; Ctrl-C stops the arm",
          flush=True)
    try:
        with robot:
            results = bringup.run_checks(robot, ccfg)
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - a refused check (3) or another error (4)
        print(stopped(robot, e, log.path, f"; no calibration written to {out}"), file=sys.stderr)
        return exit_code(e, robot)
    finally:
        log.close()
    extra = {}
    if args.backend == "rosbridge":
        extra = {"pose_axes": args.pose_axes, "cmd_axes": args.cmd_axes, "hole": tuple(args.hole),
                 "alpha_offset": args.alpha_offset}
    data = bringup.calibration(results, backend=args.backend, control_hz=args.rate, **extra)
    head, override = stop_state(robot)
    if override is not None:  # the checks passed, but the arm's state did not confirm the final stop
        print(f"softpeg robot: warning: {head}; no calibration written to {out} (log: {log.path})",
              file=sys.stderr)
        return override
    out.parent.mkdir(parents=True, exist_ok=True)
    bringup.write_calibration(out, data)
    dz = 1e3 * data["surface_z_measured"]
    hole = f"; hole corrected to {','.join(f'{v:.4f}' for v in data['hole'])} (--hole)" if "hole" in data else ""
    print(f"all checks passed: surface at z = {dz:+.2f} mm in the given frame{hole}; calibration written to {out} "
          f"(use: --calibration {out})")
    if abs(dz) > 0.5 and "hole" not in data:
        print("note: the surface is more than 0.5 mm from z = 0: fit's pre-condition needs the hole height "
              "to 0.5 mm", file=sys.stderr)
    return 0
