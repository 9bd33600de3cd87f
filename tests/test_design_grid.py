"""Sweeps over a design grid of model parameters (``softpeg sweep --vary``).

Small sizes: 2 cells x 2 sessions of the low variant, 1 random + 2 learning
trials, tiny budgets (those of tests/test_train_sweep.py). The grid's programs
compile once: a grid of the same cells in the other order reuses them (the
programs depend on the number of sessions, not on the grid's values). A sweep
of one cell alone has other shapes and compiles again: that test (with both
variants, whose episodes share one batched MJX step) is marked slow.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np
import pytest

from softpeg_jax import cli
from softpeg_jax.checkpoint import CheckpointError, RunFolder
from softpeg_jax.design_grid import check_design, grid_cells, parse_vary
from softpeg_jax.sweep import SweepConfig, run_sweep, sweep_training
from softpeg_jax.sweep.design import cell_config, sweep_params
from softpeg_jax.sweep.state import check_resumable

GRID = SweepConfig(primitives=("fit",), variants=("low",), n_seeds=2, eval_runs=2,
                   train=sweep_training(n_random_trials=1, n_learning_trials=2, n_basis=3, gp_restarts=1,
                                        gp_steps=8, opt_restarts=1, opt_steps=4),
                   design=(("wrist_rot_stiffness", (0.2, 0.8)), ("clearance", (5e-4,))))


@pytest.fixture(scope="module")
def grid_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("runs") / "grid")
    return out, run_sweep(GRID, out, progress=lambda s: None)


def _assert_same(a, b, path="doc"):
    """Equal documents: the same keys, strings and bools, numbers to float tolerance (nan == nan)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), f"{path}: keys {sorted(a)} vs {sorted(b)}"
        for k in a:
            _assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{path}: lengths differ"
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-9, atol=1e-12,
                                   err_msg=path) if a and not isinstance(a[0], (str, dict)) else [
            _assert_same(x, y, f"{path}[{i}]") for i, (x, y) in enumerate(zip(a, b))]
    elif isinstance(a, float) or isinstance(b, float):
        assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-9, abs=1e-12), path
    else:
        assert a == b, f"{path}: {a!r} vs {b!r}"


def test_a_cell_does_not_depend_on_the_other_cells(grid_run, tmp_path):
    """The grid's cells in the other order: each cell's results are the same where it sits."""
    out, grid = grid_run
    assert [c["params"] for c in grid["cells"]] == grid_cells(GRID.design)
    assert len(grid["results"]["fit"]["low"]["error"]) == GRID.n_sessions == 4  # cells x sessions
    flipped = dataclasses.replace(GRID, design=(("wrist_rot_stiffness", (0.8, 0.2)), ("clearance", (5e-4,))))
    other = run_sweep(flipped, str(tmp_path / "flipped"), progress=lambda s: None)
    for c in range(2):
        mine, theirs = grid["cells"][c], other["cells"][1 - c]
        assert mine["params"] == theirs["params"]
        _assert_same(mine["results"], theirs["results"], f"cell {c} results")
        _assert_same(mine["evaluation"], theirs["evaluation"], f"cell {c} evaluation")
    # the cells differ (the model does): the first cell's trials are not the second's
    assert grid["cells"][0]["results"]["fit"]["low"]["error"] != grid["cells"][1]["results"]["fit"]["low"]["error"]


@pytest.mark.slow
def test_a_cell_equals_a_sweep_of_that_cell_alone(tmp_path):
    both = dataclasses.replace(GRID, variants=("low", "full"))
    grid = run_sweep(both, str(tmp_path / "grid"), progress=lambda s: None)
    assert set(grid["cells"][1]["results"]["fit"]) == {"low", "full"}
    alone_cfg = cell_config(both, 1)
    assert alone_cfg.design == (("wrist_rot_stiffness", (0.8,)), ("clearance", (5e-4,)))
    alone = run_sweep(alone_cfg, str(tmp_path / "alone"), progress=lambda s: None)
    (only,) = alone["cells"]
    cell = grid["cells"][1]
    assert only["params"] == cell["params"] == {"wrist_rot_stiffness": 0.8, "clearance": 5e-4}
    _assert_same(cell["results"], only["results"], "results")
    _assert_same(cell["evaluation"], only["evaluation"], "evaluation")
    # a grid of one cell: its cell is the whole run
    _assert_same(alone["results"], only["results"], "alone.results")


