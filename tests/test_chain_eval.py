"""The sequential (skill-graph) evaluation: ``Trainer.run_chain`` and the chain rates.

A policy that commands nothing for fit leaves the peg 10 mm from the slot:
fit never succeeds, and align, which then starts untilted, meets its own
success condition (|α| < 0.02 rad) without doing anything. The per-primitive
rate must say so, and the chain rates must not count those runs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from softpeg_jax.envs import default_params
from softpeg_jax.pilco.train import TrainedPolicy
from softpeg_jax.policy import init_policy
from softpeg_jax.sweep import SweepConfig, _env, evaluate_policies, primitive_programs

SEQ = SweepConfig(primitives=("fit", "align"), variants=("low",), n_seeds=1, n_random_trials=1,
                  n_learning_trials=1, n_basis=2, gp_steps=2, opt_steps=2, eval_runs=3,
                  protocol="sequential")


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
    ev = evaluate_policies(SEQ, _env(), default_params(), policies, progress=lambda s: None)
    fit, align = ev["fit"]["low"], ev["align"]["low"]
    assert fit["chain"] == ["fit"] and align["chain"] == ["fit", "align"]
    assert fit["success_rate"] == 0.0  # nothing moves the peg towards the slot
    assert fit["chain_success_rate"] == fit["graph_success_rate"] == fit["success_rate"]
    assert align["success_rate"] == 1.0  # untilted all along: align's own condition holds
    assert align["chain_success_rate"] == 0.0 and align["graph_success_rate"] == 0.0


def test_run_chain_returns_the_end_of_every_primitive():
    """The evaluate program (``run_chain`` per run; same program as above, cached)
    returns (sessions, runs, stages, 6): fit's end, then align's."""
    progs = primitive_programs(SEQ, "align")
    pols = _idle_policies(SEQ)
    keys = {"low": jax.random.split(jax.random.PRNGKey(5), (1, SEQ.eval_runs))}
    prev = {"low": (pols["fit"]["low"],)}
    out = np.asarray(progs.evaluate({"low": pols["align"]["low"]}, default_params(), keys, prev)["low"])
    assert out.shape == (1, SEQ.eval_runs, 2, 6)
    # the fit stage ran with zero commands: the peg is still near the fit start (y ≈ -10 mm)
    np.testing.assert_allclose(out[0, :, 0, 0], -0.010, atol=0.002)
    # align's start is fit's end: align (zero commands too) moves y by well under a millimetre
    np.testing.assert_allclose(out[0, :, 1, 0], out[0, :, 0, 0], atol=1e-3)
