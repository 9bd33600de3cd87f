"""The sim backend (MJX model) behind the robot interface: skill graph, CLI, learning on the "robot".

All tests run at the default 5 Hz so the one PegEnv (and its jitted step) is shared.
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softpeg_jax import cli
from softpeg_jax.robot import skills
from softpeg_jax.robot.runlog import RunLog, read_log
from softpeg_jax.robot.safety import SafeRobot, SafetyConfig
from softpeg_jax.robot.sim import SimBackend

RATE = 5.0


def test_sim_runs_the_whole_skill_graph(tmp_path):
    """approach -> contact -> fit -> align -> insertion in the MJX model, all transitions taken,
    with the envs' scripted reference controllers standing in for good policies."""
    from softpeg_jax.envs.scripted import SCRIPTED

    b = SimBackend(control_hz=RATE)
    fns = {p: jax.jit(SCRIPTED[p]) for p in skills.LEARNED}
    pols = {p: (lambda o, f=f: np.asarray(f(jnp.asarray(o)))) for p, f in fns.items()}
    cfg = skills.SkillConfig(rate=RATE, max_retries=1)
    log = RunLog(tmp_path / "robot_log.jsonl")
    with SafeRobot(b, SafetyConfig(period=1 / RATE), log) as r:
        res = skills.run_robot_skill_graph(r, pols, {"fit": 4, "align": 3, "insertion": 3}, cfg)
    log.close()
    assert res.success, [(x.name, x.status, x.reason) for x in res.results]
    assert [x.name for x in res.results] == list(skills.ORDER)
    assert all(x.status == "transition" for x in res.results)
    final = res.results[-1].obs[-1]
    assert final[1] < -0.014  # the peg is at the bottom of the hole (insertion target z = -15 mm)
    assert b.wrist_calls[:2] == [False, True]  # rigid for approach, soft from contact on
    recs = read_log(tmp_path / "robot_log.jsonl")
    ticks = [x for x in recs if x["kind"] == "tick" and x.get("primitive") == "fit"]
    assert len(ticks) == 4 and all(len(x["obs"]) == 6 for x in ticks)
    assert recs[-1]["event"] == "end"


def test_the_robot_runner_holds_a_primitive_still_once_it_is_done(tmp_path):
    """A fit that never stops by itself (a constant push) sends zero velocity from the
    step after its done condition (success) held on an observation, as in the simulator."""
    from softpeg_jax.envs import primitives as P
    from softpeg_jax.envs.scripted import SCRIPTED

    b = SimBackend(control_hz=RATE)
    push = 0.015  # 3 mm a step at 5 Hz, with no stop of its own
    fns = {p: jax.jit(SCRIPTED[p]) for p in skills.LEARNED}
    pols = {p: (lambda o, f=f: np.asarray(f(jnp.asarray(o)))) for p, f in fns.items()}
    pols["fit"] = lambda o: np.array([push, 0.0])
    cfg = skills.SkillConfig(rate=RATE, max_retries=0)
    log = RunLog(tmp_path / "robot_log.jsonl")
    with SafeRobot(b, SafetyConfig(period=1 / RATE), log) as r:
        res = skills.run_robot_skill_graph(r, pols, {"fit": 8, "align": 3, "insertion": 3}, cfg)
    log.close()
    fit = next(x for x in res.results if x.name == "fit")
    assert fit.status == "transition", fit.reason
    done = np.asarray(P.done(P.PRIMITIVES["fit"], fit.obs[:-1]))
    first = int(np.argmax(done))
    assert done.any() and 0 < first < 7
    np.testing.assert_allclose(fit.actions[:first, 0], push)
    np.testing.assert_array_equal(fit.actions[first:], 0.0)
    recs = read_log(tmp_path / "robot_log.jsonl")
    ev = [x for x in recs if x["kind"] == "event" and x["event"] == "primitive_done" and x["primitive"] == "fit"]
    assert len(ev) == 1 and ev[0]["step"] == first


def test_the_robot_graph_does_not_start_a_primitive_whose_pre_condition_fails(tmp_path, monkeypatch):
    """As in the simulated skill graph, a hand-over whose pre-condition does not hold is a
    failed attempt (not only logged)."""
    from softpeg_jax.envs import primitives as prims
    from softpeg_jax.envs.scripted import SCRIPTED

    real = prims.precondition
    monkeypatch.setattr(prims, "precondition",
                        lambda spec, obs: False if spec.name == "align" else real(spec, obs))
    b = SimBackend(control_hz=RATE)
    calls = {p: 0 for p in skills.LEARNED}

    def policy(p):
        f = jax.jit(SCRIPTED[p])

        def act(o):
            calls[p] += 1
            return np.asarray(f(jnp.asarray(o)))
        return act

    log = RunLog(tmp_path / "robot_log.jsonl")
    with SafeRobot(b, SafetyConfig(period=1 / RATE), log) as r:
        res = skills.run_robot_skill_graph(r, {p: policy(p) for p in skills.LEARNED},
                                     {"fit": 4, "align": 3, "insertion": 3},
                                     skills.SkillConfig(rate=RATE, max_retries=0))
    log.close()
    assert not res.success and res.failed_at == "align"
    assert (res.results[-1].name, res.results[-1].status) == ("align", "fail")
    assert "pre-condition" in res.results[-1].reason and res.results[-1].n_steps == 0
    assert calls["fit"] == 4 and calls["align"] == 0 and calls["insertion"] == 0
    pre = [x for x in read_log(tmp_path / "robot_log.jsonl") if x.get("event") == "precondition"]
    assert [(x["primitive"], x["satisfied"]) for x in pre] == [("fit", True), ("align", False)]