def test_the_grid_run_writes_cells_table_and_heat_maps(grid_run):
    out, grid = grid_run
    stored = json.load(open(os.path.join(out, "config.json")))
    assert stored["design"] == [["wrist_rot_stiffness", [0.2, 0.8]], ["clearance", [5e-4]]]
    doc = json.load(open(os.path.join(out, "results.json")))
    assert [c["params"] for c in doc["cells"]] == [c["params"] for c in grid["cells"]]
    assert set(doc["cells"][0]["results"]["fit"]) == {"low"}
    assert "cells" not in doc["evaluation"]["fit"]["low"]
    table = open(os.path.join(out, "table.md")).read()
    assert "## Wrist design: 2 cells" in table and "### Cell 1: wrist_rot_stiffness=0.8, clearance=0.0005" in table
    assert "Best cell" in table and "fit / low: cell" in table
    png = open(os.path.join(out, "design.png"), "rb").read()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    from softpeg_jax.sweep.design_report import best_cells, heat_map_values

    best = best_cells(grid)["fit"]["low"]
    k, n = best["successes"]
    assert n == GRID.sessions_per_cell and 0 <= best["ci95"][0] <= k / n <= best["ci95"][1] <= 1
    assert heat_map_values(grid, "fit", "low", "final_success_rate").shape == (2, 1)


def test_a_resume_with_another_grid_is_refused(grid_run):
    out, _ = grid_run
    check_resumable(RunFolder(out), GRID)  # the same grid: no error
    for other in (dataclasses.replace(GRID, design=(("wrist_rot_stiffness", (0.2, 0.4)), ("clearance", (5e-4,)))),
                  dataclasses.replace(GRID, design=())):
        with pytest.raises(CheckpointError, match="design: stored"):
            check_resumable(RunFolder(out), other)
    with pytest.raises(CheckpointError, match="design: stored"):
        run_sweep(dataclasses.replace(GRID, design=GRID.design[::-1]), out, resume=True, progress=lambda s: None)


def test_report_and_resume_of_a_grid_run_follow_its_grid(grid_run, tmp_path):
    """--report and --resume read the grid from config.json: the same cells as the run."""
    import shutil

    from softpeg_jax.sweep import report_interrupted

    out, grid = grid_run
    copy = str(tmp_path / "copy")
    shutil.copytree(out, copy)
    os.remove(os.path.join(copy, "results.json"))  # as if stopped during the evaluation
    reported = report_interrupted(copy, progress=lambda s: None)
    assert reported["reported_from_checkpoint"] and "partial" not in reported
    for a, b in zip(grid["cells"], reported["cells"]):
        _assert_same(a, b, "reported cell")
    assert os.path.isfile(os.path.join(copy, "design.png"))
    os.remove(os.path.join(copy, "results.json"))
    resumed = run_sweep(GRID, copy, resume=True, progress=lambda s: None)
    for a, b in zip(grid["cells"], resumed["cells"]):
        _assert_same(a, b, "resumed cell")


def test_cells_fold_into_the_session_axis():
    cfg = dataclasses.replace(GRID, design=(("wrist_lin_stiffness", (500.0, 2000.0)), ("friction", (0.2, 0.4, 0.6))))
    assert cfg.n_cells == 6 and cfg.sessions_per_cell == 2 and cfg.n_sessions == 12
    p = sweep_params(cfg)
    assert p.wrist_stiffness.shape == (12, 3) and p.friction.shape == (12,)
    np.testing.assert_array_equal(p.wrist_stiffness[:, 0], np.repeat([500.0] * 3 + [2000.0] * 3, 2))
    np.testing.assert_array_equal(p.wrist_stiffness[:, 1], p.wrist_stiffness[:, 0])
    np.testing.assert_array_equal(p.friction, np.tile(np.repeat([0.2, 0.4, 0.6], 2), 2))
    assert float(p.wrist_stiffness[0, 2]) == 0.4  # the other entries keep the defaults
    assert SweepConfig.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg
    assert "design" not in dataclasses.replace(cfg, design=()).to_json()  # a plain sweep's config.json


