"""The Fig. 4 sweep: every seed × dimensional variant of each primitive trained together.

``run_sweep(config, out_dir)`` trains, for each primitive in turn, all
``n_seeds`` sessions of every variant together, one trial at a time: a trial
is one ``vmap`` over the sessions per variant for the GP fit and for the
policy optimisation, and one batched MJX step for every variant's episodes
(the low-dim variant is not padded to full size), each stage its own jitted
program (:class:`~softpeg_jax.pipeline.LearnPipeline`: with ``precompile``
they compile side by side; the device runs them back to back without a host
round trip). It checkpoints after every ``checkpoint_every`` trials with
orbax (a trial's checkpoint is saved once the next trial is dispatched, so the
save overlaps the device's work, or on the way out of an exception), and
writes ``config.json``, ``results.json``, ``fig4.png`` and ``table.md`` into
``out_dir``. ``resume=True`` continues from the latest checkpoint.

Modules: :mod:`softpeg_jax.sweep_config` (SweepConfig, presets; outside the
package, so that reading a run folder needs none of it), :mod:`.programs`
(the jitted programs of one primitive), :mod:`.background` (ahead-of-time compilation),
:mod:`.driver` (the loop), :mod:`.evaluate` (the learned policies'
evaluation), :mod:`.graph` (the learned skill graph), :mod:`.state` (the run
folder's sweep state), :mod:`.results` and :mod:`.report` (results.json,
table.md, the figures), :mod:`.cli` (``softpeg sweep``), :mod:`.graph_cli`
(``softpeg graph``).
"""

import importlib

# name -> module: imported on first use, so that ``softpeg_jax.sweep.cli`` (the
# command-line parser) stays light
_CONFIG = "softpeg_jax.sweep_config"
_EXPORTS = {
    "SweepConfig": _CONFIG, "PRESETS": _CONFIG, "sweep_training": _CONFIG, "row_buckets": _CONFIG,
    "PrimitivePrograms": ".programs", "primitive_programs": ".programs",
    "evaluate_policies": ".evaluate", "evaluate_graph": ".graph", "assemble_results": ".results",
    "default_compile_workers": ".background", "run_sweep": ".driver", "report_interrupted": ".driver",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'softpeg_jax.sweep' has no attribute {name!r}")
