"""Pendulum swing-up with the generic PILCO learner; the pendulum is simulated in numpy.

State x = [θ̇ (rad/s), θ (rad)], θ = 0 hanging down, θ = π upright; action u =
torque (N m), |u| <= 2.5. Dynamics (Deisenroth's pendulum: mass 1 kg, length
1 m, friction 0.01): (m l²/3) θ̈ = u − b θ̇ − (m g l / 2) sin θ, zero-order hold,
dt = 0.1 s. The GP and the policy see [θ̇, sin θ, cos θ] (exact moments);
the reward is of the tip's distance to upright: z_d = (sin θ, cos θ) = (0, −1),
W = diag(4, 4) on them (width 0.5 m).

Solved: |θ − π| < 0.2 rad (mod 2π) at every step of the last second of the
episode (the last 10 of T steps).

    python examples/pendulum_swingup.py [--trials 10] [--horizon 40] [--seed 0] [--seeds 1]
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from softpeg_jax.cli import positive_int  # noqa: E402
from softpeg_jax.gp import GPFitConfig, TrigInputs  # noqa: E402
from softpeg_jax.pilco import (  # noqa: E402
    LearnerConfig, PolicyOptConfig, RestartDistribution, Task, make_learner, trials_to_solve)

DT, U_MAX = 0.1, 2.5


class Pendulum:
    """numpy pendulum; ``reset() -> x``, ``step(u) -> x``."""

    def __init__(self, rng, m=1.0, l=1.0, b=0.01, g=9.81, noise_std=0.01):
        self.rng, self.m, self.l, self.b, self.g, self.noise_std = rng, m, l, b, g, noise_std

    def reset(self):
        self.x = np.array([0.0, 0.0]) + 0.1 * self.rng.standard_normal(2)  # x0 ~ N(0, 0.01 I)
        return self.x.copy()

    def _f(self, x, u):
        dth, th = x
        ddth = (u - self.b * dth - 0.5 * self.m * self.g * self.l * np.sin(th)) / (self.m * self.l**2 / 3)
        return np.array([ddth, dth])

    def step(self, u):
        u = float(np.clip(np.ravel(u)[0], -U_MAX, U_MAX))
        h = DT / 10
        for _ in range(10):  # RK4 substeps
            k1 = self._f(self.x, u)
            k2 = self._f(self.x + h / 2 * k1, u)
            k3 = self._f(self.x + h / 2 * k2, u)
            k4 = self._f(self.x + h * k3, u)
            self.x = self.x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return self.x + self.noise_std * self.rng.standard_normal(2)


def solved(states, last=10, tol=0.2):
    err = np.abs(np.angle(np.exp(1j * (states[-last:, 1] - np.pi))))
    return bool(np.all(err < tol))


def make(horizon=40, trials=10, n_basis=10, gp_steps=100, opt_steps=100, opt_restarts=2):
    config = LearnerConfig(
        state_dim=2, action_dim=1, horizon=horizon, max_rollouts=trials + 1, u_max=(U_MAX,), n_basis=n_basis,
        inputs=TrigInputs(2, angle_idx=(1,), gp_idx=(0, 2, 3), policy_idx=(0, 2, 3)),
        gp=GPFitConfig(n_restarts=2, n_steps=gp_steps),
        opt=PolicyOptConfig(n_steps=opt_steps, n_restarts=opt_restarts, learning_rate=0.05))
    task = Task(m0=jnp.zeros(2), s0=0.01 * jnp.eye(2), target=jnp.array([0.0, 0.0, 0.0, -1.0]),
                weights=jnp.array([0.0, 0.0, 4.0, 4.0]),
                # the start is narrow: restarts spread their centres and fix the lengthscales
                restarts=RestartDistribution(centre_cov=0.1 * jnp.eye(3), lengthscales=jnp.array([1.0, 0.7, 0.7])))
    return make_learner(config), task


def rollouts(learner, state, envs, random=False, act=None):
    """One episode of every pendulum in lockstep (session i's policy drives ``envs[i]``).

    ``act``: the jitted vmapped ``learner.act``, one call per step for all sessions.
    Returns (states (K, T+1, 2), actions (K, T, 1)) numpy arrays.
    """
    xs = np.stack([env.reset() for env in envs])
    states, actions = [xs], []
    for _ in range(learner.config.horizon):
        if random:
            us = np.stack([env.rng.uniform(-U_MAX, U_MAX, 1) for env in envs])
        else:
            us = np.asarray(act(state, jnp.asarray(xs)))
        xs = np.stack([env.step(u) for env, u in zip(envs, us)])
        states.append(xs)
        actions.append(us)
    return np.stack(states, 1), np.stack(actions, 1)


def main(trials=10, horizon=40, seed=0, seeds=1, verbose=True, **sizes):
    """Run ``seeds`` independent learning sessions (seeds ``seed .. seed+seeds-1``):
    each improvement of all sessions is one jitted, vmapped call; the numpy
    pendulums step in lockstep, one vmapped policy call per step.

    Returns a list (one dict per learning trial) with per-session arrays (seeds,):
    predicted, real, solved, and the improvement's wall time in s (all sessions together).
    """
    if isinstance(seeds, bool) or int(seeds) != seeds or seeds < 1:
        raise ValueError(f"seeds must be an int >= 1, got {seeds!r}")
    if isinstance(trials, bool) or int(trials) != trials or trials < 1:
        raise ValueError(f"trials must be an int >= 1, got {trials!r}")
    learner, task = make(horizon, trials, **sizes)
    envs = [Pendulum(np.random.default_rng(seed + i)) for i in range(seeds)]
    keys = jnp.stack([jax.random.PRNGKey(seed + i) for i in range(seeds)])
    state = jax.vmap(learner.init, in_axes=(0, None))(keys, task)
    act = jax.jit(jax.vmap(learner.act))
    improve = jax.jit(jax.vmap(learner.improve, in_axes=(0, None)))
    add = jax.jit(jax.vmap(learner.add_rollout))
    ret_fn = jax.jit(jax.vmap(learner.episode_return, in_axes=(0, None)))
    state = add(state, *rollouts(learner, state, envs, random=True))
    log = []
    for trial in range(1, trials + 1):
        t0 = time.perf_counter()
        state, info = jax.block_until_ready(improve(state, task))
        seconds = time.perf_counter() - t0
        states, actions = rollouts(learner, state, envs, act=act)
        state = add(state, states, actions)
        real = np.asarray(ret_fn(states, task))
        ok = np.array([solved(s) for s in states])
        log.append(dict(trial=trial, predicted=np.asarray(info.predicted_return), real=real, solved=ok,
                        seconds=seconds))
        if verbose:
            print(f"trial {trial:2d}  solved {int(ok.sum())}/{seeds}  " + " ".join("S" if o else "." for o in ok)
                  + f"  real mean {real.mean():6.2f} max {real.max():6.2f}  predicted mean "
                  f"{log[-1]['predicted'].mean():6.2f}  improve {seconds:6.1f} s", flush=True)
    return log


def summary(log, seed=0):
    """Per session: the first learning trial solved and whether every later trial is solved too."""
    solved = np.stack([r["solved"] for r in log])  # (trials, seeds)
    return [dict(seed=seed + i, first=first, stays=stays, real=[float(r["real"][i]) for r in log])
            for i, (first, stays) in enumerate(trials_to_solve(solved))]


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=positive_int, default=10)
    p.add_argument("--horizon", type=positive_int, default=40)
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--seeds", type=positive_int, default=1, help="independent sessions, vmapped in one call")
    a = p.parse_args()
    log = main(a.trials, a.horizon, a.seed, a.seeds)
    rows = summary(log, a.seed)
    for r in rows:
        print(f"seed {r['seed']}: first solved at learning trial {r['first']} (after 1 random trial), "
              f"solved in every later trial: {r['stays']}")
    print(f"solved within {a.trials} learning trials: {sum(r['first'] is not None for r in rows)}/{a.seeds}; "
          f"improve per learning trial {np.mean([r['seconds'] for r in log[1:]] or [log[0]['seconds']]):.1f} s "
          f"({a.seeds} sessions, first {log[0]['seconds']:.1f} s with compilation)")