@pytest.mark.parametrize("text, message", [
    ("wrist_rot_stiffness", "NAME=V1,V2"),
    ("stiffness=1,2", "unknown design parameter 'stiffness'"),
    ("clearance=", "comma-separated list of numbers"),
    ("clearance=1e-3,,2e-3", "comma-separated list of numbers"),
    ("clearance=1e-3,wide", "'wide' is not a number"),
    ("clearance=1e-3,inf", "finite"),
    ("friction=nan", "finite"),
    ("clearance=1e-3,1e-3", "repeated value"),
])
def test_malformed_vary_strings_are_refused(text, message):
    with pytest.raises(ValueError, match=message):
        parse_vary(text)


@pytest.mark.parametrize("design, message", [
    ((("wrist_rot_stiffness", (0.4, -0.1)),), "wrist_rot_stiffness=-0.1 is refused by the model: .*> 0"),
    ((("wrist_lin_stiffness", (0.0,)),), "wrist_lin_stiffness=0 is refused by the model"),
    ((("clearance", (0.0,)),), "clearance=0 is refused by the model: PegParams.clearance must be > 0"),
    ((("clearance", (-2e-4,)),), "clearance=-0.0002 is refused"),
    ((("wrist_rot_damping", (-1.0,)),), "wrist_rot_damping=-1 is refused by the model: .*>= 0"),
    ((("peg_width", (0.0,)),), "peg_width=0 is refused"),
    ((("clearance", (1e-3,)), ("clearance", (2e-3,))), "clearance is given twice"),
    ((("hole_y", (0.0,)),), "unknown design parameter 'hole_y'"),
    ((("clearance", ()),), "non-empty list"),
    ((("clearance", (float("nan"),)),), "finite"),
    ((("clearance", (True,)),), "finite numbers"),
    ((("clearance",),), r"\(name, values\) pair"),
])
def test_invalid_designs_are_refused(design, message):
    with pytest.raises(ValueError, match=message):
        check_design(design)
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(GRID, design=design)


@pytest.mark.parametrize("flags, message", [
    (["--vary", "wrist_rot_stiffness=0.2;0.4"], "is not a number"),
    (["--vary", "stiffness=1"], "unknown design parameter"),
    (["--vary", "clearance=0.5e-3", "--vary", "clearance=1e-3"], "clearance is given twice"),
    (["--vary", "clearance=0,1e-3"], "clearance=0 is refused by the model"),
    (["--vary", "wrist_rot_stiffness=-0.2"], "refused by the model"),
])
def test_the_cli_refuses_a_bad_grid_before_anything_runs(flags, message, tmp_path, capsys):
    out = tmp_path / "run"
    try:
        code = cli.main(["sweep", "--preset", "quick", "--primitives", "fit", "--out", str(out)] + flags)
    except SystemExit as e:  # the flag's own parse error
        code = e.code
    assert code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()  # no run folder, not even an empty one


def test_report_takes_the_grid_from_the_run_folder(tmp_path, capsys):
    assert cli.main(["sweep", "--out", str(tmp_path), "--report", "--vary", "clearance=1e-3"]) == 2
    assert "drop --vary" in capsys.readouterr().err


def test_the_wrist_design_script_checks_its_arguments(capsys):
    from sweeps import wrist_design

    with pytest.raises(SystemExit) as e:
        wrist_design.main(["--help"])
    assert e.value.code == 0 and "rotational stiffness" in capsys.readouterr().out
    for flags, message in ((["--rot-stiffness", "0.2,-0.4"], "wrist_rot_stiffness=-0.4 is refused"),
                           (["--clearance", "1e-3,x"], "'x' is not a number"),
                           (["--clearance", "0"], "clearance=0 is refused"), ([], "--out")):
        with pytest.raises(SystemExit) as e:
            wrist_design.main((["--out", "unused"] if flags else []) + flags)
        assert e.value.code == 2 and message in capsys.readouterr().err
    args = wrist_design.parse_args(["--out", "x", "--rot-stiffness", "0.2,0.8", "--clearance", "2.5e-4", "--seeds", "3"])
    config = wrist_design.study_config(args)
    assert config.primitives == ("fit", "align") and config.variants == ("low", "full")
    assert config.design == (("wrist_rot_stiffness", (0.2, 0.8)), ("clearance", (2.5e-4,)))
    assert config.n_cells == 2 and config.n_sessions == 6
    low = wrist_design.study_config(wrist_design.parse_args(["--out", "x", "--variants", "low"]))
    assert low.variants == ("low",) and low.design[0][1] == (0.1, 0.2, 0.4, 0.8, 1.6)
    with pytest.raises(SystemExit) as e:
        wrist_design.main(["--out", "unused", "--variants", "low,sideways"])
    assert e.value.code == 2 and "sideways" in capsys.readouterr().err


