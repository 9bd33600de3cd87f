"""Primitives end when their job is done: the stop rule of training episodes,
evaluation, the skill graph and ``env.run_primitive``.

Fit commanded at its action bound (+40 mm/s) without a stop drops the tip
into the slot at about step 7 and then drives the arm on over the pinned tip,
winding the wrist until it lifts the tip back out (z > 0 at T, no success).
With the stop rule, the step after the tip is in the hole over the axis the
command is zero and the peg stays in.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softpeg_jax.envs import PRIMITIVES, default_params, make_peg_env
from softpeg_jax.envs import primitives as P
from softpeg_jax.trainer.episodes import EpisodeGroup, chain_episode, run_episodes

FIT = PRIMITIVES["fit"]


def test_done_is_success_for_the_stopping_primitives_only():
    fitted = jnp.array([0.0004, -0.0016, -0.075, 0.0, 0.0, 0.0])
    hovering = fitted.at[1].set(0.0004)
    assert bool(P.done(FIT, fitted)) and not bool(P.done(FIT, hovering))
    touching = jnp.array([-0.010, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert bool(P.success(PRIMITIVES["contact"], touching))
    assert not bool(P.done(PRIMITIVES["contact"], touching))  # its pre-load is not done at the touch
    assert [n for n in P.ORDER if PRIMITIVES[n].stops_when_done] == list(P.LEARNED)
    with pytest.raises(ValueError, match="stops_when_done"):
        dataclasses.replace(FIT, stops_when_done=1)


def test_hold_while_done_holds_at_the_steps_the_condition_holds():
    u = jnp.array([0.04, 0.01])
    out = []
    for done_now in (False, True, False, True):  # met, then the state settles out again, then met again
        held, a = P.hold_while_done(done_now, u)
        out.append((bool(held), np.asarray(a).tolist()))
    assert out == [(False, [0.04, 0.01]), (True, [0.0, 0.0]), (False, [0.04, 0.01]), (True, [0.0, 0.0])]
    # batched: (B,) flags with (B, F) actions
    h, a = P.hold_while_done(jnp.array([True, False, True]), jnp.ones((3, 1)))
    assert h.tolist() == [True, False, True] and a[:, 0].tolist() == [0.0, 1.0, 0.0]


def test_align_that_settles_out_of_its_tolerance_acts_again_and_ends_inside():
    """Held at the edge of its 0.02 rad tolerance, align's peg settles back out
    under the wrist's spring; the controller gets the step back and the run ends
    inside the tolerance (16 direct starts, a constant -20 mm/s push, 20 Hz)."""
    align = PRIMITIVES["align"]
    env = make_peg_env()
    params = default_params()
    u = jnp.array([-0.02, 0.0])

    def run(key):
        _, obs, acts = env.run_primitive(env.reset_to(key, params, "align"), params, "align", lambda o: u)
        return obs, acts

    obs, acts = map(np.asarray, jax.jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(0), 16)))
    done = np.asarray(P.done(align, obs[:, :-1]))  # (16, T) on the state before each step
    np.testing.assert_array_equal(acts[done], 0.0)
    np.testing.assert_array_equal(acts[~done], np.broadcast_to(np.asarray(u), acts[~done].shape))
    settled_out = done[:, :-1] & ~done[:, 1:]
    assert settled_out.any()  # some runs left the tolerance while held: the case the rule is for
    assert np.asarray(P.success(align, obs[:, -1])).all()


@pytest.fixture(scope="module")
def pushed():
    """Fit episodes from its direct reset at +40 mm/s (the bound), with the stop rule."""
    env = make_peg_env()
    params = default_params()
    plan = chain_episode(env, FIT.horizon, 1, (), (), "fit", jnp.zeros(()).dtype, (FIT,))

    def push(obs, key, _):
        u = jnp.full((1,), FIT.action_high[0], obs.dtype)
        return jnp.stack([u[0], 0.0 * u[0]]), u

    B = 4
    k_start, k_ep = jax.random.split(jax.random.PRNGKey(3))
    group = EpisodeGroup(plan, push, jax.random.split(k_start, B), jax.random.split(k_ep, B), (), None)
    run = jax.jit(lambda p: run_episodes(env, p, [group], with_steps=True)[0])
    _, obs, actions, _, (before, _) = run(params)
    return np.asarray(obs), np.asarray(actions), np.asarray(before)


def test_fit_at_the_action_bound_stops_in_the_hole(pushed):
    obs, actions, before = pushed  # (B, T+1, 6), (B, T, 1), (B, n_steps, 6)
    assert obs.shape == (4, FIT.horizon + 1, 6) and actions.shape == (4, FIT.horizon, 1)
    done = np.asarray(P.done(FIT, obs[:, :-1]))  # (B, T), on the state before each step (noise-free here)
    first = np.argmax(done, axis=1)
    assert done.any(axis=1).all() and (first > 2).all() and (first < FIT.horizon - 2).all()
    for b in range(4):
        np.testing.assert_array_equal(actions[b, :first[b], 0], FIT.action_high[0])  # pushed until done
        np.testing.assert_array_equal(actions[b, first[b]:, 0], 0.0)  # then held still
    end = obs[:, -1]
    assert np.asarray(P.success(FIT, end)).all()  # the peg stayed in the hole over the axis
    assert (end[:, 1] < -0.001).all()  # the pre-loaded spring pushed it on down while held


def test_run_primitive_follows_the_same_rule():
    env = make_peg_env()
    params = default_params()
    run = jax.jit(lambda k: env.run_primitive(env.reset_to(k, params, "fit"), params, "fit",
                                              lambda o: jnp.stack([0.04 + 0.0 * o[0], 0.0 * o[0]]))[1:])
    obs, acts = map(np.asarray, run(jax.random.PRNGKey(1)))
    first = int(np.argmax(np.asarray(P.done(FIT, obs[:-1]))))
    assert first > 0 and np.all(acts[first:] == 0.0) and np.all(acts[:first, 0] == 0.04)
    assert bool(P.success(FIT, obs[-1]))