def test_cli_run_with_untrained_policies_retries_and_logs(tmp_path, capsys):
    """The restore path's controller (policy_controller over freshly initialised RBF
    policies): fit cannot transition, so the runner goes back to the pre-condition and retries."""
    out = tmp_path / "run"
    rc = cli.main(["robot", "run", "--backend", "sim", "--untrained", "--position-only", "--retries", "1",
                   "--horizon", "fit=5", "--out", str(out)])
    assert rc == 1, capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["success"] is False and summary["failed_at"] == "fit"
    assert summary["attempts"]["fit"] == 2
    names = [p["name"] for p in summary["primitives"]]
    assert names == ["approach", "contact", "fit", "approach", "contact", "fit"]
    ev = [x["event"] for x in read_log(out / "robot_log.jsonl") if x["kind"] == "event"]
    assert "back_to_precondition" in ev and ev[-1] == "end"
    pol = [x for x in read_log(out / "robot_log.jsonl") if x.get("event") == "policies"][0]
    assert pol["position_only"] and pol["sources"]["fit"] == "fresh:fit/low_pos"

    # replay that log with the same policies: same decisions, same policy commands
    rep = tmp_path / "replay"
    rc = cli.main(["robot", "run", "--backend", "replay", "--replay", str(out), "--untrained", "--position-only",
                   "--retries", "1", "--horizon", "fit=5", "--out", str(rep)])
    assert rc == 1
    again = json.loads((rep / "summary.json").read_text())
    assert [(p["name"], p["status"]) for p in again["primitives"]] == \
        [(p["name"], p["status"]) for p in summary["primitives"]]

    def fit_cmds(d):
        return np.array([x["cmd"] for x in read_log(d / "robot_log.jsonl")
                         if x["kind"] == "tick" and x.get("primitive") == "fit"])

    assert len(fit_cmds(out)) == 10
    np.testing.assert_allclose(fit_cmds(rep), fit_cmds(out), atol=1e-12)


