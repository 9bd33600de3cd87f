"""PILCO on the robot, one trial at a time, resumable.

Per primitive (the paper's real-robot protocol, Sec. V-B: 1 random trial, then
5 learning trials, T = 10/10/15 at 5 Hz, positions only):

1. reach the primitive's start on the arm: approach, contact and the already
   learned earlier primitives (policies from ``--out``/<earlier primitive>/ or
   from a training ``--run`` folder),
2. random trial(s): uniform random commands in the primitive's action bounds
   on its learned action dims (the others at the default command),
3. then per learning trial: fit the GP dynamics on all transitions so far
   (:func:`softpeg_jax.gp.fit_gp`) -> optimise the RBF policy from the initial
   state Gaussian (:func:`softpeg_jax.pilco.optimise.optimise_policy`, warm
   started from the previous policy) -> run it for T steps -> save.

The training data are the transitions actually executed: state from the
measured poses (finite-difference velocities for the non-``_pos`` variants),
action = the command *after* the safety clamps. A step whose command was not
held for its control period (``PrimitiveResult.valid``: a late step, an
overrun) is saved with its trial but left out of the GP data. Every
controller (the trial's policy, the earlier primitives') is called once before
the arm moves, so no compilation happens inside the control loop. The initial-state Gaussian is
the mean of the measured start states of the saved trials with a standard
deviation of at least the simulator's ``init_std`` (and
``trainer.config.START_STD_FLOOR``), since the real start distribution
differs from the simulated one (``pilco.learner.start_gaussian``, as the
simulated sequential protocol).

Files, in ``<out>/<primitive>/`` (all written atomically: temp file + rename):

- ``learn.json``: the session config, the control rate ``control_hz`` and one
  summary per trial so far; written when the first trial starts (after the
  arm is connected), so a failed connect leaves no session behind,
- ``trial_NNN.npz``: obs (n+1, 6), actions (n, 2) as sent, held (n,) s each
  command was held, valid (n,) bool (held for its period),
  kind ('random' | 'policy'), status, error of the important state,
- ``policy_NNN.npz``: the policy trial NNN ran (learning trials), a policy file
  (:func:`softpeg_jax.deploy.save_policy_file`).

A restart with the same ``--out`` picks up after the last saved trial (a trial
interrupted half-way is simply run again); ``--trials`` may be raised to go on.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import softpeg_jax.envs.primitives as prims
from softpeg_jax.fileio import atomic_save_npz, atomic_write_json
from softpeg_jax.names import LEARNED, VARIANTS

from .interface import RobotError
from .runinfo import DEFAULT_LEARN_HZ, LEARN_FILE
from .moves import lift
from .rollout import REAL_ROBOT_HORIZONS, LoadedPolicy, Observer, SkillConfig, run_primitive, warm_up
from .skills import reach_start

_TRIAL_RE = re.compile(r"^trial_(\d{3})\.npz$")
_POLICY_RE = re.compile(r"^policy_(\d{3})\.npz$")


@dataclass(frozen=True)
class LearnConfig:
    primitive: str = "fit"
    variant: str = "low_pos"  # the paper's real-robot setting; 'low' uses FD velocities
    random_trials: int = 1
    trials: int = 5
    horizon: int | None = None  # default REAL_ROBOT_HORIZONS[primitive]
    seed: int = 0
    n_basis: int = 10
    gp_restarts: int = 2
    gp_steps: int = 100
    opt_restarts: int = 2
    opt_steps: int = 50
    opt_learning_rate: float = 0.05

    def __post_init__(self):
        if self.primitive not in LEARNED:
            raise ValueError(f"unknown primitive {self.primitive!r}; learned primitives are {LEARNED}")
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}")
        if self.random_trials < 1 or self.trials < 0:
            raise ValueError("need random_trials >= 1 and trials >= 0")
        for f in ("n_basis", "gp_restarts", "gp_steps", "opt_restarts", "opt_steps"):
            if getattr(self, f) < 1:
                raise ValueError(f"{f} must be >= 1")

    @property
    def T(self) -> int:
        return int(self.horizon if self.horizon is not None else REAL_ROBOT_HORIZONS[self.primitive])

    @property
    def n_total(self) -> int:
        return self.random_trials + self.trials

    def identity(self) -> dict:
        """Fields a resumed session must share with the saved one (``trials`` may grow)."""
        d = dataclasses.asdict(self)
        d.pop("trials")
        d["horizon"] = self.T
        return d

    def train_config(self):
        from softpeg_jax.gp import GPFitConfig
        from softpeg_jax.pilco.optimise import PolicyOptConfig
        from softpeg_jax.trainer.train import TrainConfig

        return TrainConfig(
            primitive=self.primitive, variant=self.variant, n_random_trials=self.random_trials,
            n_learning_trials=self.trials, horizon=self.T, n_basis=self.n_basis,
            gp=GPFitConfig(n_restarts=self.gp_restarts, n_steps=self.gp_steps),
            opt=PolicyOptConfig(n_steps=self.opt_steps, n_restarts=self.opt_restarts,
                                learning_rate=self.opt_learning_rate, horizon=self.T))


# --------------------------------------------------------------------------- files


def _trial_files(d: Path) -> list[Path]:
    found = sorted((int(m.group(1)), p) for p in d.iterdir() if (m := _TRIAL_RE.match(p.name))) if d.is_dir() else []
    idx = [i for i, _ in found]
    if idx != list(range(len(idx))):
        raise RobotError(f"{d}: trial files are not numbered 000..{len(idx) - 1} without gaps: {idx}")
    return [p for _, p in found]


def load_trials(d: Path) -> list[dict]:
    out = []
    for p in _trial_files(d):
        with np.load(p, allow_pickle=False) as z:
            out.append({k: z[k] for k in z.files})
    return out


def save_policy(path: Path, params) -> None:
    """Write a learning trial's policy (:func:`softpeg_jax.deploy.save_policy_file`)."""
    from softpeg_jax.deploy import save_policy_file

    save_policy_file(path, params)