@pytest.mark.slow
def test_a_sharded_grid_equals_the_single_device_grid(tmp_path):
    """Per-session parameters sharded like the sessions: 2 cells x 1 session on 2 fake
    CPU devices (one session each) give the single-device results, cell by cell."""
    from benchmarks import two_process_check as tpc

    procs = {"single": tpc.spawn([str(tmp_path / "single"), "single", "--seeds", "1", "--grid"], 1),
             "mesh2": tpc.spawn([str(tmp_path / "mesh2"), "mesh", "--seeds", "1", "--grid"], 2)}
    infos = tpc.finish_all(procs)
    assert infos["mesh2"]["devices"] == 2 and infos["mesh2"]["parallel"]["n_devices"] == 2
    ref, got = (tpc.load_results(str(tmp_path / n)) for n in ("single", "mesh2"))
    assert len(ref["cells"]) == 2 and tpc.compare(ref, got) == []


def _initial_policies(config) -> dict:
    """{primitive: {variant: TrainedPolicy}}: initial (untrained) policies of every learned
    primitive and variant, one per session (the same in every design cell)."""
    import jax
    import jax.numpy as jnp

    from softpeg_jax.names import LEARNED
    from softpeg_jax.policy import init_policy
    from softpeg_jax.trainer.trained import TrainedPolicy

    out = {}
    for i, p in enumerate(LEARNED):
        out[p] = {}
        for v in config.variants:
            tc = config.train_config(p, v)
            d = len(tc.dims.state_idx)
            one = lambda k: TrainedPolicy(init_policy(k, tc.policy_spec, jnp.zeros(d), jnp.eye(d)),  # noqa: E731
                                          jnp.zeros(d), jnp.ones(d))
            keys = jax.random.split(jax.random.PRNGKey(i), config.sessions_per_cell)
            out[p][v] = jax.vmap(one)(jnp.concatenate([keys] * config.n_cells))
    return out


@pytest.mark.slow
def test_the_learned_graph_runs_each_cells_model():
    """The learned skill graph of a grid: each cell's summary equals the graph of that cell
    alone (initial, untrained policies: the graph's program, not what training gives)."""
    from softpeg_jax.names import LEARNED
    from softpeg_jax.sweep.graph import evaluate_graph

    cfg = dataclasses.replace(GRID, primitives=LEARNED, graph_runs=2, graph_retries=0, n_seeds=1)
    grid, _ = evaluate_graph(cfg, _initial_policies(cfg), progress=lambda s: None)
    alone, _ = evaluate_graph(cell_config(cfg, 1), _initial_policies(cell_config(cfg, 1)), progress=lambda s: None)
    assert len(grid["low"]["cells"]) == 2 and grid["low"]["runs"] == 2 * 2
    _assert_same(grid["low"]["cells"][1], alone["low"]["cells"][0], "graph cell 1")
    assert alone["low"]["cells"][0]["runs"] == alone["low"]["runs"] == 2


@pytest.mark.slow
def test_a_grid_of_the_default_model_equals_a_sweep_without_a_grid(tmp_path):
    """One set of parameters per session (the grid's programs) against one shared set:
    the same numbers where every session's set is the default one."""
    default = dataclasses.replace(GRID, design=(("clearance", (1e-4,)),))  # default_params().clearance
    grid = run_sweep(default, str(tmp_path / "grid"), progress=lambda s: None)
    plain = run_sweep(dataclasses.replace(GRID, design=()), str(tmp_path / "plain"), progress=lambda s: None)
    assert "cells" not in plain
    _assert_same(grid["cells"][0]["results"], plain["results"], "results")
    _assert_same(grid["cells"][0]["evaluation"], plain["evaluation"], "evaluation")


@pytest.mark.slow
def test_a_precompiled_grid_run_equals_the_grid_run(grid_run, tmp_path):
    """--precompile lowers the grid's programs with the per-session parameters: the same cells."""
    _, grid = grid_run
    pre = run_sweep(GRID, str(tmp_path / "pre"), progress=lambda s: None, precompile=1)
    assert any(k.startswith("background/") for k in pre["timing"])
    for a, b in zip(grid["cells"], pre["cells"]):
        _assert_same(a["results"], b["results"], "precompiled results")
        _assert_same(a["evaluation"], b["evaluation"], "precompiled evaluation")
