"""The sweep's state in a run folder: its config, the checkpointed state and the outputs.

A checkpoint of a sweep (:meth:`~softpeg_jax.checkpoint.RunFolder.save`) holds
``{"progress": {"primitive", "trial"}, "sessions": {variant: Session},
"metrics": {primitive: {variant: {name: array}}}, "policies": {primitive:
{variant: TrainedPolicy}}, "timing", "trained_on"}`` (:func:`sweep_state`);
a restore gives name-keyed numpy trees, rebuilt here into typed pytrees
(:class:`SweepRecord`: what the sweep has measured and learned so far).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import numpy as np

from softpeg_jax.checkpoint import CheckpointError, RunFolder, from_tree, json_text
from softpeg_jax.fileio import atomic_write_files
from softpeg_jax.trainer.trained import policy_template
from softpeg_jax.sweep_config import SweepConfig, read_sweep_config


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_resumable(run: RunFolder, config: SweepConfig) -> None:
    """CheckpointError unless the run folder's config is ``config`` (a resume must
    continue the same sweep). A config.json of an earlier version, flat or with
    fewer keys, is compared as it reads (:meth:`SweepConfig.from_json`)."""
    stored = _flat(read_sweep_config(run).to_json())
    want = _flat(config.to_json())
    diff = sorted(k for k in set(stored) | set(want) if stored.get(k) != want.get(k))
    if diff:
        detail = ", ".join(f"{k}: stored {stored.get(k)!r} vs requested {want.get(k)!r}" for k in diff)
        raise CheckpointError(f"cannot resume {run.path}: its config differs ({detail})")


def sweep_state(pi, trial, sessions, metrics, policies, timing, trained_on) -> dict:
    """The checkpointed state after ``trial`` trials of primitive index ``pi``."""
    return {
        "trained_on": trained_on,
        "progress": {"primitive": pi, "trial": trial},
        "sessions": {v: s for v, s in sessions.items()},
        "metrics": metrics,
        "policies": policies,
        "timing": timing,
    }


@dataclasses.dataclass(frozen=True)
class SweepRecord:
    """What a sweep has measured and learned so far; the loop fills its dicts in.

    ``metrics``: primitive -> variant -> name -> (sessions, random + learning
    trials, ...) host array (:func:`trial_metrics_buffers`; a trial's column is
    written in place when it ends). ``policies``: finished primitive -> variant
    -> batched policy. ``timing``: seconds of wall time by name (see
    ``run_sweep``). ``trained_on``: primitive -> the device kinds its training
    ran on, " + "-joined.
    """

    metrics: dict[str, dict[str, dict[str, np.ndarray]]]
    policies: dict[str, dict[str, Any]]
    timing: dict[str, float]
    trained_on: dict[str, str]

    @classmethod
    def from_checkpoint(cls, state: dict | None, config: SweepConfig) -> SweepRecord:
        """The record of a restored checkpoint ``state``; empty for None (a new sweep)."""
        if state is None:
            return cls(metrics={}, policies={}, timing={}, trained_on={})
        return cls(metrics=state["metrics"], policies=policies_from_tree(state["policies"], config),
                   timing=dict(state.get("timing", {})), trained_on=dict(state.get("trained_on", {})))

    def checkpoint(self, pi: int, trial: int, sessions: dict, snapshot: bool = False) -> dict:
        """The checkpointed state (:func:`sweep_state`) after ``trial`` trials of primitive
        index ``pi``; ``snapshot``: of copies of the metrics and timing, which later
        trials do not reach."""
        metrics, timing = (copy_metrics(self.metrics), dict(self.timing)) if snapshot else (
            self.metrics, self.timing)
        return sweep_state(pi, trial, sessions, metrics, self.policies, timing, self.trained_on)

    def note_device(self, primitive: str, kind: str) -> None:
        """Add device ``kind`` to the kinds that ``primitive``'s training ran on."""
        if kind not in self.trained_on.get(primitive, "").split(" + "):
            self.trained_on[primitive] = " + ".join(filter(None, (self.trained_on.get(primitive), kind)))


def trial_metrics_buffers(random_part: dict[str, np.ndarray], n_trials: int) -> dict[str, np.ndarray]:
    """Full (sessions, n_trials, ...) arrays with the random trials filled in (bool:
    False, else nan, where no trial has been yet)."""
    out = {}
    for k, a in random_part.items():
        full_shape = (a.shape[0], n_trials) + a.shape[2:]
        fill = False if a.dtype == bool else np.nan
        buf = np.full(full_shape, fill, dtype=a.dtype)
        buf[:, : a.shape[1]] = a
        out[k] = buf
    return out


def copy_metrics(metrics: dict) -> dict:
    """A copy of the host metrics (primitive -> variant -> name -> array) that later trials'
    in-place writes do not reach."""
    return {p: {v: {k: np.array(a) for k, a in m.items()} for v, m in pv.items()}
            for p, pv in metrics.items()}


def policies_from_tree(tree: dict, config: SweepConfig) -> dict:
    """Rebuild ``{primitive: {variant: batched policy params}}`` of finished primitives."""
    out = {}
    for p, per_var in tree.items():
        out[p] = {}
        for v in config.variants:
            if v not in per_var:
                raise CheckpointError(f"checkpoint lacks the policies of {p}/{v}")
            out[p][v] = from_tree(policy_template(config.train_config(p, v), config.n_sessions),
                                  per_var[v], f"policies.{p}.{v}")
    return out


def sessions_from_tree(tree: dict, progs, config: SweepConfig) -> dict:
    """Rebuild the per-variant batched Session pytrees of a resumed primitive
    (``progs``: its ``PrimitivePrograms``, whose ``session_shapes`` give the template)."""
    out = {}
    keys = jax.random.split(jax.random.PRNGKey(0), config.n_sessions)
    templates = progs.session_shapes({v: keys for v in progs.trainers})
    for v in progs.trainers:
        if v not in tree:
            raise CheckpointError(f"checkpoint lacks the sessions of variant {v!r}")
        out[v] = from_tree(templates[v], tree[v], f"sessions.{v}")
    return out


def write_outputs(run: RunFolder, results: dict, clips: dict | None = None) -> None:
    """results.json, table.md and fig4.png (and with the learned skill graph graph.png
    and, from ``clips``, graph.gif of one run; with a design grid design.png, the heat
    maps) into the run folder, all or nothing.

    All three are made and written to temporaries first, then renamed over the
    old ones (:func:`~softpeg_jax.fileio.atomic_write_files`): a failure in any
    (matplotlib, a bad value, an unwritable path) leaves the folder's files as
    they were. results.json, which marks a finished run, is renamed last."""
    from softpeg_jax.sweep.report import fig4_png, markdown_table

    join = lambda name: os.path.join(run.path, name)  # noqa: E731
    files = {join("fig4.png"): fig4_png(results)}
    if results.get("graph"):
        from softpeg_jax.sweep.report import clip_gif, graph_png

        files[join("graph.png")] = graph_png(results["graph"])
        if clips:
            config = SweepConfig.from_json(results["config"])
            v = next(iter(clips))
            files[join("graph.gif")] = clip_gif(config, clips[v], v)
    if results.get("cells"):  # a design grid: its heat maps
        from softpeg_jax.sweep.design_report import design_png

        files[join("design.png")] = design_png(results)
    files[join("table.md")] = markdown_table(results).encode()
    files[join("results.json")] = json_text(results).encode()  # last: it marks a finished run
    atomic_write_files(files)
