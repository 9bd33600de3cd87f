"""Model-free baselines: config and CLI validation, the comparison with PILCO on
documents, and (slow) a short brax PPO and SAC run through the CLI with its
checkpoint restored."""

import json

import numpy as np
import pytest

from softpeg_jax.baseline import BaselineConfig, comparison_rows, comparison_table, mean_curve, pilco_marks
from softpeg_jax.baseline.cli import read_baseline_results
from softpeg_jax.sweep_config import SweepConfig, sweep_training


def test_config_validation_names_the_field():
    for bad, match in [(dict(algo="dqn"), "unknown algo"), (dict(primitive="approach"), "unknown primitive"),
                       (dict(variant="tiny"), "unknown variant"), (dict(steps=0), "steps"),
                       (dict(steps=2.5), "steps"), (dict(num_evals=1), "num_evals"),
                       (dict(control_hz=-5.0), "control_hz"), (dict(discounting=1.5), "discounting"),
                       (dict(num_envs=6), "minibatches"), (dict(reward="dense"), "unknown reward")]:
        with pytest.raises(ValueError, match=match):
            BaselineConfig(**bad)
    from softpeg_jax.baseline.train import REWARDS
    from softpeg_jax.envs.brax_env import REWARDS as ENV_REWARDS

    assert REWARDS == ENV_REWARDS
    c = BaselineConfig(algo="sac", num_envs=6, reward="shaped")  # SAC has no minibatch constraint
    assert BaselineConfig.from_json(c.to_json()) == c
    with pytest.raises(ValueError, match="unknown baseline settings"):
        BaselineConfig.from_json({**c.to_json(), "gamma": 0.9})


def _pilco_results():
    config = SweepConfig(primitives=("fit",), n_seeds=4, train=sweep_training(n_random_trials=2, n_learning_trials=5))
    succ = {"low": [[0, 1, 1, 1, 1], [0, 0, 1, 1, 1], [1, 1, 1, 1, 1], [0, 0, 0, 1, 1]],
            "full": [[0, 0, 0, 0, 0], [0, 0, 0, 0, 1], [0, 0, 0, 0, 0], [0, 0, 0, 0, 0]]}
    res = {v: {"success": [[bool(x) for x in row] for row in s],
               "error": (np.where(np.array(s, bool), 0.0005, 0.004) + 0.0).tolist()} for v, s in succ.items()}
    return {"config": config.to_json(), "results": {"fit": res},
            "timing": {"fit/init_s": 10.0, "fit/learn_s": 50.0}}


def _baseline_doc(algo="ppo", variant="low", seeds=2):
    steps = [0, 1000, 2000, 4000]
    runs = [{"seed": s, "steps": steps, "wall_s": [5.0, 9.0, 13.0, 21.0],
             "success": [0.0, 0.2 + 0.1 * s, 0.6, 1.0 - 0.5 * s], "error": [0.01, 0.005, 0.002, 0.001],
             "reward": [0.1, 1.0, 2.0, 3.0]} for s in range(seeds)]
    return {"config": BaselineConfig(algo=algo, variant=variant, steps=4000).to_json(), "device": "cpu",
            "runs": runs}


def test_pilco_marks_place_each_trial_at_its_steps():
    m = pilco_marks(_pilco_results(), "fit", "low")
    T = SweepConfig().train_config("fit", "low").T
    assert m["trial"] == [1, 2, 3, 4, 5] and m["horizon"] == T
    assert m["steps"] == [(2 + k) * T for k in range(1, 6)]  # the random trials count
    np.testing.assert_allclose(m["success"], [0.25, 0.5, 0.75, 1.0, 1.0])
    np.testing.assert_allclose(m["wall_s"], [20.0, 30.0, 40.0, 50.0, 60.0])
    np.testing.assert_allclose(m["error"], [0.004, 0.00225, 0.0005, 0.0005, 0.0005])
    with pytest.raises(ValueError, match="align/low"):
        pilco_marks(_pilco_results(), "align", "low")


def test_steps_to_pilco_success_and_the_table():
    marks = pilco_marks(_pilco_results(), "fit", "low")
    doc = _baseline_doc()
    np.testing.assert_allclose(mean_curve(doc)["success"], [0.0, 0.25, 0.6, 0.75])
    rows = comparison_rows({"PPO, low": doc}, marks, after_trial=3)  # PILCO: 0.75 after trial 3
    assert rows[0]["steps"] == marks["steps"][2] and rows[0]["target"] == 0.75
    assert rows[1]["steps"] == 4000 and rows[1]["per_seed"] == [4000, None]
    assert rows[1]["robot_s_20hz"] == 200.0 and rows[1]["robot_s_5hz"] == 800.0
    rows = comparison_rows({"PPO, low": doc}, marks, after_trial=5)  # 1.0: the mean never reaches it
    assert rows[1]["steps"] is None and rows[1]["per_seed"] == [4000, None]
    table = comparison_table(rows)
    assert "not within 4,000" in table and "PILCO, 5 learning trials" in table
    rows = comparison_rows({"PPO, low": doc}, marks, after_trial=3)
    assert "| 4,000 | 3 min | 13 min | 4,000, — |" in comparison_table(rows)


