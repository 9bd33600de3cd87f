"""Cart-pole swing-up with the generic PILCO learner; the cart-pole is a pure JAX function,
so each trial (improve, act for T steps, add the data) is one jitted program.

State x = [x (m), ẋ (m/s), θ̇ (rad/s), θ (rad)], θ = 0 hanging down, θ = π
upright; action u = force on the cart (N), |u| <= 10. Dynamics (MATLAB
PILCO's cart-pole: cart 0.5 kg, pole 0.5 kg, length 0.5 m, friction 0.1,
g = 9.82), zero-order hold, dt = 0.1 s, horizon 4 s (T = 40), 10 RBF basis
functions. The GP and the policy see [x, ẋ, θ̇, sin θ, cos θ]; the reward is
of the squared distance of the pole's tip to upright above x = 0,
(x + l sin θ)² + l² (cos θ + 1)², width 0.25 m (a full weight matrix W on z).

The dynamics GP is FITC with 200 inducing inputs drawn from the data (the
exact GP while there are at most 200 transitions, i.e. the first 5 learning
trials); the policy search is L-BFGS (optax, zoom line search), 150 iterations a
trial, warm-started from the previous trial's policy, as MATLAB PILCO's conjugate
gradients with 150 line searches (``--optimiser adam --opt-steps 300``: the
earlier Adam search, which solves far fewer seeds; examples/README.md).

Solved: |θ − π| < 0.2 rad (mod 2π) and |x| < 0.2 m at every step of the last
second of the episode.

    python examples/cartpole.py [--trials 10] [--horizon 40] [--seed 0] [--seeds 1] [--gp fitc] [--inducing 200]
                                [--optimiser lbfgs] [--opt-steps 150]

``--seeds K`` runs K independent sessions (seeds seed..seed+K−1) vmapped: each
learning trial of all K is one jitted call.
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from softpeg_jax.cli import positive_int  # noqa: E402
from softpeg_jax.gp import GPFitConfig, SparseGPConfig, TrigInputs  # noqa: E402
from softpeg_jax.pilco import (  # noqa: E402
    LearnerConfig, PolicyOptConfig, RestartDistribution, Task, make_jax_trial, make_learner, trials_to_solve,
)

DT, U_MAX, L = 0.1, 10.0, 0.5
GP, N_INDUCING = "fitc", 200  # as MATLAB PILCO's cart-pole (FITC, 300 inducing inputs there)
MC, MP, B, G = 0.5, 0.5, 0.1, 9.82


def dynamics(z, f):
    x, dx, dth, th = z
    s, c = jnp.sin(th), jnp.cos(th)
    ddx = (2 * MP * L * dth**2 * s + 3 * MP * G * s * c + 4 * f - 4 * B * dx) / (4 * (MC + MP) - 3 * MP * c**2)
    ddth = (-3 * MP * L * dth**2 * s * c - 6 * (MC + MP) * G * s - 6 * (f - B * dx) * c) / (
        4 * L * (MC + MP) - 3 * MP * L * c**2)
    return jnp.array([dx, ddx, ddth, dth])


def step(z, u, key):
    """One control step: RK4 with 10 substeps, then observation noise (std 0.01)."""
    h = DT / 10

    def rk4(z, _):
        k1 = dynamics(z, u[0])
        k2 = dynamics(z + h / 2 * k1, u[0])
        k3 = dynamics(z + h / 2 * k2, u[0])
        k4 = dynamics(z + h * k3, u[0])
        return z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None

    z, _ = jax.lax.scan(rk4, z, None, length=10)
    return z + 0.01 * jax.random.normal(key, (4,), z.dtype)


def reset(key):
    return 0.1 * jax.random.normal(key, (4,))  # x0 ~ N(0, 0.01 I)


def solved(states, last=10, tol=0.2):
    states = np.asarray(states)
    err = np.abs(np.angle(np.exp(1j * (states[-last:, 3] - np.pi))))
    return bool(np.all(err < tol) and np.all(np.abs(states[-last:, 0]) < tol))


def make(horizon=40, trials=10, n_basis=10, gp_steps=100, opt_steps=150, opt_restarts=1, optimiser="lbfgs",
         learning_rate=0.05, gp_optimiser="adam", gp_restarts=2, width=0.25, centre_cov=0.1, policy_ls=1.0,
         sparse=GP, n_inducing=N_INDUCING):
    """The learner and the task; ``sparse``: None/"exact" (exact GP), 'vfe' or 'fitc' with
    ``n_inducing`` inducing inputs (exact while the valid rows are at most that many)."""
    sparse = None if sparse in (None, "none", "exact") else SparseGPConfig(sparse, n_inducing)
    config = LearnerConfig(
        state_dim=4, action_dim=1, horizon=horizon, max_rollouts=trials + 1, u_max=(U_MAX,), n_basis=n_basis,
        inputs=TrigInputs(4, angle_idx=(3,), gp_idx=(0, 1, 2, 4, 5), policy_idx=(0, 1, 2, 4, 5)),
        gp=GPFitConfig(n_restarts=gp_restarts, n_steps=gp_steps, optimiser=gp_optimiser, sparse=sparse),
        opt=PolicyOptConfig(n_steps=opt_steps, n_restarts=opt_restarts, learning_rate=learning_rate,
                            optimiser=optimiser))
    # z = [x, ẋ, θ̇, θ, sin θ, cos θ]; tip − target = (x + l sin θ, −l (cos θ + 1))
    W = np.zeros((6, 6))
    W[0, 0], W[0, 4], W[4, 0], W[4, 4], W[5, 5] = 1.0, L, L, L**2, L**2
    task = Task(m0=jnp.zeros(4), s0=0.01 * jnp.eye(4), target=jnp.array([0.0, 0, 0, 0, 0, -1.0]),
                weights=jnp.asarray(W / width**2),
                restarts=RestartDistribution(centre_cov=centre_cov * jnp.eye(5),
                                             lengthscales=policy_ls * jnp.ones(5)))
    return make_learner(config), task


def main(trials=10, horizon=40, seed=0, seeds=1, verbose=True, **sizes):
    """Run ``seeds`` independent learning sessions (seeds ``seed .. seed+seeds-1``), vmapped:
    each learning trial of all sessions is one jitted call.

    Returns a list (one dict per learning trial) with per-session arrays (seeds,):
    predicted, real, solved, and the trial's wall time in s (all sessions together).
    """
    if isinstance(seeds, bool) or int(seeds) != seeds or seeds < 1:
        raise ValueError(f"seeds must be an int >= 1, got {seeds!r}")
    if isinstance(trials, bool) or int(trials) != trials or trials < 1:
        raise ValueError(f"trials must be an int >= 1, got {trials!r}")
    learner, task = make(horizon, trials, **sizes)
    jt = make_jax_trial(learner, reset, step)
    keys = jnp.stack([jax.random.PRNGKey(seed + i) for i in range(seeds)])
    keys = jax.vmap(lambda k: jax.random.split(k, 3))(keys)  # per session: loop key, init key, random-trial key

    def first(k0, k1):
        return jt.random_trial(learner.init(k0, task), k1)[0]

    state = jax.jit(jax.vmap(first))(keys[:, 1], keys[:, 2])
    key = keys[:, 0]
    learn = jax.jit(jax.vmap(jt.learn_trial, in_axes=(0, None, 0)))
    ret_fn = jax.jit(jax.vmap(learner.episode_return, in_axes=(0, None)))
    split = jax.vmap(jax.random.split)
    log = []
    for trial in range(1, trials + 1):
        key, k = (a[:, 0] for a in jnp.split(split(key), 2, axis=1))
        t0 = time.perf_counter()
        state, info, states, _ = jax.block_until_ready(learn(state, task, k))
        seconds = time.perf_counter() - t0
        real = np.asarray(ret_fn(states, task))
        ok = np.array([solved(s) for s in np.asarray(states)])
        log.append(dict(trial=trial, predicted=np.asarray(info.predicted_return), real=real, solved=ok,
                        seconds=seconds))
        if verbose:
            print(f"trial {trial:2d}  solved {int(ok.sum())}/{seeds}  " + " ".join("S" if o else "." for o in ok)
                  + f"  real mean {real.mean():6.2f} max {real.max():6.2f}  predicted mean "
                  f"{log[-1]['predicted'].mean():6.2f}  trial {seconds:6.1f} s", flush=True)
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
    p.add_argument("--gp", choices=("exact", "vfe", "fitc"), default=GP,
                   help=f"dynamics GP (default {GP}; vfe/fitc: sparse, --inducing M inputs)")
    p.add_argument("--inducing", type=positive_int, default=N_INDUCING, help="inducing inputs of a sparse GP")
    p.add_argument("--optimiser", choices=("lbfgs", "adam"), default="lbfgs",
                   help="policy search (default lbfgs; adam: learning rate 0.05)")
    p.add_argument("--opt-steps", type=positive_int, default=150, help="policy search iterations a trial")
    a = p.parse_args()
    log = main(a.trials, a.horizon, a.seed, a.seeds, sparse=None if a.gp == "exact" else a.gp,
               n_inducing=a.inducing, optimiser=a.optimiser, opt_steps=a.opt_steps)
    rows = summary(log, a.seed)
    for r in rows:
        print(f"seed {r['seed']}: first solved at learning trial {r['first']} (after 1 random trial), "
              f"solved in every later trial: {r['stays']}")
    print(f"solved within {a.trials} learning trials: {sum(r['first'] is not None for r in rows)}/{a.seeds}; "
          f"wall per learning trial {np.mean([r['seconds'] for r in log[1:]] or [log[0]['seconds']]):.1f} s "
          f"({a.seeds} sessions, first trial {log[0]['seconds']:.1f} s with compilation)")
