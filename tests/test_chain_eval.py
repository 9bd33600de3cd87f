"""The sequential (skill-graph) evaluation: ``Trainer.runs.run_chain`` and the chain rates.

A policy that commands nothing for fit leaves the peg 10 mm from the slot:
fit never succeeds, and align, which then starts untilted, meets its own
success condition (|α| < 0.02 rad) without doing anything, but 10 mm outside
its operating range (|y| <= 3 mm from the hole): that is its error condition,
so it has not succeeded either, and the chain rates must not count those runs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from softpeg_jax.envs import PRIMITIVES, default_params
from softpeg_jax.envs import primitives as P
from softpeg_jax.trainer.trained import TrainedPolicy
from softpeg_jax.policy import init_policy
from softpeg_jax.sweep import SweepConfig, sweep_training, evaluate_policies, primitive_programs
from softpeg_jax.sweep.programs import sweep_env

SEQ = SweepConfig(primitives=("fit", "align"), variants=("low",), n_seeds=1, eval_runs=3, protocol="sequential",
    train=sweep_training(n_random_trials=1, n_learning_trials=1, n_basis=2, gp_steps=2, opt_steps=2))


def _idle_policies(config):
    """One session per primitive whose RBF policy outputs exactly zero (targets 0)."""
    out = {}
    for p in config.primitives:
        tc = config.train_config(p, "low")
        spec = tc.policy_spec
        D = spec.state_dim
        params = init_policy(jax.random.PRNGKey(0), spec, jnp.zeros(D), jnp.eye(D))
        params = params._replace(targets=jnp.zeros_like(params.targets))
        pol = TrainedPolicy(params, jnp.zeros(D), jnp.ones(D))
        out[p] = {"low": jax.tree_util.tree_map(lambda x: x[None], pol)}
    return out


def test_chain_rates_do_not_count_runs_whose_earlier_primitive_failed():
    policies = _idle_policies(SEQ)
    ev = evaluate_policies(SEQ, sweep_env(SEQ), default_params(), policies, progress=lambda s: None)
    fit, align = ev["fit"]["low"], ev["align"]["low"]
    assert fit["chain"] == ["fit"] and align["chain"] == ["fit", "align"]
    assert fit["success_rate"] == 0.0  # nothing moves the peg towards the slot
    assert fit["chain_success_rate"] == fit["graph_success_rate"] == fit["success_rate"]
    assert fit["left_range_rate"] == 0.0  # fit's range covers its start: no error, just no success
    # untilted all along (align's success condition holds), but never in its operating range
    assert align["left_range_rate"] == 1.0 and align["success_rate"] == 0.0
    assert align["chain_success_rate"] == 0.0 and align["graph_success_rate"] == 0.0


def test_run_chain_returns_the_end_of_every_primitive():
    """The evaluate program (``run_chain`` per run; same program as above, cached)
    returns (sessions, runs, stages, 6): fit's end, then align's; and per stage whether it
    met its error condition on the way (sessions, runs, stages)."""
    progs = primitive_programs(SEQ, "align")
    pols = _idle_policies(SEQ)
    keys = {"low": jax.random.split(jax.random.PRNGKey(5), (1, SEQ.eval_runs))}
    prev = {"low": (pols["fit"]["low"],)}
    out, left = map(np.asarray, progs.evaluate({"low": pols["align"]["low"]}, default_params(), keys, prev)["low"])
    assert out.shape == (1, SEQ.eval_runs, 2, 6) and left.shape == (1, SEQ.eval_runs, 2)
    assert left[..., 0].tolist() == [[False] * SEQ.eval_runs] and np.all(left[..., 1])
    # the fit stage ran with zero commands: the peg is still near the fit start (y ≈ -10 mm)
    np.testing.assert_allclose(out[0, :, 0, 0], -0.010, atol=0.002)
    # align's start is fit's end: align (zero commands too) moves y by well under a millimetre
    np.testing.assert_allclose(out[0, :, 1, 0], out[0, :, 0, 0], atol=1e-3)


def _per_stage_reference(env, params, tc_prev, pol_prev, tc, pol, key):
    """``run_chain`` written the plain way: a settled reset, then one scan per
    primitive (the key use ``Trainer.runs.run_chain`` documents)."""
    from softpeg_jax.trainer.trained import policy_controller

    def stage(state, ctrl, k_stage, T, split, spec):
        def body(carry, _):
            s, k, stopped = carry
            ks = jax.random.split(k, split)
            obs = env.observe(s, params, ks[1])
            # the stop rule: zero command from the first step whose noise-free start meets success
            stopped = stopped | P.success(spec, env.observe(s, params))
            action = jnp.where(stopped, 0.0, ctrl(obs)[0])
            return (env.step(s, action, params), ks[0], stopped), obs

        (state, k_last, _), obs = jax.lax.scan(body, (state, k_stage, jnp.zeros((), bool)), None, length=T)
        return state, k_last, obs

    def ctrl_of(c, p):
        return policy_controller(c.policy_spec, c.dims, jnp.asarray(c.spec.default_action), p)

    k_start, k_ep = jax.random.split(key)
    k_reset, k = jax.random.split(k_start)
    state = env.reset_to(k_reset, params, "fit")
    k, k_stage = jax.random.split(k)
    state, _, obs_fit = stage(state, ctrl_of(tc_prev, pol_prev), k_stage, tc_prev.T, 2, tc_prev.spec)
    end_fit = env.observe(state, params, jax.random.fold_in(k_stage, 1))
    state, k_last, obs = stage(state, ctrl_of(tc, pol), k_ep, tc.T, 3, tc.spec)
    end = env.observe(state, params, jax.random.fold_in(k_last, 1))
    # the error condition, checked before every step and after the last of each stage
    left = [jnp.any(P.error(PRIMITIVES[c.primitive], jnp.concatenate([o, e[None]])))
            for c, o, e in ((tc_prev, obs_fit, end_fit), (tc, obs, end))]
    return jnp.stack([end_fit, end]), jnp.stack(left)


def test_one_scan_episode_matches_the_per_stage_loops():
    """The trainer runs settling, fit and align as one scan with one MJX step in
    it; a per-stage reference (settled reset, a scan per primitive) must agree."""
    env = sweep_env(SEQ)
    params = default_params().replace(obs_noise=jnp.full(6, 2e-4))  # every observation key matters
    tc_fit, tc = SEQ.train_config("fit", "low"), SEQ.train_config("align", "low")
    assert env.settle_steps == 1  # settling is one zero-action control step here

    def moving(c, seed):  # an RBF policy that commands non-zero actions
        D = c.policy_spec.state_dim
        p = init_policy(jax.random.PRNGKey(seed), c.policy_spec, jnp.zeros(D), jnp.eye(D))
        return TrainedPolicy(p._replace(targets=0.8 * jnp.ones_like(p.targets)), jnp.zeros(D),
                             0.01 * jnp.ones(D))

    pol_fit, pol = moving(tc_fit, 1), moving(tc, 2)
    keys = jax.random.split(jax.random.PRNGKey(9), SEQ.eval_runs)
    ref, ref_left = jax.jit(jax.vmap(lambda k: _per_stage_reference(env, params, tc_fit, pol_fit, tc, pol, k)))(keys)
    progs = primitive_programs(SEQ, "align")
    batch = lambda t: jax.tree_util.tree_map(lambda x: x[None], t)  # noqa: E731 (one session)
    out, left = progs.evaluate({"low": batch(pol)}, params, {"low": keys[None]},
                               {"low": (batch(pol_fit),)})["low"]
    assert float(jnp.max(jnp.abs(ref[:, 1, :2] - ref[:, 0, :2]))) > 1e-4  # align's policy moved the peg
    np.testing.assert_allclose(np.asarray(out[0]), np.asarray(ref), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(left[0]), np.asarray(ref_left))
