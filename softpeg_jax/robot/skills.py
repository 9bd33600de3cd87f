"""Skill graph runner: approach -> contact -> fit -> align -> insertion on any robot interface.

The primitives, their targets and their conditions (pre-condition, error =
outside the operating range, transition) come from
:mod:`softpeg_jax.envs.primitives`, the same data the simulator trains on.
Each primitive runs as in :mod:`.moves` (approach, contact: pre-designed
moves) or :mod:`.rollout` (fit, align, insertion: ``T`` steps of the learned
policy at the fixed rate); after a learned primitive's ``T`` steps its
transition condition decides: next primitive, or back to the pre-condition and
retry (up to ``max_retries``).

"Back to the pre-condition" on a real arm: stop, lift ``lift`` metres and move
back inside the workspace box (box relaxed for this move only, see
:func:`~.moves.lift`), then re-run approach, contact and the earlier learned
primitives, which is how the pre-condition of a primitive is reached in the
first place (a failed contact is retried through approach, too). A primitive
that went the wrong way has its command axes crawled
(:func:`~.moves.check_command_axes`) before it is tried again, and is not
tried a third time after going the wrong way twice.

The names of :mod:`.rollout` and :mod:`.moves` that make up a run
(:class:`SkillConfig`, :class:`Observer`, :func:`run_primitive`,
:func:`approach`, :func:`contact`, :func:`lift`, ...) are importable from here too.
"""

from __future__ import annotations

from dataclasses import dataclass

from softpeg_jax.names import LEARNED, ORDER

from .interface import WorkspaceExit
from .moves import approach, check_command_axes, contact, lift
from .rollout import (
    REAL_ROBOT_HORIZONS,
    LoadedPolicy,
    Observer,
    PrimitiveResult,
    ProgressCheck,
    SkillConfig,
    ended_before_first_step,
    horizons_for,
    load_primitives,
    next_tick,
    run_primitive,
    warm_up,
    warmed,
    workspace_error,
)


@dataclass
class RobotGraphResult:
    """The skill graph on an arm: ``attempts[name]`` counts every execution of each
    primitive (the re-runs on the way back to a pre-condition included);
    ``results`` holds them in order."""

    success: bool
    attempts: dict
    results: list  # PrimitiveResult per execution, in order
    failed_at: str | None = None


def reach_start(robot, primitive: str, policies: dict, horizons: dict, cfg: SkillConfig,
                observer: Observer, results: list | None = None) -> bool:
    """Run approach, contact and the learned primitives before ``primitive``; True if all
    transitioned (the pre-condition of ``primitive`` is then checked by the caller)."""
    results = [] if results is None else results
    for res_fn in (approach, contact):
        r = res_fn(robot, cfg, observer)
        results.append(r)
        if r.status != "transition":
            return False
    for p in LEARNED[: LEARNED.index(primitive)]:
        r = run_primitive(robot, p, policies[p], horizons[p], cfg, observer)
        results.append(r)
        if r.status != "transition":
            return False
    return True


def _attempts(results: list) -> dict:
    return {p: sum(r.name == p for r in results) for p in ORDER}


def _reach_contact(robot, cfg: SkillConfig, observer: Observer, results: list) -> str | None:
    """Approach, then contact; a failed one goes back through approach (n1, n2). Returns
    None once contact transitioned, else the primitive that failed all its attempts."""
    fails = {"approach": 0, "contact": 0}
    while True:
        r = approach(robot, cfg, observer)
        results.append(r)
        if r.status == "transition":
            r = contact(robot, cfg, observer)
            results.append(r)
            if r.status == "transition":
                return None
        fails[r.name] += 1
        if fails[r.name] > cfg.max_retries:
            return r.name
        robot.log.event(robot.now(), "back_to_precondition", primitive=r.name, attempt=fails[r.name])
        lift(robot, cfg)


