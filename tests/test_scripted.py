"""Scripted reference controller: the mechanics the paper describes (tilt while
sliding, edge drops in, align rights the peg, insertion reaches the bottom),
the sequential protocol, the CLI and (slow) the 200-episode success rate."""

import argparse
import os
import subprocess
import sys

import numpy as np
import pytest
import jax

from softpeg_jax.envs import LEARNED, PRIMITIVES, default_params, make_peg_env, precondition
from softpeg_jax.envs.scripted import jittered_params, run_scripted, run_sequential
from softpeg_jax.scripted_cli import run as scripted_cli

N = 3


@pytest.fixture(scope="module")
def seq():
    env = make_peg_env()
    params = jittered_params(jax.random.PRNGKey(3), N, 0.003)

    def f(p, k):
        out, final = run_sequential(env, p, k)
        return {n: out[n][1] for n in out}, {n: out[n][2] for n in out}, env.observe(final, p)

    obs, acts, final = jax.jit(jax.vmap(f))(params, jax.random.split(jax.random.PRNGKey(4), N))
    return jax.tree_util.tree_map(np.asarray, (obs, acts, final))


def test_fit_tilts_while_sliding_and_edge_drops_in(seq):
    obs, acts, _ = seq
    o = obs["fit"]  # (N, 16, 6)
    start = o[:, 0]
    assert np.all(np.abs(start[:, 2]) < 0.005) and np.all(np.abs(start[:, 1]) < 5e-4)
    sliding = (o[:, :, 1] > -3e-4) & (o[:, :, 0] < -0.003)  # on the surface, left of the slot
    tilt_sliding = np.where(sliding, o[:, :, 2], 0.0).min(axis=1)
    assert np.all(tilt_sliding < np.deg2rad(-3.0)), np.rad2deg(tilt_sliding)  # edge leads
    end = o[:, -1]
    assert np.all(np.abs(end[:, 0]) < 1e-3)  # over the hole centre
    assert np.all(end[:, 1] < -1e-3)  # dropped into the slot
    assert np.all(end[:, 2] < np.deg2rad(-2.0))  # still tilted: only the edge is in
    assert np.all(acts["fit"][:, :, 1] == 0.0)  # z was never commanded


def test_align_rights_the_peg_and_insertion_reaches_bottom(seq):
    obs, _, final = seq
    a = obs["align"]
    assert np.all(np.abs(a[:, -1, 2]) < 0.25 * np.abs(a[:, 0, 2]))
    assert np.all(np.abs(a[:, -1, 2]) < PRIMITIVES["align"].success_tol)
    ins = obs["insertion"]
    depth = float(default_params().hole_depth)
    assert np.all(ins[:, -1, 1] < -depth + 5e-4)
    assert np.all(final[:, 1] > -depth - 5e-4)  # stopped by the bottom, not through it


def test_sequential_starts_satisfy_preconditions(seq):
    obs, _, _ = seq
    for name in LEARNED:
        spec = PRIMITIVES[name]
        assert np.all(np.asarray(precondition(spec, obs[name][:, 0]))), name
        # the sequential start is close to the direct-reset distribution
        diff = np.abs(obs[name][:, 0, :3] - np.asarray(spec.init_mean[:3]))
        assert np.all(diff <= 3 * np.asarray(spec.init_std[:3]) + np.array([3e-4, 8e-4, 0.01])), (name, diff)


def test_scripted_cli_prints_success_rate(capsys):
    args = argparse.Namespace(episodes=6, seed=0, jitter_mm=3.0)
    assert scripted_cli(args) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1].startswith("success_rate=")
    assert float(lines[-1].split("=")[1]) >= 5 / 6


def test_scripted_cli_rejects_bad_flags(capsys):
    """Bad flags are one-line errors: a NaN jitter (would run the whole graph and report
    success_rate=0), a huge seed (would overflow inside JAX), a negative jitter."""
    from softpeg_jax import cli

    for flags, what in ((["--jitter-mm", "nan"], "--jitter-mm"), (["--jitter-mm", "-1"], "--jitter-mm"),
                        (["--seed", "99999999999999999999999"], "--seed"), (["--episodes", "0"], "--episodes")):
        with pytest.raises(SystemExit) as e:
            cli.main(["scripted", *flags])
        assert e.value.code == 2 and what in capsys.readouterr().err
    with pytest.raises(ValueError, match="jitter_m"):
        jittered_params(jax.random.PRNGKey(0), 2, float("nan"))
    with pytest.raises(ValueError, match="n_episodes"):
        run_scripted(jax.random.PRNGKey(0), 2.5)
    with pytest.raises(ValueError, match="batch of n_episodes = 3"):
        run_scripted(jax.random.PRNGKey(0), 3, params=jittered_params(jax.random.PRNGKey(1), 2, 0.001))


@pytest.mark.slow
def test_scripted_200_episodes():
    ok = np.asarray(run_scripted(jax.random.PRNGKey(0), 200, 0.003))
    assert ok.mean() >= 0.95, ok.mean()


@pytest.mark.slow
def test_float32_scripted_run():
    code = ("import jax, numpy as np;"
            "from softpeg_jax.envs.scripted import run_scripted;"
            "ok = np.asarray(run_scripted(jax.random.PRNGKey(0), 4, 0.003));"
            "assert jax.numpy.zeros(1).dtype == np.float32;"
            "print('OK32', ok.mean())")
    env = dict(os.environ, JAX_ENABLE_X64="0")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "OK32 1.0" in r.stdout


def test_scripted_graph_at_the_robots_5_hz():
    """At 5 Hz (the robot's rate; 100 physics substeps of 2 ms per control step) the
    rate-scaled designed and scripted controllers still assemble the peg first try with
    the robot's learned horizons T = 10 / 10 / 15 (fit / align / insertion)."""
    from softpeg_jax.envs.skill_graph import graph_horizons
    from softpeg_jax.robot.sim import env_for

    cfg = env_for(5.0).config
    assert cfg.control_hz == 5.0 and cfg.substeps == 100
    hor = graph_horizons(5.0, (10, 10, 15))
    ok, res = run_scripted(jax.random.PRNGKey(2), 2, 0.003, config=cfg, horizons=hor, return_result=True)
    assert np.all(np.asarray(ok)) and np.all(np.asarray(res.attempts) == 1)
    np.testing.assert_array_equal(np.asarray(res.insert_step), [sum(hor)] * 2)
    # every node ended inside its transition and the next pre-condition
    np.testing.assert_array_equal(np.asarray(res.stage_finishes), np.ones((2, 5)))


def test_scripted_controllers_scale_with_the_control_period():
    import jax.numpy as jnp

    from softpeg_jax.envs.scripted import SCRIPTED, scripted_controllers

    o = jnp.array([-0.010, 0.0, -0.05, 0.0, 0.0, 0.0])
    slow = scripted_controllers(0.2, (20, 6, 10, 10, 15))
    for name in ("fit", "align", "insertion"):
        np.testing.assert_allclose(np.asarray(slow[name](o)), 0.25 * np.asarray(SCRIPTED[name](o)), rtol=1e-12)
    # contact descends 6 mm over its horizon at any rate
    assert float(SCRIPTED["contact"](o)[1]) == -0.02
    assert float(slow["contact"](o)[1]) * 6 * 0.2 == pytest.approx(-0.006)
    assert float(scripted_controllers(0.01, (100, 30, 15, 10, 10))["contact"](o)[1]) == pytest.approx(-0.02)
    with pytest.raises(ValueError, match="dt"):
        scripted_controllers(0.0)
