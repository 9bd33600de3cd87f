"""Model-free baselines: brax's PPO and SAC on one learned primitive of the MJX model.

The environment is :class:`~softpeg_jax.envs.brax_env.PegPrimitiveEnv`: the
PILCO sweep's start distribution (the direct protocol; or, with
``start='sequential'``, where a PILCO run's learned earlier primitives leave
the peg, :func:`sequential_start`), action bounds,
control rate, horizon T, stop rule, saturating reward and success condition;
the low variant observes the lower dimensional state, the full one all six
coordinates. brax evaluates the policy (deterministic, ``num_eval_envs``
episodes) ``num_evals`` times during training; each evaluation records

* ``steps``: environment steps taken so far (one step = one control period,
  1/control_hz s of robot time; a PILCO trial is T steps);
* ``wall_s``: seconds since training began, compilation included;
* ``success``: fraction of the evaluation episodes whose end state meets the
  primitive's success condition (``eval/episode_final_success``);
* ``error``: their mean important-state error at the end, SI units;
* ``reward``: their mean return (sum of the per-step saturating reward).

Networks and budgets are brax's, sized for a 15-step task (below). Trained
networks are written as brax's orbax checkpoints (one folder per evaluation,
named by its step) and restored with :func:`load_baseline_policy`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

from softpeg_jax.checks import check_count, check_real
from softpeg_jax.names import LEARNED

ALGOS = ("ppo", "sac")
VARIANTS = ("low", "full")
START_MODES = ("direct", "sequential")
REWARDS = ("saturating", "shaped")  # = envs.brax_env.REWARDS (tests/test_baseline.py checks)


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """One model-free baseline run (all seeds share it; serialised to ``config.json``).

    Attributes:
      algo: 'ppo' or 'sac' (``brax.training.agents``).
      primitive: 'fit' | 'align' | 'insertion'.
      variant: 'low' (the lower dimensional observation and action) or 'full'.
      steps: environment steps per seed (brax rounds up to whole training epochs).
      control_hz: control rate, Hz (paper: 20 in simulation, 5 on the robot).
      num_envs: environments stepped in parallel.
      num_evals: evaluations during training (the first before any training).
      num_eval_envs: episodes per evaluation.
      learning_rate: Adam step size of the networks.
      discounting: discount factor (a T = 10-15 step task: 0.97).
      start: 'direct' (the primitive's own start distribution) or 'sequential'
        (where ``start_run``'s learned earlier primitives leave the peg).
      start_run: a ``softpeg sweep`` run folder that learned the primitives
        before this one at this control rate (``start='sequential'`` only).
      start_variant: which of its variants' policies run first.
      reward: 'saturating' (PILCO's) or 'shaped' (the saturating one minus the
        important-state error over its size at the start; see
        :mod:`softpeg_jax.envs.brax_env`).
    """

    algo: str = "ppo"
    primitive: str = "fit"
    variant: str = "low"
    steps: int = 200_000
    control_hz: float = 20.0
    num_envs: int = 128
    num_evals: int = 11
    num_eval_envs: int = 64
    learning_rate: float = 3e-4
    discounting: float = 0.97
    start: str = "direct"
    start_run: str | None = None
    start_variant: str = "low"
    reward: str = "saturating"

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; expected one of {ALGOS}")
        if self.primitive not in LEARNED:
            raise ValueError(f"unknown primitive {self.primitive!r}; expected one of {LEARNED}")
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; expected one of {VARIANTS}")
        for name in ("steps", "num_envs", "num_eval_envs"):
            check_count(name, getattr(self, name))
        if check_count("num_evals", self.num_evals) < 2:
            raise ValueError(f"num_evals must be at least 2 (before and after training), got {self.num_evals}")
        check_real("control_hz", self.control_hz, low=0)
        check_real("learning_rate", self.learning_rate, low=0)
        if not 0.0 < self.discounting <= 1.0:
            raise ValueError(f"discounting must be in (0, 1], got {self.discounting}")
        if self.reward not in REWARDS:
            raise ValueError(f"unknown reward {self.reward!r}; expected one of {REWARDS}")
        if self.start not in START_MODES:
            raise ValueError(f"unknown start {self.start!r}; expected one of {START_MODES}")
        if self.start == "sequential":
            if self.primitive == LEARNED[0]:
                raise ValueError(f"{LEARNED[0]} is the first learned primitive: it has no sequential start")
            if not self.start_run:
                raise ValueError("start='sequential' needs start_run, a sweep run folder that learned "
                                 f"{', '.join(LEARNED[:LEARNED.index(self.primitive)])}")
        elif self.start_run is not None:
            raise ValueError("start_run is only read with start='sequential'")
        if self.algo == "ppo" and self.num_envs % _PPO_MINIBATCHES:
            raise ValueError(f"PPO's num_envs must be a multiple of its {_PPO_MINIBATCHES} "
                             f"minibatches, got {self.num_envs}")

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, doc: dict) -> "BaselineConfig":
        if not isinstance(doc, dict):
            raise ValueError(f"a baseline config must be a JSON object, got {doc!r}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(doc) - known
        if unknown:
            raise ValueError(f"unknown baseline settings {sorted(unknown)}")
        return cls(**doc)


# PPO: one unroll of T steps per environment per training step, in 4 minibatches of
# num_envs / 4 unrolls, 4 passes over each batch
_PPO_MINIBATCHES = 4
_PPO_UPDATES_PER_BATCH = 4
_PPO_ENTROPY_COST = 1e-2
# SAC: a replay buffer of the whole run, one gradient step of 256 transitions per 8
# environment steps (num_envs / 8 per step of all envs), 2048 random transitions first
_SAC_BATCH = 256
_SAC_STEPS_PER_UPDATE = 8
_SAC_MIN_REPLAY = 2048


@dataclasses.dataclass(frozen=True)
class BaselineCurve:
    """The evaluations of one seed's training (lists of equal length, one per evaluation)."""

    seed: int
    steps: list[int]
    wall_s: list[float]
    success: list[float]
    error: list[float]
    reward: list[float]

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def make_env(config: BaselineConfig):
    """The brax environment the baseline trains and evaluates on."""
    from softpeg_jax.envs.brax_env import PegPrimitiveEnv
    from softpeg_jax.sweep_config import peg_config_at

    env = PegPrimitiveEnv(config.primitive, config.variant, config=peg_config_at(config.control_hz),
                          reward=config.reward)
    if config.start == "sequential":
        env.start = sequential_start(env.peg, env.params, config.primitive, config.start_run,
                                     config.start_variant)
    return env


def sequential_start(peg, params, primitive: str, run_dir: str, variant: str = "low"):
    """``start(key) -> EnvState``: the sequential protocol's start of ``primitive``.

    From the first learned primitive's direct start, one session of the sweep
    run ``run_dir`` (drawn uniformly per episode) runs its learned policies of
    every earlier primitive for their T steps (noise-free observations, the
    stop rule), as the sweep's sequential training episodes do; the episode of
    ``primitive`` starts where they leave the peg. CheckpointError or ValueError
    naming the run if it did not learn them (at ``peg``'s control rate).
    """
    import jax
    import jax.numpy as jnp

    from softpeg_jax.deploy import restore_session_policies
    from softpeg_jax.envs.primitives import PRIMITIVES
    from softpeg_jax.trainer.trained import trained_controller

    earlier = LEARNED[:LEARNED.index(primitive)]
    if not earlier:
        raise ValueError(f"{primitive} is the first learned primitive: it has no sequential start")
    stages = []
    for q in earlier:
        tcfg, policies = restore_session_policies(run_dir, q, variant)
        if tcfg.env.control_hz != peg.config.control_hz:
            raise ValueError(f"run {run_dir} controls at {tcfg.env.control_hz:g} Hz, "
                             f"the baseline at {peg.config.control_hz:g} Hz")
        stages.append((q, tcfg, jax.tree.map(jnp.asarray, policies)))
    n_sessions = jax.tree.leaves(stages[0][2])[0].shape[0]

    def start(key):
        k_reset, k_session = jax.random.split(key)
        s = jax.random.randint(k_session, (), 0, n_sessions)
        es = peg.reset_to(k_reset, params, earlier[0])
        for q, tcfg, policies in stages:
            controller = trained_controller(tcfg, jax.tree.map(lambda a: a[s], policies))
            es, _, _ = peg.run_primitive(es, params, q, lambda o, c=controller: c(o)[0], horizon=tcfg.T)
        return peg.set_mode(es, PRIMITIVES[primitive].mode)

    return start


def train_baseline(config: BaselineConfig, seed: int, checkpoint_dir: str | None = None,
                   progress: Callable[[dict], None] | None = None, env=None):
    """Train one seed. Returns (curve, make_policy, params) as brax's ``train`` returns the
    last two; ``progress(row)`` is called after each evaluation with its row
    (``steps``, ``wall_s``, ``success``, ``error``, ``reward``, ``steps_per_s``).
    ``env``: :func:`make_env`'s environment of ``config`` (None: built here), so
    several seeds share one (a sequential start restores its run's policies once)."""
    import jax

    from softpeg_jax.baseline.compat import patch_brax_training

    patch_brax_training()
    env = make_env(config) if env is None else env
    T = env.horizon
    rows: list[dict] = []
    start = time.monotonic()
    last = [start, 0]

    def on_eval(step, metrics):
        now = time.monotonic()
        row = {"steps": int(step), "wall_s": now - start,
               "success": float(metrics["eval/episode_final_success"]),
               "error": float(metrics["eval/episode_final_error"]),
               "reward": float(metrics["eval/episode_reward"]),
               "steps_per_s": (int(step) - last[1]) / max(now - last[0], 1e-9)}
        last[:] = [now, int(step)]
        rows.append(row)
        if progress is not None:
            progress(row)

    common = dict(environment=env, num_timesteps=config.steps, episode_length=T, num_envs=config.num_envs,
                  num_evals=config.num_evals, num_eval_envs=config.num_eval_envs,
                  learning_rate=config.learning_rate, discounting=config.discounting,
                  normalize_observations=True, reward_scaling=1.0, seed=seed, progress_fn=on_eval)
    if config.algo == "ppo":
        from brax.training.agents.ppo import train as ppo

        make_policy, params, _ = ppo.train(
            **common, unroll_length=T, num_minibatches=_PPO_MINIBATCHES,
            batch_size=config.num_envs // _PPO_MINIBATCHES, num_updates_per_batch=_PPO_UPDATES_PER_BATCH,
            entropy_cost=_PPO_ENTROPY_COST, save_checkpoint_path=checkpoint_dir)
    else:
        from brax.training.agents.sac import train as sac

        make_policy, params, _ = sac.train(
            **common, batch_size=_SAC_BATCH, grad_updates_per_step=max(1, config.num_envs // _SAC_STEPS_PER_UPDATE),
            min_replay_size=_SAC_MIN_REPLAY, max_replay_size=max(config.steps, _SAC_MIN_REPLAY),
            checkpoint_logdir=checkpoint_dir)
    jax.block_until_ready(params)
    curve = BaselineCurve(seed=seed, **{k: [r[k] for r in rows]
                                        for k in ("steps", "wall_s", "success", "error", "reward")})
    return curve, make_policy, params


def checkpoint_steps(folder: str, seed: int) -> list[int]:
    """The steps of the checkpoints a ``softpeg baseline`` folder holds for ``seed``, ascending."""
    import os

    d = os.path.join(folder, "checkpoints", f"seed_{seed}")
    if not os.path.isdir(d):
        return []
    return sorted(int(n) for n in os.listdir(d) if n.isdigit() and os.path.isdir(os.path.join(d, n)))


def load_baseline_policy(folder: str, seed: int = 0, step: int | None = None, deterministic: bool = True):
    """A trained baseline's policy from a ``softpeg baseline`` folder.

    Args:
      folder: the run's output folder (its config.json and ``checkpoints/seed_<seed>/<step>``).
      seed: which seed's networks.
      step: which checkpoint (environment steps; None: the last).

    Returns:
      ``(policy, config)``: ``policy(obs (k,), key) -> (action in [-1, 1]^m, extras)``
      (brax's inference function; :meth:`PegPrimitiveEnv.step` maps the action to the
      primitive's bounds) and the run's :class:`BaselineConfig`. ValueError naming the
      folder, seed or step where one is missing or not readable.
    """
    import json
    import os

    from softpeg_jax.baseline.compat import patch_brax_training

    try:
        with open(os.path.join(folder, "config.json")) as f:
            config = BaselineConfig.from_json(json.load(f))
    except (OSError, json.JSONDecodeError, TypeError) as e:
        raise ValueError(f"{folder} is not a softpeg baseline folder (config.json: {e})") from e
    steps = checkpoint_steps(folder, seed)
    if not steps:
        raise ValueError(f"{folder} has no checkpoint of seed {seed}")
    if step is None:
        step = steps[-1]
    elif step not in steps:
        raise ValueError(f"{folder} has no checkpoint of seed {seed} at step {step}; it has {steps}")
    patch_brax_training()
    from brax.training import checkpoint
    from brax.training.acme import running_statistics

    # the network's sizes only: a sequential start's run need not be at hand to deploy
    env = make_env(dataclasses.replace(config, start="direct", start_run=None))
    if config.algo == "ppo":
        from brax.training.agents.ppo import networks
        net = networks.make_ppo_networks(env.observation_size, env.action_size,
                                         preprocess_observations_fn=running_statistics.normalize)
    else:
        from brax.training.agents.sac import networks
        net = networks.make_sac_networks(env.observation_size, env.action_size,
                                         preprocess_observations_fn=running_statistics.normalize)
    path = os.path.join(folder, "checkpoints", f"seed_{seed}", f"{step:012d}")
    try:
        params = checkpoint.load(path)
    except Exception as e:  # orbax's errors name its internals, not the folder
        raise ValueError(f"cannot restore the {config.algo} checkpoint {path}: {e}") from e
    return networks.make_inference_fn(net)(tuple(params), deterministic=deterministic), config