def _start_learned(robot, p: str, spec, observer: Observer, results: list) -> bool:
    """Whether learned primitive ``p`` may start: its first pose is inside the box and its
    pre-condition holds (else the ended attempt is added to ``results``)."""
    try:
        obs0 = observer(robot.latest_pose())
    except WorkspaceExit as e:  # the error condition, before the first step
        results.append(workspace_error(robot, p, e))
        return False
    satisfied = bool(load_primitives().precondition(spec, obs0))
    robot.log.event(robot.now(), "precondition", primitive=p, satisfied=satisfied, obs=obs0)
    if not satisfied:  # as in the simulated graph: the hand-over did not hold
        results.append(ended_before_first_step(robot, p, "fail", "pre-condition not met at the start", obs0))
        return False
    return True


def _run_learned(robot, p: str, policies: dict, horizons: dict, cfg: SkillConfig, observer: Observer,
                 results: list) -> bool:
    """Learned primitive ``p`` (n3..n5) with its retries; True once it transitioned."""
    spec = load_primitives().get_spec(p)
    wrong_ways = 0
    for attempt in range(cfg.max_retries + 1):
        if attempt > 0:  # back to the pre-condition
            last = results[-1] if results else None
            went_wrong = last is not None and last.name == p and last.wrong_way
            wrong_ways += went_wrong
            if wrong_ways >= 2:  # the axes were checked after the first: the policy drives it so
                robot.log.event(robot.now(), "no_retry", primitive=p, reason="wrong way twice")
                return False
            robot.log.event(robot.now(), "back_to_precondition", primitive=p, attempt=attempt)
            lift(robot, cfg)
            if went_wrong:  # never repeat a wrong-way motion: check its command axes first
                check_command_axes(robot, spec)
            sub: list = []
            reached = reach_start(robot, p, policies, horizons, cfg, observer, sub)
            results.extend(sub)
            if not reached:
                continue
        if not _start_learned(robot, p, spec, observer, results):
            continue
        r = run_primitive(robot, p, policies[p], horizons[p], cfg, observer)
        results.append(r)
        if r.status == "transition":
            return True
    return False


def run_robot_skill_graph(robot, policies: dict, horizons: dict, cfg: SkillConfig) -> RobotGraphResult:
    """The whole graph on an arm (host loop), with conditions and retries.

    Args:
      robot: the :class:`~.safety.SafeRobot` (or any robot interface with a ``log``).
      policies: ``{primitive: controller}``, obs (6,) -> command (2,) m/s, for
        fit, align, insertion; compiled already (their first call is not warmed here).
      horizons: ``{primitive: T}``.
      cfg: the run's :class:`SkillConfig`.

    Returns:
      :class:`RobotGraphResult`.

    Raises:
      ValueError: a learned primitive has no policy.
      RobotError: the safety layer stopped the arm (MoveDiverged, StalePose, ...).
    """
    missing = [p for p in LEARNED if p not in policies]
    if missing:
        raise ValueError(f"no policy for primitive(s) {missing}")
    warm_up()
    observer = Observer()
    results: list[PrimitiveResult] = []
    failed = _reach_contact(robot, cfg, observer, results)
    if failed is not None:
        attempts = _attempts(results)
        robot.log.event(robot.now(), "graph_end", success=False, failed_at=failed, attempts=attempts)
        return RobotGraphResult(False, attempts, results, failed)
    graph_ok = True
    failed_at = None
    for p in LEARNED:
        if not _run_learned(robot, p, policies, horizons, cfg, observer, results):
            graph_ok = False
            failed_at = failed_at or p
            if cfg.on_failure == "stop":
                break
    robot.stop(reason="graph end")
    attempts = _attempts(results)
    robot.log.event(robot.now(), "graph_end", success=graph_ok, failed_at=failed_at, attempts=attempts)
    return RobotGraphResult(graph_ok, attempts, results, failed_at)


__all__ = ["SkillConfig", "Observer", "ProgressCheck", "check_command_axes", "run_primitive", "next_tick", "warm_up",
           "run_robot_skill_graph", "RobotGraphResult", "PrimitiveResult", "reach_start", "approach",
           "contact", "lift", "warmed", "horizons_for", "LoadedPolicy",
           "REAL_ROBOT_HORIZONS"]
