"""Vectorised PILCO training, the sweep driver, orbax resume and the restore API.

Small sizes: 2 seeds x 2 variants, 1 random + 2 learning trials, tiny budgets.
All sweeps here share one SweepConfig so the jitted programs compile once.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softpeg_jax import cli
from softpeg_jax.checkpoint import CheckpointError, RunFolder
from softpeg_jax.deploy import restore_policy
from softpeg_jax.envs import default_params
from softpeg_jax.trainer.train import TrainConfig, init_groups, learn_groups, make_train, variant_dims
from softpeg_jax.pipeline import stage_names
from softpeg_jax.policy import policy_action
from softpeg_jax.sweep import SweepConfig, primitive_programs, report_interrupted, run_sweep, sweep_training
from softpeg_jax.sweep.state import check_resumable

TINY = SweepConfig(primitives=("fit",), variants=("low", "full"), n_seeds=2, eval_runs=2,
    train=sweep_training(n_random_trials=1, n_learning_trials=2, n_basis=3, gp_restarts=1, gp_steps=8, opt_restarts=1, opt_steps=4))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("runs") / "full")
    results = run_sweep(TINY, out, progress=lambda s: None)
    return out, results


def test_variant_dims_follow_the_paper():
    assert variant_dims("fit", "low").state_idx == (0, 3)
    assert variant_dims("fit", "low").action_idx == (0,)
    assert variant_dims("align", "low").state_idx == (2, 5)
    assert variant_dims("insertion", "low").action_idx == (0, 1)
    assert variant_dims("fit", "full").state_idx == (0, 1, 2, 3, 4, 5)
    assert variant_dims("fit", "low_pos").state_idx == (0,)
    assert variant_dims("align", "full_pos").state_idx == (0, 1, 2)
    with pytest.raises(ValueError, match="variant"):
        variant_dims("fit", "medium")
    with pytest.raises(ValueError, match="primitive"):
        TrainConfig(primitive="wiggle")
    with pytest.raises(ValueError, match="n_basis"):
        TrainConfig(n_basis=True)
    with pytest.raises(ValueError, match="horizon"):
        TrainConfig(horizon=True)


def test_one_jitted_call_trains_seeds_by_variants_and_matches_unbatched():
    """2 seeds x 2 variants in one jitted call per trial; each batched session equals its
    unbatched run of the whole-session ``train`` (one program).

    The batched calls are the sweep's programs for TINY (``primitive_programs`` is cached),
    so they compile once for this test and ``uninterrupted``'s sweep together.
    """
    progs = primitive_programs(TINY, "fit")
    params = default_params()
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    prev = {v: () for v in TINY.variants}
    out = progs.init({v: keys for v in TINY.variants}, params, prev)
    sessions = {v: o[0] for v, o in out.items()}
    trials = {v: [o[1]] for v, o in out.items()}
    # the background compiler's and resume's cheap session shapes are init's
    shapes = progs.session_shapes({v: keys for v in TINY.variants})
    for v in TINY.variants:
        assert jax.tree_util.tree_structure(shapes[v]) == jax.tree_util.tree_structure(sessions[v])
        assert [(a.shape, a.dtype) for a in jax.tree_util.tree_leaves(shapes[v])] == [
            (a.shape, a.dtype) for a in jax.tree_util.tree_leaves(sessions[v])]
    # the acting stage is lowered first for plans of these shapes: those the planning stages return
    plan_shapes = progs.plan_shapes(sessions)
    for v in TINY.variants:
        st = progs.learn.stages
        plan = st[f"policy:{v}"](sessions[v], st[f"gp:{v}"](sessions[v]))
        assert jax.tree_util.tree_structure(plan_shapes[v]) == jax.tree_util.tree_structure(plan)
        assert [(a.shape, a.dtype) for a in jax.tree_util.tree_leaves(plan_shapes[v])] == [
            (a.shape, a.dtype) for a in jax.tree_util.tree_leaves(plan)]
    for _ in range(TINY.n_learning_trials):
        out = progs.learn(sessions, params, prev)
        sessions = {v: o[0] for v, o in out.items()}
        for v, o in out.items():
            trials[v].append(jax.tree_util.tree_map(lambda a: a[:, None], o[1]))
    n_trials = TINY.n_random_trials + TINY.n_learning_trials
    for v in TINY.variants:
        session = sessions[v]
        metrics = jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=1), *trials[v])
        assert metrics.error.shape == (2, n_trials)
        assert np.all(np.isfinite(np.asarray(metrics.error)))
        assert not np.any(np.asarray(metrics.nan))
        T = progs.trainers[v].config.T
        assert np.asarray(session.mask).sum(axis=1).tolist() == [n_trials * T] * 2
        assert np.asarray(metrics.learned).tolist() == [[False, True, True]] * 2
        assert np.all(np.isfinite(np.asarray(metrics.predicted_return)[:, 1:]))
        trials[v] = metrics
    # the low variant's session with index 1, unbatched, same key, the whole session in one program
    single = jax.jit(progs.trainers["low"].train)(keys[1], params)
    assert single[1].error.shape == (n_trials,)
    assert np.asarray(single[1].learned).tolist() == [False, True, True]
    np.testing.assert_allclose(np.asarray(single[1].error), np.asarray(trials["low"].error[1]),
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(single[0].inputs), np.asarray(sessions["low"].inputs[1]),
                               rtol=1e-9, atol=1e-12)


def test_random_trials_run_through_the_learn_pipelines_act_stage():
    """``init`` runs each random trial through the act stage (random plans), so the
    MJX step is compiled once per primitive; trials stack along axis 1."""
    progs = primitive_programs(TINY, "fit")
    params = default_params()
    keys = {v: jax.random.split(jax.random.PRNGKey(3), 2) for v in TINY.variants}
    prev = {v: () for v in TINY.variants}
    calls = []

    def act(*args):
        calls.append(1)
        return progs.learn.stages["act"](*args)

    two = copy.copy(progs)  # the same (compiled) programs, two random trials
    two.n_random_trials = 2
    out = two.init(keys, params, prev, act=act)
    assert len(calls) == 2
    one = progs.init(keys, params, prev)
    for v in TINY.variants:
        session, m = out[v]
        T = progs.trainers[v].config.T
        assert m.error.shape == (2, 2) and not np.any(np.asarray(m.learned))
        assert np.all(np.isnan(np.asarray(m.predicted_return))) and not np.any(np.asarray(m.nan))
        assert np.asarray(session.trial).tolist() == [2, 2]
        assert np.asarray(session.mask).sum(axis=1).tolist() == [2 * T] * 2
        # trial 1 is the one-trial init's, then a second random episode from the next key
        np.testing.assert_array_equal(np.asarray(m.error[:, 0]), np.asarray(one[v][1].error[:, 0]))
        assert not np.allclose(np.asarray(m.final_obs[:, 0]), np.asarray(m.final_obs[:, 1]))
        # the initial policy is set after the random trials (state scale from their data)
        assert np.all(np.asarray(session.policy.state_scale) != 1.0)


def test_a_row_bucket_plans_the_trial_of_the_whole_capacity():
    """``gp:v@r`` fits on the buffer's first r rows: with r >= the rows filled, the GP
    (hyperparameters, moments) and the policy optimisation against it are those of
    the full-capacity stages, to rounding; a ``rows`` beyond the capacity is refused."""
    from softpeg_jax.gp import gp_moments
    from softpeg_jax.sweep import row_buckets

    progs = primitive_programs(TINY, "fit")
    assert progs.learn.buckets == () and row_buckets(45, 2) == (32,) and row_buckets(330, 4) == (96, 192, 256)
    params = default_params()
    keys = {v: jax.random.split(jax.random.PRNGKey(5), 2) for v in TINY.variants}
    out = progs.init(keys, params, {v: () for v in TINY.variants})
    for v in TINY.variants:
        t, session = progs.trainers[v], out[v][0]
        T = t.config.T
        assert np.asarray(session.mask).sum(axis=1).tolist() == [T, T]  # 15 of 45 rows filled
        full = jax.vmap(t.stages.fit_dynamics)(session)
        part = jax.vmap(lambda s: t.stages.fit_dynamics(s, rows=32))(session)
        assert part.X.shape[1] == 32 and full.X.shape[1] == 45
        for name in ("lengthscales", "signal_var", "noise_var"):
            np.testing.assert_allclose(getattr(part, name), getattr(full, name), rtol=1e-9, err_msg=name)
        m, s = jnp.full(full.X.shape[-1], 0.1), 0.05 * jnp.eye(full.X.shape[-1])
        for a, b in zip(jax.vmap(gp_moments, (0, None, None))(part, m, s),
                        jax.vmap(gp_moments, (0, None, None))(full, m, s)):
            np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-12)
        plan_part = progs.learn.stages[f"policy:{v}"](session, part)
        plan_full = progs.learn.stages[f"policy:{v}"](session, full)
        np.testing.assert_allclose(plan_part.predicted, plan_full.predicted, rtol=1e-7)
        with pytest.raises(ValueError, match="rows must be an int in"):
            t.stages.fit_dynamics(jax.tree_util.tree_map(lambda a: a[0], session), rows=46)


def test_groups_of_one_program_must_share_env_and_trial_shape():
    low = primitive_programs(TINY, "fit").trainers["low"]
    longer = make_train(dataclasses.replace(low.config, n_random_trials=2), low.env)
    other_env = make_train(low.config)
    key = jax.random.PRNGKey(0)[None]
    with pytest.raises(ValueError, match="n_random_trials"):
        init_groups([low, longer], [key, key], default_params(), [(), ()])
    with pytest.raises(ValueError, match="PegEnv"):
        learn_groups([low, other_env], [None, None], default_params(), [(), ()])
    with pytest.raises(ValueError, match="keys has 1 entries for 2 trainers"):  # not silently dropped by zip
        init_groups([low, low], [key], default_params(), [(), ()])
    with pytest.raises(ValueError, match="prevs has 1 entries"):
        learn_groups([low, low], [None, None], default_params(), [()])
    # a sequential align needs fit's learned policy (was an IndexError deep in the episode)
    seq_align = make_train(TrainConfig(primitive="align", start="sequential", n_random_trials=1,
                                       n_learning_trials=1), low.env)
    with pytest.raises(ValueError, match=r"prev must hold their 1 learned policies, got 0"):
        seq_align.init(jax.random.PRNGKey(0), default_params())
    # the programs do not depend on the seed or the evaluation budget: one compilation serves them
    assert primitive_programs(dataclasses.replace(TINY, seeds=(5,), eval_runs=3, checkpoint_every=0), "fit") \
        is primitive_programs(TINY, "fit")


def test_sweep_writes_the_run_folder(uninterrupted):
    out, results = uninterrupted
    for name in ("config.json", "results.json", "table.md", "fig4.png"):
        assert os.path.isfile(os.path.join(out, name)), name
    with open(os.path.join(out, "results.json")) as f:
        doc = json.load(f)
    for v in ("low", "full"):
        err = doc["results"]["fit"][v]["error"]
        succ = doc["results"]["fit"][v]["success"]
        assert len(err) == 2 and all(len(row) == 2 for row in err)
        assert all(isinstance(x, float) for row in err for x in row)
        assert all(isinstance(x, bool) for row in succ for x in row)
        assert 0.0 <= doc["evaluation"]["fit"][v]["success_rate"] <= 1.0
    table = open(os.path.join(out, "table.md")).read()
    assert "| fit | low |" in table and "Mann" in table
    timing = doc["timing"]
    for key in ("fit/init_s", "fit/learn_s", "fit/checkpoint_s", "evaluation_s"):
        assert timing[key] > 0, key
    assert timing["fit/checkpoint_s"] < timing["fit/learn_s"]


def test_resume_after_interrupt_equals_uninterrupted(uninterrupted, tmp_path):
    out_full, results = uninterrupted
    out = str(tmp_path / "interrupted")
    calls, lines = [], []

    def stop_after_first(primitive, trial, metrics):
        calls.append((primitive, trial, sorted(metrics), metrics["low"]["error"].shape))
        return trial == 1

    assert run_sweep(TINY, out, progress=lines.append, on_trial=stop_after_first) == {}
    assert calls == [("fit", 1, ["full", "low"], (TINY.n_sessions,))]
    assert lines[-1] == "[fit] stopped after trial 1/2 (checkpoint at trial 2)"
    run = RunFolder(out)
    assert run.latest_step() == 2  # the stopping trial's checkpoint
    run.close()
    assert not os.path.exists(os.path.join(out, "results.json"))
    with pytest.raises(ValueError, match="not finished any primitive"):
        report_interrupted(out, progress=lambda s: None)
    # resumed with the learn stages compiled in the background (the restored sessions' shapes)
    resumed = run_sweep(TINY, out, resume=True, progress=lambda s: None, precompile=1)
    assert resumed["timing"]["background/fit/learn_compile_s"] > 0
    for v in ("low", "full"):
        a = np.asarray(resumed["results"]["fit"][v]["error"])
        b = np.asarray(results["results"]["fit"][v]["error"])
        np.testing.assert_array_equal(a, b)
        assert resumed["evaluation"]["fit"][v] == results["evaluation"]["fit"][v]


def test_a_trials_checkpoint_is_written_while_the_next_trial_runs(uninterrupted, tmp_path, monkeypatch):
    """Trial k's checkpoint is saved after trial k + 1 is dispatched (the host's save
    overlaps the device), and an interrupt after the last trial still writes its
    checkpoint, with the metrics of the uninterrupted run, before the primitive's."""
    from softpeg_jax.pipeline import LearnPipeline

    out_full, results = uninterrupted
    out = str(tmp_path / "overlap")
    seen, at_dispatch = {}, []
    dispatch = LearnPipeline.__call__

    def recording(self, *args, **kw):
        at_dispatch.append(RunFolder(out).latest_step())
        return dispatch(self, *args, **kw)

    monkeypatch.setattr(LearnPipeline, "__call__", recording)

    def progress(line):
        if "] trial " in line:
            k = int(line.split("] trial ")[1].split("/")[0])
            seen[k] = RunFolder(out).latest_step()
            if k == TINY.n_learning_trials:
                raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(TINY, out, progress=progress)
    # steps = primitive * 10_000 + trials done: at trial 1's line nothing learned was saved
    # yet; trial 1's checkpoint (step 2) was written while trial 2 ran; trial 2's on the way out
    assert seen == {1: None, 2: 2}
    assert at_dispatch[-2:] == [None, None]  # the learning trials' dispatches: nothing learned saved yet
    run = RunFolder(out)
    assert run.latest_step() == 3
    state = run.restore_latest()
    run.close()
    assert int(state["progress"]["trial"]) == 3 and state["timing"]["fit/checkpoint_s"] > 0
    for v in ("low", "full"):
        err = np.asarray(state["metrics"]["fit"][v]["error"])  # (sessions, random + learning trials)
        np.testing.assert_array_equal(err[:, TINY.n_random_trials:],
                                      np.asarray(results["results"]["fit"][v]["error"]))