def load_policy(path: Path, template):
    """Read a learning trial's policy (:func:`softpeg_jax.deploy.load_policy_file`)."""
    from softpeg_jax.deploy import load_policy_file

    try:
        return load_policy_file(path, template)
    except ValueError as e:
        raise RobotError(f"{e}; the policy file does not fit the policy of this session") from None


def latest_policy_file(d: Path) -> Path | None:
    found = sorted((int(m.group(1)), p) for p in d.iterdir() if (m := _POLICY_RE.match(p.name))) if d.is_dir() else []
    return found[-1][1] if found else None


# --------------------------------------------------------------------------- session


def _policy_kit(config: LearnConfig):
    """(template params (shapes only), params -> warmed controller obs (6,) -> (2,)) of ``config``'s policy."""
    import jax
    import jax.numpy as jnp

    from softpeg_jax.trainer.trained import policy_template, trained_controller

    tcfg = config.train_config()
    template = policy_template(tcfg)  # shapes and tree structure only (no computation, no compilation)

    def controller(params):
        ctrl = jax.jit(trained_controller(tcfg, params))

        def act(obs):
            return np.asarray(ctrl(jnp.asarray(obs))[0])

        warm_up({config.primitive: act})  # compiles now, not at the trial's first step
        return act

    return template, controller


