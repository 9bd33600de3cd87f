"""The sweep's configuration: the nested training block, earlier run folders' flat
configs, master seeds and the presets (no compilation)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from softpeg_jax.checkpoint import CheckpointError, RunFolder
from softpeg_jax.sweep import PRESETS, SweepConfig, sweep_training
from softpeg_jax.sweep.programs import session_keys
from softpeg_jax.sweep.evaluate import evaluation_keys
from softpeg_jax.sweep.state import check_resumable
from softpeg_jax.sweep_config import read_sweep_config

# config.json of the quick preset as run folders of earlier versions wrote it (flat)
FLAT_QUICK = {"primitives": ["fit", "align", "insertion"], "variants": ["low", "full"], "n_seeds": 4,
              "n_random_trials": 2, "n_learning_trials": 5, "n_basis": 10, "protocol": "direct",
              "gp_restarts": 1, "gp_steps": 60, "opt_restarts": 1, "opt_steps": 30,
              "opt_learning_rate": 0.05, "checkpoint_every": 1, "row_buckets": 1, "eval_runs": 4,
              "seed": 0, "float64": True}


def test_the_training_block_round_trips_through_json():
    for name, cfg in PRESETS.items():
        text = json.dumps(cfg.to_json())
        assert SweepConfig.from_json(json.loads(text)) == cfg, name
        assert "train" in cfg.to_json() and "gp_steps" not in cfg.to_json()


def test_a_flat_config_of_an_earlier_run_folder_loads_and_resumes(tmp_path):
    assert SweepConfig.from_json(FLAT_QUICK) == PRESETS["quick"]
    run = RunFolder(str(tmp_path / "old"))
    run.create(FLAT_QUICK)
    assert read_sweep_config(run) == PRESETS["quick"]
    check_resumable(run, PRESETS["quick"])  # the same sweep: no error
    with pytest.raises(CheckpointError, match=r"train\.n_learning_trials: stored 5 vs requested 6"):
        check_resumable(run, PRESETS["quick"].with_training(n_learning_trials=6))
    with pytest.raises(ValueError, match="both a training block and the flat keys"):
        SweepConfig.from_json({**PRESETS["quick"].to_json(), "gp_steps": 3})
    with pytest.raises(ValueError, match="unknown training settings"):
        SweepConfig.from_json({**PRESETS["quick"].to_json(), "train": {"n_basiz": 3}})


def test_the_training_knobs_reach_every_session_config():
    cfg = SweepConfig(train=sweep_training(n_learning_trials=3, gp_steps=7, opt_steps=5, opt_learning_rate=0.1,
                                           control_hz=5.0, horizons=(10, 10, 15)))
    t = cfg.train_config("insertion", "full_pos")
    assert (t.primitive, t.variant, t.start) == ("insertion", "full_pos", "direct")
    assert (t.n_learning_trials, t.gp.n_steps, t.opt.n_steps, t.opt.learning_rate) == (3, 7, 5, 0.1)
    assert t.T == 15 and cfg.train_config("fit", "low").T == 10
    assert t.env.control_hz == 5.0 and t.env.substeps * t.env.timestep == pytest.approx(0.2)
    assert cfg.with_training(gp_steps=9).train.gp.n_steps == 9
    assert cfg.with_training(gp_steps=9).train.env == cfg.train.env
    with pytest.raises(ValueError, match="SweepConfig.train.horizon must be None"):
        SweepConfig(train=dataclasses.replace(sweep_training(), horizon=4))
    with pytest.raises(ValueError, match=r"TrainConfig.horizons must be the T of"):
        sweep_training(horizons=(10, 10))


def test_master_seeds_concatenate_the_single_seed_sessions():
    one = SweepConfig(n_seeds=3, variants=("low", "full"), seeds=(7,))
    two = dataclasses.replace(one, seeds=(7, 11))
    other = dataclasses.replace(one, seeds=(11,))
    assert two.n_sessions == 6
    for keys in (session_keys, evaluation_keys):
        k1, k2, ko = keys(one, 1), keys(two, 1), keys(other, 1)
        for v in one.variants:
            np.testing.assert_array_equal(k2[v][:3], k1[v])
            np.testing.assert_array_equal(k2[v][3:], ko[v])
    assert SweepConfig.from_json({**FLAT_QUICK, "seed": 5}).seeds == (5,)
    with pytest.raises(ValueError, match="duplicate master seeds"):
        SweepConfig(seeds=(1, 1))
    with pytest.raises(ValueError, match="SweepConfig.seeds must be"):
        SweepConfig(seeds=())


def test_the_robot_preset_is_the_papers_real_robot_protocol():
    """Sec. V-B: 5 Hz, positions only, T = 10 / 10 / 15, 1 random + 5 learning trials,
    the primitives learned one after another; 10 sessions so that rates read as k/10."""
    r = PRESETS["robot"]
    assert r.variants == ("low_pos", "full_pos") and r.protocol == "sequential" and r.n_seeds == 10
    assert (r.n_random_trials, r.n_learning_trials, r.control_hz) == (1, 5, 5.0)
    assert [r.horizon(p) for p in ("fit", "align", "insertion")] == [10, 10, 15]
    p = PRESETS["paper"]
    assert (p.n_seeds, p.n_random_trials, p.n_learning_trials, p.control_hz) == (30, 2, 20, 20.0)
    assert [p.horizon(q) for q in ("fit", "align", "insertion")] == [15, 10, 10]