def test_report_of_finished_primitives_equals_the_run(uninterrupted, tmp_path):
    out_full, results = uninterrupted
    out = str(tmp_path / "report")
    shutil.copytree(out_full, out)
    os.remove(os.path.join(out, "results.json"))
    rep = report_interrupted(out, progress=lambda s: None, device="test-device")
    assert "partial" not in rep  # every planned primitive had finished
    assert rep["device"] == "test-device"
    assert rep["trained_on"] == {"fit": jax.devices()[0].device_kind}
    for v in ("low", "full"):
        assert rep["results"]["fit"][v]["error"] == results["results"]["fit"][v]["error"]
        assert rep["evaluation"]["fit"][v] == results["evaluation"]["fit"][v]
    assert "Interrupted run" not in open(os.path.join(out, "table.md")).read()
    assert report_interrupted(out, progress=lambda s: None)["device"] == jax.devices()[0].device_kind
    # the CLI prints a full (not partial) report too: it once failed on the missing "partial" key
    assert cli.main(["sweep", "--out", out, "--report"]) == 0
    with pytest.raises(CheckpointError, match="does not exist"):
        report_interrupted(str(tmp_path / "nowhere"))


def test_restore_gives_the_same_actions(uninterrupted):
    out, _ = uninterrupted
    state = RunFolder(out).restore_latest()
    for v in ("low", "full"):
        restored = restore_policy(out, "fit", v, session=1)
        cfg = TINY.train_config("fit", v)
        raw = state["policies"]["fit"][v]
        obs = jnp.asarray([-0.004, 0.001, 0.1, 0.01, 0.0, -0.2])
        pol = restored.params
        x = (cfg.dims.select_state(obs) - pol.state_shift) / pol.state_scale
        u_sel = policy_action(cfg.policy_spec, pol.params, x)
        action = restored.policy(obs)
        assert action.shape == (2,)
        np.testing.assert_allclose(np.asarray(action)[list(cfg.dims.action_idx)], np.asarray(u_sel))
        # the restored parameters are the stored ones of the session with index 1, leaf by leaf
        for field in pol.params._fields:
            np.testing.assert_array_equal(np.asarray(getattr(pol.params, field)),
                                          np.asarray(raw["params"][field])[1])
        np.testing.assert_array_equal(np.asarray(pol.state_scale), np.asarray(raw["state_scale"])[1])
    with pytest.raises(CheckpointError, match="session"):
        restore_policy(out, "fit", "low", session=5)
    with pytest.raises(CheckpointError, match="align"):
        restore_policy(out, "align", "low")