def load_learned_policy(out_dir: str | os.PathLike, primitive: str, variant: str | None = None) -> LoadedPolicy:
    """The latest policy of ``<out_dir>/<primitive>`` (read only, compiled).

    Args:
      out_dir: a ``softpeg robot learn --out`` folder.
      primitive: fit / align / insertion.
      variant: if given, the session must have learned this variant.

    Returns:
      :class:`~.rollout.LoadedPolicy` (horizon = the session's T, its control_hz).

    Raises:
      RobotError: no session, no learning trial yet, another variant, or damaged files.
    """
    d = Path(out_dir) / primitive
    if not (d / LEARN_FILE).is_file():
        raise RobotError(f"{d} holds no robot learning session (no {LEARN_FILE})")
    meta = json.loads((d / LEARN_FILE).read_text())
    cfg = LearnConfig(**{k: v for k, v in meta["config"].items() if k in LearnConfig.__dataclass_fields__})
    if variant is not None and cfg.variant != variant:
        raise RobotError(f"{d} learned the {cfg.variant} variant, not {variant}")
    p = latest_policy_file(d)
    if p is None:
        raise RobotError(f"{d} has no learned policy yet (only random trials); run more trials")
    template, controller = _policy_kit(cfg)
    return LoadedPolicy(controller(load_policy(p, template)), cfg.T,
                        float(meta.get("control_hz", DEFAULT_LEARN_HZ)), f"{d}:{p.name}")


