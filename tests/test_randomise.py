"""Domain randomisation (``softpeg sweep --randomise NAME=LOW:HIGH``) and transfer
evaluation (``softpeg graph --run DIR --vary NAME=V1,...``).

The checks and the draws run no MJX; one tiny randomised sweep (fit, 2 sessions,
the budgets of tests/test_design_grid.py) runs twice; the transfer of the learned
graph (untrained policies) is marked slow.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest

from softpeg_jax import cli
from softpeg_jax.checkpoint import RunFolder
from softpeg_jax.design_grid import check_randomise
from softpeg_jax.sweep import SweepConfig, run_sweep, sweep_training
from softpeg_jax.sweep.design import session_values, sweep_params

RANDOM = SweepConfig(primitives=("fit",), variants=("low",), n_seeds=2, eval_runs=2,
                     train=sweep_training(n_random_trials=1, n_learning_trials=2, n_basis=3, gp_restarts=1,
                                          gp_steps=8, opt_restarts=1, opt_steps=4),
                     randomise=(("wrist_rot_stiffness", (0.2, 0.8)), ("friction", (0.3, 0.6))))


def test_each_session_draws_its_own_values_within_range_deterministically():
    cfg = dataclasses.replace(RANDOM, n_seeds=5, seeds=(0, 1))
    a, b = session_values(cfg), session_values(cfg)
    assert list(a) == ["wrist_rot_stiffness", "friction"]
    for name, (low, high) in cfg.randomise:
        assert a[name].shape == (10,) and np.array_equal(a[name], b[name])
        assert np.all((a[name] >= low) & (a[name] <= high)) and len(set(a[name].tolist())) == 10
    # a master seed's sessions draw the same values alone; a name draws the same without the others
    alone = session_values(dataclasses.replace(cfg, seeds=(1,)))
    np.testing.assert_array_equal(alone["friction"], a["friction"][5:])
    one = session_values(dataclasses.replace(cfg, randomise=(("friction", (0.3, 0.6)),)))
    np.testing.assert_array_equal(one["friction"], a["friction"])
    params = sweep_params(cfg)
    np.testing.assert_array_equal(np.asarray(params.wrist_stiffness[:, 2]), a["wrist_rot_stiffness"])
    np.testing.assert_array_equal(np.asarray(params.friction), a["friction"])
    assert np.all(np.asarray(params.wrist_stiffness[:, :2]) == 1000.0)  # the other entries kept


def test_every_design_cell_draws_the_same_values():
    cfg = dataclasses.replace(RANDOM, randomise=(("friction", (0.3, 0.6)),),
                              design=(("clearance", (1e-4, 5e-4)),))
    values = session_values(cfg)["friction"]
    assert values.shape == (4,) and np.array_equal(values[:2], values[2:])
    params = sweep_params(cfg)
    np.testing.assert_array_equal(np.asarray(params.clearance), [1e-4, 1e-4, 5e-4, 5e-4])
    assert SweepConfig.from_json(cfg.to_json()) == cfg and cfg.to_json()["randomise"] == [["friction", [0.3, 0.6]]]


@pytest.mark.parametrize("randomise, design, message", [
    ((("wrist_rot_stiffness", (0.2, 10.0)),), (), r"randomised parameter wrist_rot_stiffness=10 N·m/rad "
                                                  r"is outside the model's stable range \[0.05, 3.2\]"),
    ((("clearance", (2e-5, 1e-4)),), (), r"clearance=2e-05 m is outside .* measured at 20 Hz"),
    ((("friction", (-0.1, 0.5)),), (), "friction=-0.1 is refused by the model"),
    ((("friction", (0.5, 0.2)),), (), "LOW 0.5 > HIGH 0.2"),
    ((("friction", (0.2, 0.5)), ("friction", (0.3, 0.4))), (), "friction is given twice"),
    ((("friction", (0.2, 0.5)),), (("friction", (0.5,)),), "either varied over the grid or randomised"),
    ((("friction", (0.2,)),), (), r"expected \(LOW, HIGH\)"),
    ((("hole_y", (0.0, 1e-3)),), (), "unknown design parameter 'hole_y'"),
])
def test_invalid_randomisations_are_refused(randomise, design, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(RANDOM, randomise=randomise, design=design)
    if not design:
        with pytest.raises(ValueError, match=message):
            check_randomise(randomise, 20.0)


@pytest.mark.parametrize("flags, message", [
    (["--randomise", "friction=0.6:0.3"], "LOW 0.6 > HIGH 0.3"),
    (["--randomise", "stiffness=1:2"], "unknown design parameter"),
    (["--randomise", "friction=0.3"], "NAME=LOW:HIGH"),
    (["--randomise", "friction=0.3:x"], "'x' is not a number"),
    (["--randomise", "friction=0.3:inf"], "finite"),
    (["--randomise", "wrist_lin_stiffness=100:1000"], "wrist_lin_stiffness=100 N/m is outside"),
    (["--randomise", "friction=0.2:0.5", "--vary", "friction=0.4"], "either varied over the grid or randomised"),
    (["--preset", "robot", "--randomise", "clearance=3e-5:1e-4"], "measured at 5 Hz"),
])
def test_the_cli_refuses_a_bad_randomisation_before_anything_runs(flags, message, tmp_path, capsys):
    out = tmp_path / "run"
    try:
        code = cli.main(["sweep", "--primitives", "fit", "--out", str(out)] + flags)
    except SystemExit as e:  # the flag's own parse error
        code = e.code
    assert code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_randomised_run_is_reproducible_and_records_its_values(tmp_path):
    a = run_sweep(RANDOM, str(tmp_path / "a"), progress=lambda s: None)
    b = run_sweep(RANDOM, str(tmp_path / "b"), progress=lambda s: None)
    want = {n: v.tolist() for n, v in session_values(RANDOM).items()}
    assert a["session_params"] == b["session_params"] == want
    with open(tmp_path / "a" / "results.json") as f:
        assert json.load(f)["session_params"] == want
    stored = RunFolder(str(tmp_path / "a")).read_config()
    assert stored["session_params"] == want and SweepConfig.from_json(stored) == RANDOM
    assert json.dumps(a["results"]) == json.dumps(b["results"])
    assert json.dumps(a["evaluation"]) == json.dumps(b["evaluation"])


def _graph_run(tmp_path, config: SweepConfig) -> str:
    folder = RunFolder(str(tmp_path / "run"))
    folder.create(config.to_json())
    folder.close()
    return folder.path


@pytest.mark.parametrize("flags, message", [
    (["--vary", "wrist_rot_stiffness=0.4,40"], "wrist_rot_stiffness=40 N·m/rad is outside"),
    (["--vary", "clearance=3.5e-5"], "measured at 20 Hz"),
    (["--vary", "friction=1:2"], "is not a number"),
])
def test_transfer_refuses_a_bad_grid_before_anything_runs(flags, message, tmp_path, capsys):
    from softpeg_jax.names import LEARNED

    path = _graph_run(tmp_path, dataclasses.replace(RANDOM, primitives=LEARNED))
    before = sorted(os.listdir(path))
    try:
        code = cli.main(["graph", "--run", path] + flags)
    except SystemExit as e:
        code = e.code
    assert code == 2 and message in capsys.readouterr().err
    assert sorted(os.listdir(path)) == before


@pytest.mark.slow
def test_transfer_at_the_training_parameters_is_the_runs_own_graph():
    """Untrained policies (the graph's program, not what training gives): the transfer cell
    of the default stiffness equals the run's own graph; a stiffer wrist is another model."""
    from softpeg_jax.sweep.graph import evaluate_graph
    from softpeg_jax.sweep.transfer import transfer_graphs
    from tests.test_design_grid import _assert_same, _initial_policies

    cfg = dataclasses.replace(RANDOM, primitives=("fit", "align", "insertion"), graph_runs=2, graph_retries=0,
                              randomise=(("friction", (0.3, 0.6)),))
    pols = _initial_policies(cfg)
    own, _ = evaluate_graph(cfg, pols, progress=lambda s: None)
    doc = transfer_graphs(cfg, pols, (("wrist_rot_stiffness", (0.4, 3.2)),), progress=lambda s: None)
    assert [c["params"] for c in doc["cells"]] == [{"wrist_rot_stiffness": 0.4}, {"wrist_rot_stiffness": 3.2}]
    assert doc["runs"] == 2 and doc["retries"] == 0
    _assert_same(doc["cells"][0]["graph"], own, "transfer at the training parameters")


@pytest.mark.slow
def test_softpeg_graph_vary_at_the_training_parameters_gives_the_runs_own_graph(tmp_path, capsys):
    """A tiny randomised sweep of every primitive, then ``softpeg graph --vary`` at the
    default stiffness (which it trained on): transfer.json's cell is results.json's graph."""
    from tests.test_design_grid import _assert_same

    cfg = dataclasses.replace(RANDOM, primitives=("fit", "align", "insertion"), n_seeds=1, graph_runs=2,
                              graph_retries=0, randomise=(("friction", (0.3, 0.6)),),
                              train=sweep_training(n_random_trials=1, n_learning_trials=1, n_basis=3,
                                                   gp_restarts=1, gp_steps=4, opt_restarts=1, opt_steps=2))
    out = str(tmp_path / "run")
    results = run_sweep(cfg, out, progress=lambda s: None)
    assert cli.main(["graph", "--run", out, "--vary", "wrist_rot_stiffness=0.4,1.6"]) == 0
    assert "Transfer" in capsys.readouterr().out
    with open(os.path.join(out, "transfer.json")) as f:
        doc = json.load(f)
    assert doc["transfer"] == [["wrist_rot_stiffness", [0.4, 1.6]]] and len(doc["cells"]) == 2
    _assert_same(doc["cells"][0]["graph"], json.loads(json.dumps(results["graph"])), "transfer vs own graph")
    assert not os.path.exists(os.path.join(out, "graph.json"))  # the run's own graph files untouched


def test_report_takes_the_randomisation_from_the_run_folder(tmp_path, capsys):
    assert cli.main(["sweep", "--out", str(tmp_path), "--report", "--randomise", "friction=0.3:0.5"]) == 2
    assert "drop --randomise" in capsys.readouterr().err