def test_unwritable_or_mismatched_run_folders_fail_before_any_work(uninterrupted, tmp_path, monkeypatch, capsys):
    """A read-only folder failed only when the first checkpoint or the results were
    written (after a whole trial or the evaluation), with a traceback; a config.json
    whose primitives do not match the checkpoint crashed --report with a KeyError."""
    from softpeg_jax import checkpoint as ckpt

    out_full, _ = uninterrupted
    out = str(tmp_path / "ro")
    shutil.copytree(out_full, out)
    os.remove(os.path.join(out, "results.json"))
    before = {f: open(os.path.join(out, f), "rb").read() for f in ("config.json", "table.md")}

    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied")

    with monkeypatch.context() as m:
        m.setattr(ckpt.tempfile, "mkstemp", refuse)
        with pytest.raises(CheckpointError, match="not writable"):
            run_sweep(TINY, out, resume=True, progress=lambda s: None)
        with pytest.raises(CheckpointError, match="not writable"):
            report_interrupted(out, progress=lambda s: None)
        assert cli.main(["sweep", "--out", out, "--report"]) == 2
        assert "not writable" in capsys.readouterr().err
    assert {f: open(os.path.join(out, f), "rb").read() for f in before} == before
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(CheckpointError, match="cannot create the run folder"):
        run_sweep(TINY, str(blocker / "run"), progress=lambda s: None)
    with pytest.raises(CheckpointError, match="exists and is not a folder"):
        report_interrupted(str(blocker))
    stored = json.load(open(os.path.join(out, "config.json")))
    stored["primitives"] = ["align"]
    with open(os.path.join(out, "config.json"), "w") as fh:
        json.dump(stored, fh)
    with pytest.raises(CheckpointError, match="holds no results of align"):
        report_interrupted(out, progress=lambda s: None)
    # the outputs get the permissions open() would give them, not mkstemp's 0600 (umask 022: 0644),
    # and a file that is replaced keeps its own
    from softpeg_jax import fileio

    monkeypatch.setattr(fileio, "_UMASK", 0o022)
    fresh = tmp_path / "fresh.json"
    fileio.atomic_write_json(fresh, {"a": 1})
    assert os.stat(fresh).st_mode & 0o777 == 0o644
    os.chmod(fresh, 0o640)
    fileio.atomic_write_json(fresh, {"a": 2})
    assert os.stat(fresh).st_mode & 0o777 == 0o640 and json.load(open(fresh)) == {"a": 2}