class RobotLearner:
    """One primitive's PILCO session against a (safe) robot interface.

    Args:
      out_dir: the session folder (``<out_dir>/<primitive>/``).
      config: the session's :class:`LearnConfig`.
      control_hz: the control rate the trials run at (Hz), stored in ``learn.json``.

    Raises:
      RobotError: the folder holds a session of another config or rate.
    """

    def __init__(self, out_dir: str | os.PathLike, config: LearnConfig, control_hz: float = DEFAULT_LEARN_HZ):
        import jax
        import jax.numpy as jnp

        from softpeg_jax.gp import fit_gp
        from softpeg_jax.pilco.optimise import optimise_policy
        from softpeg_jax.trainer.trained import TrainedPolicy
        from softpeg_jax.policy import init_policy

        self.cfg = config
        self.control_hz = float(control_hz)
        self.dir = Path(out_dir) / config.primitive
        self.tcfg = config.train_config()
        self.dims, self.pspec, self.spec = self.tcfg.dims, self.tcfg.policy_spec, self.tcfg.spec
        self._jnp, self._jax = jnp, jax
        self._Trained = TrainedPolicy
        self._template, self._controller = _policy_kit(config)
        self._init_policy = init_policy
        self.target = np.asarray(self.dims.select_state(np.asarray(self.spec.target)))
        self.weights = np.asarray(self.dims.select_state(np.asarray(self.spec.reward_weights)))
        gp_cfg, opt_cfg, pspec = self.tcfg.gp, self.tcfg.opt, self.pspec

        @jax.jit
        def learn_step(key, inputs, targets, mask, m0, s0, target, weights, init_params):
            k_gp, k_opt = jax.random.split(key)
            gp_model, _ = fit_gp(k_gp, inputs, targets, mask, gp_cfg)
            params, info = optimise_policy(k_opt, gp_model, pspec, m0, s0, target, weights, opt_cfg,
                                           init_params=init_params)
            return params, info.best_return

        self._learn_step = learn_step
        self._check_meta()

    # --- persistence ---------------------------------------------------------------
    def _meta_path(self) -> Path:
        return self.dir / LEARN_FILE

    def _check_meta(self) -> None:
        """Refuse a saved session of another config or rate (writes nothing)."""
        p = self._meta_path()
        if p.is_file():
            meta = json.loads(p.read_text())
            saved = {**meta.get("config", {}), "control_hz": meta.get("control_hz", DEFAULT_LEARN_HZ)}
            mine = {**self.cfg.identity(), "control_hz": self.control_hz}
            diff = {k: (saved.get(k), v) for k, v in mine.items() if saved.get(k) != v}
            if diff:
                raise RobotError(f"{self.dir} holds a session with a different config "
                                 f"(saved vs requested: {diff}); use another --out")

    def begin(self) -> None:
        """Create the session folder and ``learn.json`` if absent (call once connected)."""
        if not self._meta_path().is_file():
            self.dir.mkdir(parents=True, exist_ok=True)
            atomic_write_json(self._meta_path(), {"config": self.cfg.identity(), "control_hz": self.control_hz,
                                                  "trials": []})

    def trials(self) -> list[dict]:
        return load_trials(self.dir)

    def _write_summary(self) -> None:
        summ = []
        for i, t in enumerate(self.trials()):
            summ.append({"trial": i, "kind": str(t["kind"]), "status": str(t["status"]),
                         "n_steps": int(t["actions"].shape[0]), "error": float(t["error"]),
                         "success": bool(t["success"]), "predicted_return": float(t["predicted_return"])})
        atomic_write_json(self._meta_path(), {"config": self.cfg.identity(), "control_hz": self.control_hz,
                                              "n_total": self.cfg.n_total, "trials": summ})

    # --- data ------------------------------------------------------------------------
    def dataset(self, trials: list[dict]):
        """Buffer (capacity = n_total * T rows) of (x, u) -> dx in raw units and its mask,
        plus the initial-state Gaussian m0, S0 of the measured starts."""
        T, D, F = self.cfg.T, len(self.dims.state_idx), len(self.dims.action_idx)
        cap = self.cfg.n_total * T
        X, Y, M = np.zeros((cap, D + F)), np.zeros((cap, D)), np.zeros(cap, bool)
        starts = []
        for j, t in enumerate(trials):
            x = np.asarray(self.dims.select_state(t["obs"]))
            u = np.asarray(self.dims.select_action(t["actions"]))
            n, r = u.shape[0], j * T
            starts.append(x[0])
            if n == 0:
                continue
            rows_in, rows_out = np.concatenate([x[:n], u], 1), x[1:n + 1] - x[:n]
            held_ok = np.asarray(t["valid"], bool) if "valid" in t else np.ones(n, bool)
            ok = np.all(np.isfinite(rows_in), 1) & np.all(np.isfinite(rows_out), 1) & held_ok
            X[r:r + n][ok], Y[r:r + n][ok], M[r:r + n] = rows_in[ok], rows_out[ok], ok
        from softpeg_jax.pilco.data import start_gaussian
        from softpeg_jax.trainer.config import START_STD_FLOOR

        floor = np.maximum(np.asarray(self.dims.select_state(np.asarray(self.spec.init_std))),
                           np.asarray(self.dims.select_state(np.asarray(START_STD_FLOOR))))
        starts = np.asarray(starts, float).reshape(len(starts), D)
        m0, s0 = start_gaussian(starts, np.ones(len(starts), bool), floor)
        return X, Y, M, np.asarray(m0), np.asarray(s0)

    def normalisation(self, trials: list[dict]):
        """(shift, scale) of the policy's coordinates x~ = (x - shift) / scale, fixed by the
        random trials (as the simulated sessions do): shift = mean measured start state,
        scale = std of the states they visited (1 where that is 0)."""
        rnd = trials[: self.cfg.random_trials]
        X, _, M, m0, _ = self.dataset(rnd)
        D = len(self.dims.state_idx)
        x = X[M, :D]
        std = x.std(0) if len(x) > 1 else np.ones(D)
        scale = np.where(np.isfinite(std) & (std > 0), std, 1.0)
        return m0, scale

    # --- one trial ---------------------------------------------------------------------
    def run_next_trial(self, robot, policies: dict, horizons: dict, skill_cfg: SkillConfig) -> dict | None:
        """Run and save the next trial; None when the session is complete."""
        jnp, jax = self._jnp, self._jax
        trials = self.trials()
        i = len(trials)
        if i >= self.cfg.n_total:
            return None
        self.begin()
        key = jax.random.fold_in(jax.random.PRNGKey(self.cfg.seed), i)
        predicted = float("nan")
        if i < self.cfg.random_trials:
            kind = "random"
            rng = np.random.default_rng([self.cfg.seed, i])
            idx = np.asarray(self.dims.action_idx)
            lo, hi = np.asarray(self.spec.action_low)[idx], np.asarray(self.spec.action_high)[idx]
            base = np.asarray(self.spec.default_action, dtype=np.float64)

            def controller(obs):  # numpy only: nothing to compile
                u = base.copy()
                u[idx] = rng.uniform(lo, hi)
                return u
        else:
            kind = "policy"
            X, Y, M, m0, S0 = self.dataset(trials)
            shift, scale = self.normalisation(trials)
            D = len(shift)
            Xn = np.where(M[:, None], np.concatenate([(X[:, :D] - shift) / scale, X[:, D:]], 1), 0.0)
            Yn = Y / scale
            nm0, ns0 = (m0 - shift) / scale, S0 / np.outer(scale, scale)
            ntarget, nweights = (self.target - shift) / scale, self.weights * scale ** 2
            prev = latest_policy_file(self.dir)
            if prev is not None:
                init = load_policy(prev, self._template)
            else:
                init = self._Trained(self._init_policy(jax.random.fold_in(key, 1), self.pspec, jnp.asarray(nm0),
                                                       jnp.asarray(ns0 + np.eye(D))),
                                     jnp.asarray(shift), jnp.asarray(scale))
            robot.log.event(robot.now(), "learn_optimise", primitive=self.cfg.primitive, trial=i, n_data=int(M.sum()))
            rbf, ret = self._learn_step(key, *(jnp.asarray(a) for a in (Xn, Yn, M, nm0, ns0, ntarget, nweights)),
                                        init.params)
            predicted = float(ret)
            params = init._replace(params=rbf)
            if not (np.isfinite(predicted) and all(np.all(np.isfinite(np.asarray(a)))
                                                   for a in jax.tree_util.tree_leaves(params))):
                robot.log.event(robot.now(), "learn_nonfinite", trial=i)
                params = init  # keep the previous policy, as the simulated sessions do
            save_policy(self.dir / f"policy_{i:03d}.npz", params)
            controller = self._controller(params)  # compiled here, before the arm moves

        observer = Observer()
        lift(robot, skill_cfg)
        reached = reach_start(robot, self.cfg.primitive, policies, horizons, skill_cfg, observer)
        if not reached:
            raise RobotError(f"could not reach the start of {self.cfg.primitive} (an earlier primitive "
                             "failed its transition); trial not recorded, run again to retry")
        robot.log.event(robot.now(), "learn_trial_start", primitive=self.cfg.primitive, trial=i, kind=kind)
        # a random trial explores (no progress check); a policy trial is stopped when it goes the wrong way
        trial_cfg = dataclasses.replace(skill_cfg, progress_check=skill_cfg.progress_check and kind != "random")
        res = run_primitive(robot, self.cfg.primitive, controller, self.cfg.T, trial_cfg, observer)
        robot.stop(reason="trial end")
        if len(res.obs) == 0:
            raise RobotError(f"{self.cfg.primitive} stopped before its first observation ({res.reason}); "
                             "trial not recorded, run again to retry")
        err = float(abs(res.obs[-1][self.spec.important_idx] - self.spec.target[self.spec.important_idx]))
        record = dict(obs=res.obs, actions=res.actions, held=res.held, valid=res.valid,
                      kind=np.str_(kind), status=np.str_(res.status),
                      error=np.float64(err), success=np.bool_(prims.success(self.spec, np.asarray(res.obs[-1]))),
                      predicted_return=np.float64(predicted), trial=np.int64(i))
        atomic_save_npz(self.dir / f"trial_{i:03d}.npz", **record)
        self._write_summary()
        robot.log.event(robot.now(), "learn_trial_end", primitive=self.cfg.primitive, trial=i, kind=kind,
                        status=res.status, error=err, predicted_return=predicted)
        return {"trial": i, "kind": kind, "status": res.status, "error": err, "predicted_return": predicted}

    def final_controller(self):
        """The latest saved policy as obs (6,) -> action (2,) (compiled), or None before any learning trial."""
        p = latest_policy_file(self.dir)
        if p is None:
            return None
        return self._controller(load_policy(p, self._template))