def test_cli_run_errors(tmp_path, capsys):
    assert cli.main(["robot", "run", "--backend", "sim", "--run", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["robot", "run", "--backend", "sim"]) == 2
    assert "--run DIR is required" in capsys.readouterr().err
    assert cli.main(["robot", "run", "--backend", "rosbridge", "--untrained"]) == 2
    assert "refused on a real arm" in capsys.readouterr().err
    assert cli.main(["robot", "run", "--backend", "replay", "--untrained"]) == 2
    assert "--replay" in capsys.readouterr().err
    assert cli.main(["robot", "learn", "--primitive", "fit", "--backend", "replay", "--out", str(tmp_path)]) == 2
    assert "not replay" in capsys.readouterr().err
    for argv in (["robot", "run", "--backend", "sim", "--untrained", "--horizon", "screw=3"],
                 ["robot", "run", "--backend", "sim", "--untrained", "--retries", "-1"],
                 ["robot", "learn", "--primitive", "fit", "--backend", "sim", "--out", "x", "--trials", "-1"],["robot", "run", "--backend", "sim", "--rate", "0"],
                 ["robot", "run", "--backend", "ros"],
                 ["robot", "learn", "--primitive", "screw", "--backend", "sim", "--out", "x"],
                 ["robot", "learn", "--primitive", "fit", "--backend", "sim", "--out", "x", "--random-trials", "0"],
                 ["robot", "run", "--backend", "sim", "--workspace", "1,2,3"],
                 ["robot", "run", "--backend", "sim", "--v-max", "nan,0.03"],
                 ["robot", "run", "--backend", "sim", "--a-max", "0.3,inf"],
                 ["robot", "run", "--backend", "sim", "--stale-periods", "inf"]):
        with pytest.raises(SystemExit) as exc:
            cli.main(argv)
        assert exc.value.code == 2, argv
    capsys.readouterr()
    # values that parse but make no safe config: a clear message and exit code 2, no traceback
    for flags, message in ((["--workspace", "0.06,-0.06,-0.03,0.1,-0.8,0.8"], "workspace box"),
                           (["--v-max=0,0.03"], "v_max"), (["--rate", "1e-6"], "control period")):
        assert cli.main(["robot", "run", "--backend", "sim", "--untrained", *flags]) == 2, flags
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err


def test_a_replay_refuses_to_write_into_its_own_source(tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    (src / "robot_log.jsonl").write_text("{}\n")
    before = (src / "robot_log.jsonl").read_bytes()
    for replay in (src, src / "robot_log.jsonl"):
        rc = cli.main(["robot", "run", "--backend", "replay", "--replay", str(replay), "--untrained",
                       "--out", str(src)])
        assert rc == 2
        assert "being replayed" in capsys.readouterr().err
    assert (src / "robot_log.jsonl").read_bytes() == before and sorted(os.listdir(src)) == ["robot_log.jsonl"]


def _trial_bytes(d):
    return {p.name: p.read_bytes() for p in sorted(d.glob("trial_*.npz"))}


def test_learning_on_the_robot_is_resumable(tmp_path, capsys):
    out = tmp_path / "learn"
    base = ["robot", "learn", "--primitive", "fit", "--backend", "sim", "--out", str(out), "--random-trials", "1",
            "--n-basis", "3", "--gp-steps", "5", "--opt-steps", "3", "--opt-restarts", "1", "--horizon", "5"]
    assert cli.main(base + ["--trials", "1"]) == 0, capsys.readouterr().err
    d = out / "fit"
    first = _trial_bytes(d)
    assert sorted(first) == ["trial_000.npz", "trial_001.npz"] and (d / "policy_001.npz").is_file()
    with np.load(d / "trial_001.npz") as z:
        assert str(z["kind"]) == "policy" and z["obs"].shape[1] == 6 and z["actions"].shape[1] == 2
        assert z["obs"].shape[0] == z["actions"].shape[0] + 1 and np.isfinite(z["predicted_return"])
        assert np.abs(z["actions"]).max() <= 0.03 + 1e-12  # the data are the clamped commands
    # resume: one more learning trial; the saved trials are not touched
    assert cli.main(base + ["--trials", "2"]) == 0, capsys.readouterr().err
    again = _trial_bytes(d)
    assert sorted(again) == ["trial_000.npz", "trial_001.npz", "trial_002.npz"]
    assert all(again[k] == v for k, v in first.items())
    meta = json.loads((d / "learn.json").read_text())
    assert [t["kind"] for t in meta["trials"]] == ["random", "policy", "policy"]
    # nothing left to do
    assert cli.main(base + ["--trials", "2"]) == 0
    assert _trial_bytes(d) == again
    # a different session config in the same folder is refused
    capsys.readouterr()
    assert cli.main([a if a != "3" else "4" for a in base] + ["--trials", "2"]) == 2
    assert "different config" in capsys.readouterr().err
    # align needs a fit policy first: present in this --out
    assert cli.main(["robot", "learn", "--primitive", "align", "--backend", "sim",
                     "--out", str(tmp_path / "empty")]) == 2
    assert "learn fit first" in capsys.readouterr().err


@pytest.mark.slow
def test_sim_runs_the_graph_with_policies_restored_from_a_training_run(tmp_path):
    """A tiny real training run (softpeg_jax.sweep) -> restore_policy -> the robot runner."""
    from softpeg_jax.sweep import SweepConfig, sweep_training, run_sweep

    cfg = SweepConfig(primitives=("fit", "align", "insertion"), variants=("low_pos",), n_seeds=1, eval_runs=1,
        train=sweep_training(n_random_trials=1, n_learning_trials=1, n_basis=3, gp_restarts=1, gp_steps=5, opt_restarts=1, opt_steps=3))
    run_dir = tmp_path / "train"
    run_sweep(cfg, str(run_dir), progress=lambda s: None)
    out = tmp_path / "robot"
    rc = cli.main(["robot", "run", "--backend", "sim", "--run", str(run_dir), "--position-only",
                   "--continue-on-failure", "--retries", "0", "--out", str(out)])
    assert rc in (0, 1)
    summary = json.loads((out / "summary.json").read_text())
    assert [p["name"] for p in summary["primitives"]][:3] == ["approach", "contact", "fit"]
    pol = [x for x in read_log(out / "robot_log.jsonl") if x.get("event") == "policies"][0]
    assert pol["sources"]["insertion"].endswith("insertion/low_pos/session0")
    # without a flag the run's only low-dimensional variant (low_pos) is deployed, at its rate;
    # asking for a variant the run did not train is a clear error
    assert cli.main(["robot", "run", "--backend", "sim", "--run", str(run_dir), "--no-position-only",
                     "--out", str(tmp_path / "x")]) == 2


def test_the_folder_readers_default_horizons_are_the_primitives():
    from softpeg_jax.envs.primitives import PRIMITIVES
    from softpeg_jax.robot.runinfo import DEFAULT_HORIZONS

    assert DEFAULT_HORIZONS == {p: PRIMITIVES[p].horizon for p in skills.LEARNED}