def test_an_interrupted_cli_sweep_says_how_to_resume(monkeypatch, tmp_path, capsys):
    import softpeg_jax.sweep as sweep_module

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep_module, "run_sweep", interrupted)
    out = str(tmp_path / "run")
    assert cli.main(["sweep", "--preset", "quick", "--out", out]) == 130
    assert f"softpeg sweep --out {out} --resume" in capsys.readouterr().err


def test_resume_rejects_a_mismatched_config(uninterrupted, tmp_path):
    out_full, _ = uninterrupted
    out = str(tmp_path / "copy")
    shutil.copytree(out_full, out)
    with pytest.raises(CheckpointError, match="n_seeds"):
        run_sweep(dataclasses.replace(TINY, n_seeds=3), out, resume=True, progress=lambda s: None)
    # a run folder of an older version, without row_buckets: its default (1) is what it ran
    stored = json.load(open(os.path.join(out, "config.json")))
    del stored["row_buckets"]
    with open(os.path.join(out, "config.json"), "w") as fh:
        json.dump(stored, fh)
    with pytest.raises(CheckpointError, match="row_buckets: stored 1 vs requested 2"):
        run_sweep(dataclasses.replace(TINY, row_buckets=2), out, resume=True, progress=lambda s: None)
    check_resumable(RunFolder(out), TINY)  # no error
    with pytest.raises(CheckpointError, match="not empty"):
        run_sweep(TINY, out, progress=lambda s: None)


