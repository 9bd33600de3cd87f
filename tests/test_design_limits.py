"""The model's measured stable ranges (``design_grid.MEASURED_LIMITS``): a design grid
or a sweep's parameters outside them are refused, naming the parameter, the value,
the range and the control rate, before anything runs (no MJX)."""

from __future__ import annotations

import dataclasses

import pytest

from softpeg_jax import cli
from softpeg_jax.design_grid import MEASURED_LIMITS, check_design, check_limit, measured_range
from softpeg_jax.sweep_config import SweepConfig, sweep_training


def _config(hz: float, design) -> SweepConfig:
    return SweepConfig(primitives=("fit",), variants=("low",), n_seeds=1,
                       train=sweep_training(control_hz=hz), design=design)


@pytest.mark.parametrize("name", sorted(MEASURED_LIMITS))
@pytest.mark.parametrize("hz", [20.0, 5.0])
def test_the_ends_of_each_measured_range_are_accepted_and_beyond_them_refused(name, hz):
    low, high, where = measured_range(name, hz)
    assert low < high and "Hz" in where
    assert check_design(((name, (low, high)),), hz) == ((name, (low, high)),)
    for bad in (low * 0.9, high * 1.1):
        with pytest.raises(ValueError, match=rf"{name}={bad:g} .*outside the model's stable range "
                                             rf"\[{low:g}, {high:g}\] .*measured at .*{hz:g}"):
            check_design(((name, (low, bad)),), hz)


def test_the_smallest_clearance_follows_the_control_rate():
    """0.035 mm inserts at 5 Hz but was not measured to at 20 Hz (0.05 mm is its smallest)."""
    assert check_limit("clearance", 3.5e-5, 5.0) == 3.5e-5
    with pytest.raises(ValueError, match=r"clearance=3.5e-05 m is outside .*\[5e-05, 0.001\] m measured at 20 Hz"):
        check_limit("clearance", 3.5e-5, 20.0)
    assert _config(5.0, (("clearance", (3.5e-5,)),)).design == (("clearance", (3.5e-5,)),)
    with pytest.raises(ValueError, match="measured at 20 Hz"):
        _config(20.0, (("clearance", (3.5e-5,)),))


def test_a_rate_not_measured_gets_the_range_every_measured_rate_shares():
    low, high, where = measured_range("clearance", 10.0)
    assert (low, high) == (5e-5, 1e-3) and "none at 10 Hz" in where
    with pytest.raises(ValueError, match=r"clearance=4e-05 .*measured at 5, 20 Hz \(none at 10 Hz"):
        _config(10.0, (("clearance", (4e-5,)),))


def test_names_without_a_measured_range_keep_only_the_model_bounds():
    assert measured_range("friction", 20.0) is None
    assert check_design((("friction", (0.0, 3.0)),), 20.0) == (("friction", (0.0, 3.0)),)
    with pytest.raises(ValueError, match="refused by the model"):  # the model's bounds come first
        check_design((("clearance", (0.0,)),), 20.0)


@pytest.mark.parametrize("flags, message", [
    (["--vary", "wrist_rot_stiffness=0.4,40"], "wrist_rot_stiffness=40 N·m/rad is outside"),
    (["--vary", "wrist_lin_stiffness=20"], "wrist_lin_stiffness=20 N/m is outside"),
    (["--vary", "clearance=2e-5"], "measured at 20 Hz"),
    (["--preset", "robot", "--vary", "clearance=2e-5"], "measured at 5 Hz"),
])
def test_the_cli_refuses_a_grid_outside_the_limits_before_anything_runs(flags, message, tmp_path, capsys):
    out = tmp_path / "run"
    code = cli.main(["sweep", "--primitives", "fit", "--out", str(out)] + flags)
    assert code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_replaced_design_is_checked_at_the_configs_rate():
    cfg = _config(5.0, ())
    with pytest.raises(ValueError, match="wrist_rot_stiffness=10 .*measured at"):
        dataclasses.replace(cfg, design=(("wrist_rot_stiffness", (10.0,)),))
