"""The compiled policies of a policy folder, for ``softpeg robot run`` / ``learn --run``.

:func:`load_policies` restores a folder's learned primitives (a training run
through :func:`softpeg_jax.deploy.restore_policy`, the adapter's only use of
it, or a robot learning session's latest policies); :func:`earlier_policies`
gives the controllers a learning session runs before its own primitive;
:func:`fresh_policies` untrained ones for smoke runs.
"""

from __future__ import annotations

import os
from pathlib import Path

from softpeg_jax.names import LEARNED

from .interface import RobotError
from .learn import latest_policy_file, load_learned_policy
from .runinfo import LEARN_FILE, RunSettings, read_run_settings
from .rollout import LoadedPolicy, warmed


def load_policies(run_dir, settings: RunSettings, variant: str, session: int = 0, primitives=LEARNED) -> dict:
    """``{primitive: LoadedPolicy}`` of ``primitives`` from the folder, compiled (warmed).

    Args:
      run_dir: the folder; settings: its :func:`read_run_settings`.
      variant: 'low' / 'low_pos' (see :func:`choose_variant`).
      session: which training session (training runs only; must be 0 for a learning session).
      primitives: which learned primitives.

    Returns:
      {primitive: :class:`~.rollout.LoadedPolicy`} with the folder's horizons and rate.

    Raises:
      ValueError: a primitive or variant the folder lacks, or a damaged checkpoint.
    """
    missing = [p for p in primitives if p not in settings.primitives]
    if missing:
        raise ValueError(f"{run_dir} has no trained policy for {', '.join(missing)} "
                         f"(it has {', '.join(settings.primitives) or 'none'})")
    if settings.kind == "learn":
        if session != 0:
            raise ValueError(f"--session {session}: a robot learning session has one policy per primitive")
        out = {p: load_learned_policy(run_dir, p, variant) for p in primitives}
    else:
        import numpy as np

        out = {}
        for p in primitives:
            fn = _restore(run_dir, p, variant, session)
            out[p] = LoadedPolicy(controller=lambda obs, fn=fn: np.asarray(fn(np.asarray(obs))),
                                  horizon=int(settings.horizons[p]), control_hz=settings.control_hz,
                                  source=f"{run_dir}:{p}/{variant}/session{session}")
    for lp in out.values():
        lp.control_hz = settings.control_hz
    return warmed(out)


def _restore(run_dir, primitive: str, variant: str, session: int):
    """The jitted policy of one training session (obs (6,) -> (2,)); ValueError on any restore error."""
    from softpeg_jax.deploy import restore_policy  # the deployment restore: its one import site

    try:
        return restore_policy(os.fspath(run_dir), primitive, variant=variant, session=session).policy
    except (RuntimeError, ValueError, OSError, KeyError) as e:  # CheckpointError is a RuntimeError
        raise ValueError(f"cannot restore the {primitive}/{variant} policy from {run_dir}: {e}") from None


def earlier_policies(primitive: str, out_dir: str | os.PathLike, run_dir: str | None, variant: str,
                     horizons: dict, control_hz: float | None = None) -> dict:
    """Controllers of the learned primitives before ``primitive`` (compiled): from
    ``out_dir``'s own robot sessions if present, else from the policy folder ``run_dir``.

    Args:
      primitive: the primitive about to be learned.
      out_dir: the learning session folder.
      run_dir: a training run or another learning session, or None.
      variant: the variant to restore from ``run_dir``.
      horizons: filled with {primitive: T} of the returned controllers.
      control_hz: the learning rate (Hz); if given, every earlier policy must have
        been trained at it.

    Returns:
      {primitive: controller}.

    Raises:
      RobotError: a missing earlier policy, or one trained at another rate.
    """
    out, rates = {}, {}
    for p in LEARNED[: LEARNED.index(primitive)]:
        d = Path(out_dir) / p
        if (d / LEARN_FILE).is_file() and latest_policy_file(d) is not None:
            lp = load_learned_policy(out_dir, p)
        elif run_dir is not None:
            try:
                lp = load_policies(run_dir, read_run_settings(run_dir), variant, primitives=(p,))[p]
            except (ValueError, FileNotFoundError) as e:
                raise RobotError(str(e)) from None
        else:
            raise RobotError(f"learning {primitive} starts after {p}, but there is no learned {p} policy: "
                             f"learn {p} first into the same --out ({d} has none) or pass --run DIR")
        out[p] = lp.controller
        horizons.setdefault(p, lp.horizon)
        rates[p] = lp.control_hz
    if control_hz is not None:
        other = {p: r for p, r in rates.items() if abs(r - control_hz) > 1e-9}
        if other:
            raise RobotError(f"the earlier policies {other} (Hz) were trained at another rate than this session's "
                             f"{control_hz:g} Hz: pass --rate to match, or learn them at {control_hz:g} Hz")
    return out


def fresh_policies(variant: str, seed: int = 0, n_basis: int = 10) -> dict:
    """Untrained RBF policies built exactly as :func:`restore_policy` builds its controller
    (centres sampled from each primitive's initial-state Gaussian). For smoke runs."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from softpeg_jax.trainer.train import TrainConfig
    from softpeg_jax.trainer.trained import TrainedPolicy, trained_controller
    from softpeg_jax.policy import init_policy

    out = {}
    for i, p in enumerate(LEARNED):
        tcfg = TrainConfig(primitive=p, variant=variant, n_basis=n_basis)
        dims, pspec, spec = tcfg.dims, tcfg.policy_spec, tcfg.spec
        D = len(dims.state_idx)
        m0 = dims.select_state(jnp.asarray(spec.init_mean))
        std = dims.select_state(jnp.asarray(spec.init_std))
        scale = jnp.where(std > 0, std, jnp.where(jnp.asarray(dims.state_idx) == 2, 1e-2, 1e-3))
        # normalised coordinates x~ = (x - m0) / scale, centres ~ N(0, I), as train.init does
        params = TrainedPolicy(init_policy(jax.random.PRNGKey(seed * 7 + i), pspec, jnp.zeros(D), jnp.eye(D)),
                               m0, scale)
        ctrl = trained_controller(tcfg, params)
        fn = jax.jit(lambda obs, ctrl=ctrl: ctrl(obs)[0])
        out[p] = LoadedPolicy(controller=lambda obs, fn=fn: np.asarray(fn(jnp.asarray(obs))),
                              horizon=tcfg.T, control_hz=float(tcfg.env.control_hz), source=f"fresh:{p}/{variant}")
    return warmed(out)
