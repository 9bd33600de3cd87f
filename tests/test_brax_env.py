"""brax Env wrapper of the learned primitives: sizes, jit reset/step, reward,
and a short rollout through brax's training wrappers (vmap + auto-reset)."""

import numpy as np
import pytest
import jax
import jax.numpy as jnp
from brax.envs.wrappers import training

from softpeg_jax.envs import PRIMITIVES
from softpeg_jax.envs.brax_env import PegPrimitiveEnv


def test_sizes_and_validation():
    assert (PegPrimitiveEnv("fit").observation_size, PegPrimitiveEnv("fit").action_size) == (2, 1)
    assert (PegPrimitiveEnv("align").observation_size, PegPrimitiveEnv("align").action_size) == (2, 1)
    assert (PegPrimitiveEnv("insertion").observation_size, PegPrimitiveEnv("insertion").action_size) == (2, 2)
    full = PegPrimitiveEnv("align", "full")
    assert (full.observation_size, full.action_size, full.backend) == (6, 2, "mjx")
    with pytest.raises(ValueError, match="unknown primitive"):
        PegPrimitiveEnv("approach")
    with pytest.raises(ValueError, match="variant"):
        PegPrimitiveEnv("fit", "tiny")
    with pytest.raises(ValueError, match="horizon"):
        PegPrimitiveEnv("fit", horizon=2.7)  # was silently 2


@pytest.fixture(scope="module")
def rollout():
    env = training.wrap(PegPrimitiveEnv("fit", "low"), episode_length=PRIMITIVES["fit"].horizon)
    reset = jax.jit(env.reset)
    step = jax.jit(env.step)
    n, t = 2, 17  # run past one episode to exercise auto-reset
    st = reset(jax.random.split(jax.random.PRNGKey(0), n))
    first = st
    rewards, dones, ys, held, metrics = [], [], [], [], []
    for _ in range(t):
        st = step(st, jnp.ones((n, 1)))  # full speed +y
        rewards.append(np.asarray(st.reward))
        dones.append(np.asarray(st.done))
        ys.append(np.asarray(st.obs[:, 0]))
        held.append(np.asarray(st.info["held"]))
        metrics.append({k: np.asarray(v) for k, v in st.metrics.items()})
    return first, np.array(rewards), np.array(dones), np.array(ys), np.array(held), metrics


def test_final_metrics_are_the_state_at_the_episode_end(rollout):
    """final_success / final_error are zero before the step that ends an episode and the
    step's success / error there, so their episode sums are the end state's."""
    *_, dones, _, _, metrics = rollout
    for t, m in enumerate(metrics):
        np.testing.assert_array_equal(m["final_success"], dones[t] * m["success"])
        np.testing.assert_array_equal(m["final_error"], dones[t] * m["important_error"])
    T = PRIMITIVES["fit"].horizon
    assert np.all(metrics[T - 1]["final_success"] == 1.0)  # full speed +y fits the peg
    assert all(np.all(m["final_success"] == 0) and np.all(m["final_error"] == 0) for m in metrics[:T - 1])


def test_brax_rollout(rollout):
    first, rewards, dones, ys, held, _ = rollout
    assert first.obs.shape == (2, 2)
    assert np.all(np.isfinite(rewards)) and np.all((rewards >= 0) & (rewards <= 1))
    # moving +y at u_max drives the peg into the slot: reward rises from ~0
    assert rewards[0].max() < 0.01 and rewards.max() > 0.5
    assert np.all(dones[PRIMITIVES["fit"].horizon - 1] == 1.0)
    # auto-reset puts y back near the fit start after the episode ended
    assert np.all(ys[-1] < -0.005)
    # the stop rule: full speed +y drops the peg in over the slot, then the command is zero, so
    # y stays over the hole until the episode ends; the new episode after the auto-reset moves again
    T = PRIMITIVES["fit"].horizon
    assert held[:T].any(axis=0).all()
    first_held = held[:T].argmax(axis=0)
    for b in range(held.shape[1]):
        assert held[first_held[b]:T, b].all()
        assert np.ptp(ys[first_held[b]:T - 1, b]) < 5e-4  # (step T - 1 shows the auto-reset's start)
    assert not held[T:].any() and ys[-1].max() > ys[T].max()


def test_a_step_keeps_the_metrics_brax_wrappers_add():
    """brax's training wrappers add metrics of their own (EvalWrapper: "reward") and
    scan over steps: a step must return every metric it was given."""
    env = PegPrimitiveEnv("fit", "low")
    st = env.reset(jax.random.PRNGKey(0))
    st.metrics["reward"] = st.reward
    out = jax.jit(env.step)(st, jnp.zeros((1,)))
    assert set(out.metrics) == {"reward", "important_error", "success", "final_error", "final_success"}


def test_shaped_reward_adds_the_scaled_error():
    env = PegPrimitiveEnv("fit", "low")
    shaped = PegPrimitiveEnv("fit", "low", reward="shaped")
    assert shaped.error_scale == pytest.approx(0.01003)  # fit's mean start, 10 mm from the axis
    key = jax.random.PRNGKey(1)
    a = jax.jit(env.step)(env.reset(key), jnp.ones((1,)))
    b = jax.jit(shaped.step)(shaped.reset(key), jnp.ones((1,)))
    np.testing.assert_allclose(b.reward, a.reward - a.metrics["important_error"] / 0.01003, rtol=1e-12)
    with pytest.raises(ValueError, match="unknown reward"):
        PegPrimitiveEnv("fit", reward="dense")
