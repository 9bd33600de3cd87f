"""The sequential protocol plans from the starts a session observed, the direct one
from the primitive's direct-reset Gaussian (eager, no MJX program is compiled)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softpeg_jax.envs import PRIMITIVES
from softpeg_jax.pilco.data import Buffer, observed_start, start_gaussian
from softpeg_jax.trainer.train import TrainConfig, make_train
from softpeg_jax.trainer.config import START_STD_FLOOR


@pytest.fixture(scope="module")
def trainers():
    kw = dict(primitive="align", variant="full", n_random_trials=1, n_learning_trials=2)
    direct = make_train(TrainConfig(start="direct", **kw))
    return direct, make_train(TrainConfig(start="sequential", **kw), direct.env)


def _session_with_starts(trainer, starts):
    """A session whose first len(starts) episodes began at ``starts`` (K, D)."""
    T = trainer.config.T
    session, _ = trainer.stages.new_session(jax.random.PRNGKey(0))
    inputs, mask = session.inputs, session.mask
    rng = np.random.default_rng(0)
    for k, x0 in enumerate(starts):
        rows = jnp.asarray(rng.normal(size=(T, inputs.shape[1])) * 1e-3)
        inputs = inputs.at[k * T:(k + 1) * T].set(rows).at[k * T, :len(x0)].set(jnp.asarray(x0))
        mask = mask.at[k * T:(k + 1) * T].set(True)
    return session._replace(inputs=inputs, mask=mask, trial=jnp.asarray(len(starts), jnp.int32))


def test_a_sequential_session_plans_from_its_observed_starts(trainers):
    """align's episodes began 2 mm and 3 mm off the direct reset's y and at other tilts
    (where a learned fit left the peg): PILCO's start Gaussian is theirs, not the spec's."""
    direct, seq = trainers
    spec = PRIMITIVES["align"]
    base = np.asarray(spec.init_mean)
    starts = np.stack([base + [0.002, 0.0, -0.05, 0, 0, 0], base + [0.003, 0.0, -0.09, 0, 0, 0]])
    m0, s0 = seq.stages.start_distribution(_session_with_starts(seq, starts))
    np.testing.assert_allclose(m0, starts.mean(0), atol=1e-15)
    np.testing.assert_allclose(np.sqrt(np.diag(s0))[[0, 2]], starts.std(0)[[0, 2]], rtol=1e-12)
    # dims that did not vary keep the floor: the direct reset's spread or START_STD_FLOOR
    floor = np.maximum(np.asarray(spec.init_std), np.asarray(START_STD_FLOOR))
    np.testing.assert_allclose(np.sqrt(np.diag(s0))[[1, 3, 4, 5]], floor[[1, 3, 4, 5]], rtol=1e-12)
    # the policy's normalisation is centred there too
    session = seq.stages.start_policy(_session_with_starts(seq, starts), jax.random.PRNGKey(1))
    np.testing.assert_allclose(session.policy.state_shift, starts.mean(0), atol=1e-15)
    # the direct protocol keeps the spec's distribution whatever the buffer holds
    dm0, ds0 = direct.stages.start_distribution(_session_with_starts(direct, starts))
    np.testing.assert_allclose(dm0, base)
    np.testing.assert_allclose(np.diag(ds0), np.asarray(spec.init_std) ** 2)
    # and a later trial's start enters as soon as it is recorded
    more = np.concatenate([starts, [base + [0.004, 0, -0.01, 0, 0, 0]]])
    m3, _ = seq.stages.start_distribution(_session_with_starts(seq, more))
    np.testing.assert_allclose(m3, more.mean(0), atol=1e-15)


def test_observed_start_skips_masked_and_unrecorded_rollouts():
    T, D = 3, 2
    inputs = jnp.zeros((4 * T, D + 1)).at[0, :D].set(jnp.array([1.0, 2.0])).at[T, :D].set(jnp.array([9.0, 9.0]))
    inputs = inputs.at[2 * T, :D].set(jnp.array([3.0, 4.0])).at[3 * T, :D].set(jnp.array([7.0, 7.0]))
    mask = jnp.ones(4 * T, bool).at[T].set(False)  # rollout 1's first transition was not finite
    m0, s0 = observed_start(Buffer(inputs, jnp.zeros((4 * T, D)), mask), T, 3, jnp.array([0.1, 0.1]))
    np.testing.assert_allclose(m0, [2.0, 3.0])  # rollouts 0 and 2 (3 is not recorded yet)
    np.testing.assert_allclose(np.diag(s0), [1.0, 1.0])
    m, s = start_gaussian(jnp.ones((2, D)), jnp.array([False, False]), jnp.array([0.5, 0.2]))
    np.testing.assert_allclose(m, [0.0, 0.0])
    np.testing.assert_allclose(np.diag(s), [0.25, 0.04])
