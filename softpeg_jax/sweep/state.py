"""The sweep's state in a run folder: its config, the checkpointed state and the outputs.

A checkpoint of a sweep (:meth:`~softpeg_jax.checkpoint.RunFolder.save`) holds
``{"progress": {"primitive", "trial"}, "sessions": {variant: Session},
"metrics": {primitive: {variant: {name: array}}}, "policies": {primitive:
{variant: TrainedPolicy}}, "timing", "trained_on"}`` (:func:`sweep_state`);
a restore gives name-keyed numpy trees, rebuilt here into typed pytrees.
"""

from __future__ import annotations

import os

import jax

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
    and, from ``clips``, graph.gif of one run) into the run folder, all or nothing.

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
    files[join("table.md")] = markdown_table(results).encode()
    files[join("results.json")] = json_text(results).encode()  # last: it marks a finished run
    atomic_write_files(files)