def test_corrupt_checkpoint_gives_a_clear_error(uninterrupted, tmp_path, capfd):
    out_full, _ = uninterrupted
    out = str(tmp_path / "corrupt")
    shutil.copytree(out_full, out)
    ckdir = os.path.join(out, "checkpoints")
    latest = max(int(d) for d in os.listdir(ckdir) if d.isdigit())
    # the digests cover exactly the kept steps, every file of each
    with open(os.path.join(out, "checkpoint_digests.json")) as fh:
        digests = json.load(fh)
    assert sorted(digests) == sorted(d for d in os.listdir(ckdir) if d.isdigit())
    assert len(digests[str(latest)]) == sum(len(f) for _, _, f in os.walk(os.path.join(ckdir, str(latest))))
    # one data file truncated: named before orbax reads it, and no orbax noise on stderr
    data = sorted(k for k in digests[str(latest)] if k.startswith("state/") and "/d/" in k)[0]
    with open(os.path.join(ckdir, str(latest), data), "r+b") as fh:
        fh.truncate(max(os.path.getsize(fh.name) // 2, 1) - 1)
    capfd.readouterr()
    with pytest.raises(CheckpointError, match=f"corrupt: its file {data} differs"):
        restore_policy(out, "fit", "low")
    assert "Event loop is closed" not in capfd.readouterr().err
    # damage every data file of the latest step
    for root, _, files in os.walk(os.path.join(ckdir, str(latest), "state")):
        for name in files:
            with open(os.path.join(root, name), "wb") as f:
                f.write(b"garbage")
    with pytest.raises(CheckpointError, match="corrupt|malformed|unreadable"):
        RunFolder(out).restore_latest()
    os.remove(os.path.join(out, "config.json"))
    with pytest.raises(CheckpointError, match="config.json"):
        restore_policy(out, "fit", "low")


def test_a_damaged_latest_checkpoint(uninterrupted, tmp_path):
    """restore_policy refuses by default and, with ``fallback=True``, uses the newest
    older step that reads (with a warning); a resume refuses, naming the older steps
    (its later saves would sit below the damaged one); and none touches a file."""
    out_full, _ = uninterrupted
    out = str(tmp_path / "damaged")
    shutil.copytree(out_full, out)
    ckdir = os.path.join(out, "checkpoints")
    good = max(int(d) for d in os.listdir(ckdir) if d.isdigit())
    os.makedirs(os.path.join(ckdir, str(good + 10_000)))  # a step folder with nothing in it
    before = sorted(os.listdir(ckdir))
    with pytest.raises(CheckpointError, match=f"older checkpoints \\[{good}"):
        restore_policy(out, "fit", "low")
    with pytest.warns(UserWarning, match=f"restored the older checkpoint {good}"):
        restored = restore_policy(out, "fit", "low", session=np.int64(1), fallback=True)
    assert restored.session == 1 and isinstance(restored.session, int)
    with pytest.raises(CheckpointError, match=f"older checkpoints \\[{good}"):
        run_sweep(TINY, out, resume=True, progress=lambda s: None)
    assert sorted(os.listdir(ckdir)) == before
    with pytest.raises(CheckpointError, match="session True"):
        restore_policy(out_full, "fit", "low", session=True)
    with open(os.path.join(out, "config.json"), "w") as fh:
        json.dump([1, 2], fh)
    with pytest.raises(CheckpointError, match="JSON object"):
        restore_policy(out, "fit", "low")
    with open(os.path.join(out, "config.json"), "w") as fh:
        json.dump({"n_seeds": 0}, fh)
    with pytest.raises(CheckpointError, match="not a valid sweep config"):
        restore_policy(out, "fit", "low")


def test_a_finished_run_is_resumed_and_reported_without_damage(uninterrupted, tmp_path, capsys):
    """--resume of a run whose every primitive had finished (interrupted in the
    evaluation) under the default scale-out layout (with its layout record);
    --report of a finished run is refused and leaves its files."""
    from softpeg_jax import distributed as dist

    out_full, results = uninterrupted
    out = str(tmp_path / "done")
    shutil.copytree(out_full, out)
    os.remove(os.path.join(out, "results.json"))
    resumed = run_sweep(TINY, out, resume=True, progress=lambda s: None, parallel=dist.Parallel(session_chunk="auto"))
    # the chunk the evaluation used ("auto" resolves to none), not the raw setting
    assert resumed["parallel"]["session_chunk"] is None and resumed["parallel"]["n_devices"] == 1
    assert json.dumps(resumed["evaluation"], sort_keys=True) == json.dumps(results["evaluation"], sort_keys=True)
    written = open(os.path.join(out, "results.json"), "rb").read()
    with pytest.raises(ValueError, match="is complete"):
        report_interrupted(out, progress=lambda s: None)
    assert cli.main(["sweep", "--out", out, "--report"]) == 2
    assert "is complete" in capsys.readouterr().err
    assert open(os.path.join(out, "results.json"), "rb").read() == written


def test_precompiled_sweep_gives_the_same_results(uninterrupted, tmp_path):
    """``precompile=2`` compiles the learn pipeline's stages and the evaluation programs
    ahead of time, two at once in background threads; the loop runs those executables,
    with the same results, and records how long it waited for each."""
    out, results = uninterrupted
    lines = []
    pre = run_sweep(TINY, str(tmp_path / "pre"), progress=lines.append, precompile=2)
    for kind in ("learn", "evaluate"):
        assert pre["timing"][f"background/fit/{kind}_compile_s"] > 0
        assert pre["timing"][f"background/fit/{kind}_wait_s"] >= 0
    running = lambda kind: lines.index(f"[fit] {kind}: running the background-compiled program")  # noqa: E731
    random_done = next(i for i, line in enumerate(lines) if "random trials done" in line)
    # the random trials ran the background act stage, waiting for it alone; the
    # planning stages were taken up at the first learning trial
    assert running("learn.act") < random_done < min(running(f"learn.{n}") for n in stage_names(TINY.variants)
                                                    if n != "act")
    running("evaluate")
    # the learn program's stages compile one by one (lowered in stage order)
    for kind in ["evaluate"] + [f"learn.{name}" for name in stage_names(TINY.variants)]:
        assert any(f"[fit] {kind} program compiled in the background" in line for line in lines), lines
        assert pre["timing"][f"background/fit/{kind}_compile_s"] > 0
    assert not any("refused" in line or "failed" in line for line in lines), lines
    with pytest.raises(ValueError, match="compile workers"):
        run_sweep(TINY, str(tmp_path / "bad"), precompile=-1)
    assert not (tmp_path / "bad").exists()  # refused before the run folder is made
    for key in ("results", "evaluation"):  # (json: NaN equals NaN)
        assert json.dumps(pre[key], sort_keys=True) == json.dumps(results[key], sort_keys=True)


@pytest.mark.slow  # a second set of compilations (about 90 s here); the parts are tested quickly below
def test_precompiled_sweep_with_row_buckets_gives_the_same_trials(uninterrupted, tmp_path):
    """Row buckets (TINY: capacity 45, bucket 32 holds both learning trials' data) with
    ``precompile``: the random trials run as soon as act is compiled, the trials run
    the bucket's stages, the full-capacity ones compile after them, and the errors
    are those of the full-capacity sweep to rounding."""
    _, results = uninterrupted
    cfg = dataclasses.replace(TINY, variants=("low",), row_buckets=2)
    lines = []
    out = run_sweep(cfg, str(tmp_path / "rb"), progress=lines.append, precompile=2)
    assert not any("refused" in line or "failed" in line for line in lines), lines
    at = lambda text: next(i for i, line in enumerate(lines) if text in line)  # noqa: E731
    assert at("learn.act: running") < at("random trials done") < at("learn.gp:low@32: running")
    assert at("learn.policy:low@32 program compiled") < at("learn.policy:low program compiled")
    assert not any("learn.gp:low: running" in line for line in lines)  # no trial needed the full capacity
    np.testing.assert_allclose(np.asarray(out["results"]["fit"]["low"]["error"], float),
                               np.asarray(results["results"]["fit"]["low"]["error"], float), rtol=1e-6)


def test_resume_after_the_last_primitive_precompiles_the_evaluation(uninterrupted, tmp_path):
    """Interrupted during the evaluation, a resumed ``precompile`` run trains nothing and
    compiles the evaluation programs in the background; same evaluation."""
    out_full, results = uninterrupted

    def progress(line):
        if line.startswith("[eval"):
            raise KeyboardInterrupt

    out = str(tmp_path / "eval")
    with pytest.raises(KeyboardInterrupt):
        run_sweep(TINY, out, progress=progress)
    lines = []
    resumed = run_sweep(TINY, out, resume=True, progress=lines.append, precompile=1)
    assert "[fit] evaluate: running the background-compiled program" in lines, lines
    assert not any("trial" in line for line in lines), lines
    assert json.dumps(resumed["evaluation"], sort_keys=True) == json.dumps(results["evaluation"], sort_keys=True)


def test_interrupted_precompiled_sweep_stops_its_background_threads(uninterrupted, tmp_path):
    """An interrupt (here from the progress callback, right after the random trials)
    propagates; the background lowering stops at its next step without logging a
    failure of its own, and its threads end."""
    import threading

    lines = []

    def progress(line):
        lines.append(line)
        if "random trials done" in line:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(TINY, str(tmp_path / "stopped"), progress=progress, precompile=2)
    for t in threading.enumerate():
        if t.name.startswith(("softpeg-lower", "softpeg-compile")):
            t.join(timeout=120)
            assert not t.is_alive(), t.name
    assert not any("failed" in line for line in lines), lines


@pytest.mark.parametrize(
    "argv, message",
    [
        (["sweep", "--preset", "huge", "--out", "x"], "invalid choice"),
        (["sweep", "--preset", "quick"], "--out"),
        (["sweep", "--out", "x", "--seeds", "0"], "positive integer"),
        (["sweep", "--out", "x", "--compile-workers", "0"], "positive integer"),
        (["sweep", "--out", "x", "--row-buckets", "0"], "positive integer"),
        (["sweep", "--out", "x", "--primitives", "fit,wiggle"], "subset"),
        (["sweep", "--out", "x", "--variants", "low,medium"], "subset"),
        (["bogus"], "invalid choice"),
        (["sweep", "--out", "x", "--report", "--resume"], "not allowed"),
    ],
)
def test_bad_flags_are_rejected(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_bad_sweep_configs_are_rejected():
    with pytest.raises(ValueError, match="n_seeds"):
        SweepConfig(n_seeds=0)
    with pytest.raises(ValueError, match="primitive"):
        SweepConfig(primitives=("fit", "screw"))
    with pytest.raises(ValueError, match="sequential"):
        SweepConfig(primitives=("align",), protocol="sequential")
    with pytest.raises(ValueError, match="unknown sweep config keys"):
        SweepConfig.from_json({"n_seedz": 3})
    with pytest.raises(ValueError, match="row_buckets"):
        SweepConfig(row_buckets=0)
    with pytest.raises(ValueError, match="duplicate variants"):
        SweepConfig(variants=("low", "low"))
    # a string is not read letter by letter ("unknown primitive 'f'")
    with pytest.raises(ValueError, match="SweepConfig.primitives must be a sequence of names"):
        SweepConfig(primitives="fit")
    with pytest.raises(ValueError, match="SweepConfig.variants must be a sequence of names"):
        SweepConfig(variants="low")
    with pytest.raises(ValueError, match="PolicyOptConfig.learning_rate must be"):
        SweepConfig(train=sweep_training(opt_learning_rate=float("inf")))
    with pytest.raises(ValueError, match="SweepConfig.float64 must be True or False"):
        SweepConfig(float64="no")
    assert SweepConfig(primitives=["fit"]).primitives == ("fit",)


def test_compile_stages_script_rejects_unknown_primitives(capsys):
    from benchmarks import compile_stages

    with pytest.raises(SystemExit) as e:
        compile_stages.main(["--preset", "quick", "--primitives", "fit,wiggle"])
    assert e.value.code == 2
    assert "'wiggle'" in capsys.readouterr().err


def test_checkpoint_benchmark_times_a_save_of_the_presets_state(capsys):
    from benchmarks import benchmark_checkpoint

    assert benchmark_checkpoint.main(["--preset", "quick", "--primitives", "fit", "--reps", "1"]) == 0
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| fit |")]
    assert len(rows) == 1
    size, median = rows[0].split("|")[2:4]
    assert float(size.split()[0]) > 0 and float(median.split()[0]) > 0
    for argv, what in ((["--primitives", "fit,wiggle"], "'fit,wiggle'"), (["--reps", "0"], "--reps")):
        with pytest.raises(SystemExit) as e:
            benchmark_checkpoint.main(argv)
        assert e.value.code == 2 and what in capsys.readouterr().err


def test_count_kernels_counts_the_ops_of_each_scan_body(capsys):
    """benchmarks/count_kernels parses this JAX's optimised HLO: a scan whose body
    has a matrix product gives one while body with at least that dot and no
    free ops (tuples, parameters) counted; bad flags are refused by name."""
    from benchmarks import count_kernels

    def f(x, w):
        return jax.lax.scan(lambda c, _: (jnp.tanh(c @ w), None), x, None, length=3)[0]

    x = jnp.ones((4, 4))
    hlo = jax.jit(f).lower(x, x).compile().as_text()
    (row,) = count_kernels.count_kernels(hlo)
    assert row["kernels"] >= 1 and row["kernels"] == sum(row["ops"].values())
    assert not set(row["ops"]) & count_kernels._FREE
    assert "dot" in row["ops"] or any("fusion" in k for k in row["ops"])
    with pytest.raises(SystemExit) as e:
        count_kernels.main(["--dims", "full,huge"])
    assert e.value.code == 2 and "'huge'" in capsys.readouterr().err


def test_background_learn_stages_fall_back_one_by_one():
    """The loop takes each background learn stage up on its first call: a stage whose
    compilation failed (None) runs its own jit, the others their executables; the
    waits add up in ``learn_wait_s`` and ``learn_compile_s`` is recorded once all are done."""
    import concurrent.futures
    import functools
    import types

    from softpeg_jax.sweep import background as sw

    lines = []
    fake = types.SimpleNamespace(seconds={"fit/learn_wait_s": 0.0}, _progress=lines.append,
                                 _finished_at={("fit", "learn.act"): 5.0})
    fake._guarded = functools.partial(sw.BackgroundCompiler._guarded, fake)
    stage_futures = {n: concurrent.futures.Future() for n in ("act", "gp:low")}
    stage_futures["act"].set_result(lambda x: ("exe", x))
    stage_futures["gp:low"].set_result(None)  # its compilation failed
    lowering = concurrent.futures.Future()
    lowering.set_result(sw.PendingPipeline(fake, "fit", stage_futures, t_start=1.0))
    act = sw.BackgroundCompiler._pending_stage(fake, "fit", lowering, "act", lambda x: ("jit act", x))
    gp = sw.BackgroundCompiler._pending_stage(fake, "fit", lowering, "gp:low", lambda x: ("jit gp", x))
    assert act(1) == ("exe", 1) and gp(2) == ("jit gp", 2) and act(3) == ("exe", 3)
    assert lines == ["[fit] learn.act: running the background-compiled program"]
    assert fake.seconds["fit/learn_wait_s"] >= 0.0
    assert "fit/learn_compile_s" not in fake.seconds  # a stage failed: no pipeline compile time
    ok = {n: concurrent.futures.Future() for n in ("act", "gp:low")}
    for n, f in ok.items():
        f.set_result(lambda x, n=n: (n, x))
    fake._finished_at[("fit", "learn.gp:low")] = 7.5
    pending = sw.PendingPipeline(fake, "fit", ok, t_start=1.0)
    assert pending.stage("act")(0) == ("act", 0) and pending.stage("gp:low")(0) == ("gp:low", 0)
    assert fake.seconds["fit/learn_compile_s"] == 6.5  # the last stage's end minus the start
    # a refused argument (shape check) switches that stage to its jit, with a log line
    def strict(x):
        raise TypeError("bad shapes")

    guarded = sw.BackgroundCompiler._guarded(fake, "fit", "learn.act", strict, lambda x: ("jit", x))
    assert guarded(4) == ("jit", 4) and "refused the arguments" in lines[-1]


def test_a_deferred_compilation_waits_for_the_first_trials_stages():
    """With row buckets the full-capacity stages compile after ``after`` (act and the
    buckets' stages): the worker waits, the caller is not held up, and once closed
    it compiles nothing."""
    import concurrent.futures
    import threading
    import types

    from softpeg_jax.sweep import background as sw

    compiled = []
    lowered = types.SimpleNamespace(compile=lambda: compiled.append(1) or "exe")
    fake = types.SimpleNamespace(_finished_at={}, seconds={}, _progress=lambda s: None, _closed=False)
    first = concurrent.futures.Future()
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        fut = pool.submit(sw.BackgroundCompiler._compile, fake, "fit", "learn.gp:low", lowered, 0.5, False,
                          (first,))
        threading.Event().wait(0.2)
        assert not fut.done() and compiled == []  # waiting for the first stages
        first.set_result("bucket exe")
        assert fut.result(timeout=10) == "exe" and compiled == [1]
        assert fake.seconds["fit/learn.gp:low_compile_s"] >= 0.5
        closed, gate = types.SimpleNamespace(**{**vars(fake), "_closed": True}), concurrent.futures.Future()
        fut = pool.submit(sw.BackgroundCompiler._compile, closed, "fit", "learn.gp:low", lowered, 0.5, False,
                          (gate,))
        gate.set_result(None)
        assert fut.result(timeout=10) is None and compiled == [1]


def test_sequential_start_runs_a_drawn_session_of_the_learned_earlier_primitives(uninterrupted):
    """The model-free baseline's sequential start: from fit's direct start, one
    session's learned fit policy (drawn by the key) for its T steps, as
    restore_policy's controller runs it."""
    from softpeg_jax.baseline.train import sequential_start
    from softpeg_jax.deploy import restore_session_policies
    from softpeg_jax.envs import PegConfig, default_params, make_peg_env

    out, _ = uninterrupted
    tcfg, policies = restore_session_policies(out, "fit", "low")
    assert jax.tree_util.tree_leaves(policies)[0].shape[0] == TINY.n_sessions
    peg, params = make_peg_env(PegConfig()), default_params()
    start = sequential_start(peg, params, "align", out, "low")
    key = jax.random.PRNGKey(3)
    got = jax.jit(start)(key)
    k_reset, k_session = jax.random.split(key)
    s = int(jax.random.randint(k_session, (), 0, TINY.n_sessions))
    restored = restore_policy(out, "fit", "low", session=s)
    want, _, _ = peg.run_primitive(peg.reset_to(k_reset, params, "fit"), params, "fit", restored.policy,
                                   horizon=tcfg.T)
    np.testing.assert_allclose(np.asarray(got.data.qpos), np.asarray(want.data.qpos), atol=1e-12)
    with pytest.raises(ValueError, match="first learned primitive"):
        sequential_start(peg, params, "fit", out, "low")
    with pytest.raises(CheckpointError, match="align"):
        sequential_start(peg, params, "insertion", out, "low")  # the run learned fit only