def test_comparison_script_writes_figure_and_table(tmp_path, capsys):
    from sweeps.baseline_comparison import main

    run, base = tmp_path / "run", tmp_path / "ppo"
    run.mkdir(), base.mkdir()
    (run / "results.json").write_text(json.dumps(_pilco_results()))
    (base / "results.json").write_text(json.dumps(_baseline_doc()))
    out = tmp_path / "cmp.png"
    assert main(["--pilco", str(run), "--baseline", str(base), "--out", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG" and "PPO, low" in (tmp_path / "cmp.md").read_text()
    # baselines of both variants against PILCO low's rate; another primitive, a missing
    # folder: errors naming them
    other = tmp_path / "sac"
    other.mkdir()
    (other / "results.json").write_text(json.dumps(_baseline_doc(algo="sac", variant="full")))
    assert main(["--pilco", str(run), "--baseline", str(base), "--baseline", str(other), "--out", str(out)]) == 0
    assert "SAC, full, 128 envs" in (tmp_path / "cmp.md").read_text()
    align = _baseline_doc()
    align["config"]["primitive"] = "align"
    (other / "results.json").write_text(json.dumps(align))
    assert main(["--pilco", str(run), "--baseline", str(base), "--baseline", str(other), "--out", str(out)]) == 2
    assert "different primitives" in capsys.readouterr().err
    assert main(["--pilco", str(tmp_path / "nope"), "--baseline", str(base), "--out", str(out)]) == 2
    assert "results.json" in capsys.readouterr().err


def test_results_file_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match="no results.json"):
        read_baseline_results(str(tmp_path))
    (tmp_path / "results.json").write_text("{not json")
    with pytest.raises(ValueError, match="results.json"):
        read_baseline_results(str(tmp_path))
    doc = _baseline_doc()
    doc["runs"][0]["success"] = doc["runs"][0]["success"][:2]
    (tmp_path / "results.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="differ in length"):
        read_baseline_results(str(tmp_path))


def test_cli_refuses_a_folder_of_other_settings(tmp_path, capsys):
    from softpeg_jax.cli import main

    (tmp_path / "config.json").write_text(json.dumps(BaselineConfig(steps=1000).to_json()))
    assert main(["baseline", "--steps", "2000", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "other settings (steps)" in err
    assert json.loads((tmp_path / "config.json").read_text())["steps"] == 1000  # untouched
    with pytest.raises(SystemExit):
        main(["baseline", "--algo", "dqn", "--out", str(tmp_path)])


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_a_short_run_writes_results_plot_and_a_restorable_checkpoint(tmp_path, algo):
    import jax
    import jax.numpy as jnp

    from softpeg_jax.baseline import load_baseline_policy
    from softpeg_jax.cli import main

    out = tmp_path / algo
    steps = 4000 if algo == "ppo" else 3000
    args = ["baseline", "--algo", algo, "--steps", str(steps), "--seeds", "1", "--num-envs", "16",
            "--num-evals", "2", "--num-eval-envs", "8", "--out", str(out)]
    assert main(args) == 0
    doc = read_baseline_results(str(out))
    (run,) = doc["runs"]
    assert run["steps"][0] == 0 and run["steps"][-1] >= steps
    assert all(0.0 <= s <= 1.0 for s in run["success"]) and all(np.isfinite(run["error"]))
    assert (out / "curves.png").read_bytes()[:4] == b"\x89PNG"
    from softpeg_jax.baseline.train import checkpoint_steps

    steps_saved = checkpoint_steps(str(out), 0)
    assert steps_saved and steps_saved[-1] == run["steps"][-1]
    policy, config = load_baseline_policy(str(out))
    assert config.algo == algo
    action, _ = policy(jnp.zeros((2,)), jax.random.PRNGKey(0))
    assert action.shape == (1,) and bool(jnp.all(jnp.abs(action) <= 1.0))
    # a second call with the same folder trains nothing new
    assert main(args) == 0 and read_baseline_results(str(out))["runs"] == doc["runs"]
    with pytest.raises(ValueError, match="no checkpoint of seed 3"):
        load_baseline_policy(str(out), seed=3)
    with pytest.raises(ValueError, match="at step 7"):
        load_baseline_policy(str(out), step=7)


def test_sequential_start_config_and_flags(tmp_path, capsys):
    from softpeg_jax.cli import main

    with pytest.raises(ValueError, match="no sequential start"):
        BaselineConfig(primitive="fit", start="sequential", start_run="x")
    with pytest.raises(ValueError, match="needs start_run"):
        BaselineConfig(primitive="align", start="sequential")
    with pytest.raises(ValueError, match="only read with"):
        BaselineConfig(primitive="align", start_run="x")
    with pytest.raises(ValueError, match="unknown start"):
        BaselineConfig(start="random")
    out = tmp_path / "out"
    assert main(["baseline", "--primitive", "align", "--start", "sequential", "--start-run",
                 str(tmp_path / "no_run"), "--out", str(out)]) == 2
    assert "no_run" in capsys.readouterr().err and not out.exists()  # nothing written
