"""Scale-out of the sweep: sessions sharded over devices and processes.

The sweep's sessions (seeds of every variant) are independent, so the session
axis is split over a 1-D device :class:`~jax.sharding.Mesh` (axis
``"sessions"``) with ``shard_map``: every device runs the same per-session
program on its block of sessions, with no communication; each of a trial's
jitted programs (the random trials; the learn pipeline's stages, see
:mod:`softpeg_jax.pipeline`) is one ``shard_map``. The number of sessions
need not divide the device count: :class:`SessionLayout` pads the session axis (repeating the last
session, whose copies are computed and dropped) and slices outputs back.

Multi-host: :func:`initialize` calls ``jax.distributed.initialize`` from CLI
flags or the env vars ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` /
``JAX_PROCESS_ID``; the mesh then spans every process's devices. Inputs are
built on every process from identical host data; outputs are gathered to
every process (through the coordination service) so that all of them call orbax's
(multi-process aware) checkpoint save together, and process 0 alone writes
``config.json`` and ``results.json``.

Memory: :class:`Parallel` carries ``remat`` (rematerialise the rollout in the
policy gradient, see ``PolicyOptConfig.remat``) and ``session_chunk`` (each
device runs its sessions' GP fits and policy optimisations ``C`` at a time with
``lax.map(batch_size=C)``, the episodes on all of them together;
``"auto"`` picks ``C`` from ``device.memory_stats()`` and the compiled
program's ``memory_analysis()`` where the backend reports a memory limit).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "sessions"

__all__ = [
    "AXIS", "Parallel", "SessionLayout", "initialize", "session_mesh", "batch_sessions",
    "shard_sessions", "auto_session_chunk", "memory_limit", "is_main_process", "barrier", "gather_to_host", "localise_env_model",
]


# --------------------------------------------------------------------------- processes


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> bool:
    """``jax.distributed.initialize`` from arguments or env vars; no-op for one process.

    Arguments override ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` /
    ``JAX_PROCESS_ID``. Must run before any JAX computation.

    Returns:
      True if a multi-process runtime was initialised.

    Raises:
      ValueError: incomplete or inconsistent settings.
    """
    env = os.environ
    coordinator = coordinator or env.get("JAX_COORDINATOR_ADDRESS") or None
    if num_processes is None and env.get("JAX_NUM_PROCESSES"):
        num_processes = int(env["JAX_NUM_PROCESSES"])
    if process_id is None and env.get("JAX_PROCESS_ID"):
        process_id = int(env["JAX_PROCESS_ID"])
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"num_processes must be >= 1, got {num_processes}")
    if coordinator is None and num_processes in (None, 1):
        if process_id not in (None, 0):
            raise ValueError(f"process_id {process_id} given for a single-process run "
                             "(pass --coordinator and --num-processes for a multi-process one)")
        return False
    if coordinator is None or num_processes is None or process_id is None:
        raise ValueError(
            "multi-process runs need --coordinator HOST:PORT, --num-processes N and --process-id I "
            "(or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID); got "
            f"coordinator={coordinator!r}, num_processes={num_processes!r}, process_id={process_id!r}")
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise ValueError(f"need 0 <= process_id < num_processes, got {process_id} of {num_processes}")
    if num_processes == 1:
        return False
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)
    return True


def is_main_process() -> bool:
    return jax.process_index() == 0


_SYNC_TIMEOUT_MS = 3600 * 1000  # processes may be far apart (compilation under load)
_sync_counter = [0]


def _client():
    from jax._src import distributed as _distributed  # the coordination-service client

    client = _distributed.global_state.client
    if client is None:
        raise RuntimeError("jax.distributed is not initialised")
    return client


def _next_id(name: str) -> str:
    _sync_counter[0] += 1  # every process makes the same calls in the same order
    return f"softpeg/{name}/{_sync_counter[0]}"


def barrier(name: str) -> None:
    """Wait for every process (no-op in a single-process run).

    Uses the coordination service (not an XLA collective), so it tolerates
    processes that are minutes apart, e.g. compiling at different speeds.
    """
    if jax.process_count() > 1:
        _client().wait_at_barrier(_next_id(name), _SYNC_TIMEOUT_MS)


def gather_to_host(tree: Any) -> Any:
    """Every process gets the full host (numpy) value of each global array leaf.

    Each process publishes its addressable shards through the coordination
    service's key-value store and reads the others'; no cross-process XLA
    collective is involved (XLA:CPU's gloo contexts time out after 30 s when
    processes drift apart). Meant for the sweep's small per-session state.
    """
    import pickle

    leaves, treedef = jax.tree_util.tree_flatten(tree)
    if jax.process_count() == 1 or all(
            not isinstance(a, jax.Array) or a.is_fully_addressable for a in leaves):
        return jax.tree_util.tree_unflatten(treedef, [np.asarray(a) for a in leaves])
    local = []
    for a in leaves:
        shards = {}
        for sh in a.addressable_shards:
            key = tuple((i.start, i.stop) if isinstance(i, slice) else i for i in sh.index)
            if key not in shards:
                shards[key] = np.asarray(sh.data)
        local.append(shards)
    base = _next_id("gather")
    client, me = _client(), jax.process_index()
    client.key_value_set_bytes(f"{base}/{me}", pickle.dumps(local, protocol=pickle.HIGHEST_PROTOCOL))
    parts = [local if p == me else pickle.loads(
        client.blocking_key_value_get_bytes(f"{base}/{p}", _SYNC_TIMEOUT_MS))
        for p in range(jax.process_count())]
    out = []
    for i, a in enumerate(leaves):
        buf = np.empty(a.shape, dtype=np.dtype(a.dtype))
        for part in parts:
            for key, data in part[i].items():
                idx = tuple(slice(*k) if isinstance(k, tuple) else k for k in key)
                buf[idx] = data
        out.append(buf)
    client.wait_at_barrier(f"{base}/read", _SYNC_TIMEOUT_MS)
    client.key_value_delete(f"{base}/{me}")
    return jax.tree_util.tree_unflatten(treedef, out)


def localise_env_model(env) -> None:
    """Multi-process: put the env's cached MJX model on this process's first device.

    ``mjx.put_model`` defaults to ``jax.devices()[0]``, which belongs to
    process 0: in other processes the model's arrays would have no local data
    and the traced programs could not close over them. Same model and dtype
    cast as ``PegEnv._put``; no-op in a single process or for other envs.
    """
    if jax.process_count() == 1 or not hasattr(env, "_mjx_models") or not hasattr(env, "mj_model"):
        return
    import jax.numpy as jnp
    from mujoco import mjx

    dt = np.dtype(jnp.result_type(float))
    cached = env._mjx_models.get(dt)
    if cached is not None and all(not isinstance(a, jax.Array) or a.is_fully_addressable
                                  for a in jax.tree_util.tree_leaves(cached)):
        return
    local = jax.local_devices()[0]
    with jax.default_device(local):
        m = mjx.put_model(env.mj_model, device=local)
        if dt != np.float32:
            m = jax.tree_util.tree_map(
                lambda x: x.astype(dt) if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating)
                else x, m)
    env._mjx_models[dt] = m


# --------------------------------------------------------------------------- layout


def session_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """1-D mesh over ``devices`` (default: all devices of all processes)."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("session_mesh: no devices")
    return Mesh(np.asarray(devs, dtype=object), (AXIS,))


@dataclasses.dataclass(frozen=True)
class Parallel:
    """How a sweep is laid out on the hardware (never changes its results).

    Attributes:
      mesh: session mesh (``None``: :func:`session_mesh` over all devices).
      session_chunk: sessions per device processed at once (``None``: all;
        ``"auto"``: from device memory, see :func:`auto_session_chunk`).
      remat: rematerialise the rollout in the policy gradient.
    """

    mesh: Mesh | None = None
    session_chunk: int | str | None = None
    remat: bool = False

    def __post_init__(self):
        c = self.session_chunk
        if not (c is None or c == "auto" or (isinstance(c, int) and not isinstance(c, bool) and c >= 1)):
            raise ValueError(f"session_chunk must be a positive int, 'auto' or None, got {c!r}")

    def resolved_mesh(self) -> Mesh:
        return self.mesh if self.mesh is not None else session_mesh()


def _pad_rows(a: np.ndarray, n_pad: int) -> np.ndarray:
    if a.shape[0] == n_pad:
        return a
    if a.shape[0] == 0:
        raise ValueError("cannot pad an empty session axis")
    extra = np.repeat(a[-1:], n_pad - a.shape[0], axis=0)
    return np.concatenate([a, extra], axis=0)


class SessionLayout:
    """``n`` sessions on a mesh's session axis, padded to ``n_pad`` (multiple of its size).

    ``put`` turns host pytrees with leading axis ``n`` into global arrays
    (``n_pad`` rows, sharded on the session axis); ``get`` brings global
    outputs back to host numpy with the padding dropped (gathering across
    processes: every process must call it). ``mesh=None`` is the plain
    single-device layout (no padding, no sharding).
    """

    def __init__(self, n: int, mesh: Mesh | None):
        if n < 1:
            raise ValueError(f"SessionLayout needs n >= 1, got {n}")
        self.n, self.mesh = n, mesh
        size = 1 if mesh is None else mesh.size
        self.n_pad = -(-n // size) * size
        self.sharding = None if mesh is None else NamedSharding(mesh, P(AXIS))
        self.replicated = None if mesh is None else NamedSharding(mesh, P())

    def put(self, tree: Any) -> Any:
        if self.mesh is None:
            return jax.tree_util.tree_map(jax.numpy.asarray, tree)

        def one(a):
            host = np.asarray(a)
            if host.ndim == 0 or host.shape[0] != self.n:
                raise ValueError(f"expected a leading session axis of {self.n}, got shape {host.shape}")
            host = _pad_rows(host, self.n_pad)
            return jax.make_array_from_callback(host.shape, self.sharding, lambda idx: host[idx])

        return jax.tree_util.tree_map(one, tree)

    def replicate(self, tree: Any) -> Any:
        """Same host data on every device (e.g. the env parameters)."""
        if self.mesh is None:
            return tree

        def one(a):
            host = np.asarray(a)
            return jax.make_array_from_callback(host.shape, self.replicated, lambda idx: host[idx])

        return jax.tree_util.tree_map(one, tree)

    def get(self, tree: Any) -> Any:
        return jax.tree_util.tree_map(lambda a: a[: self.n], gather_to_host(tree))


# --------------------------------------------------------------------------- programs


def batch_sessions(f: Callable, in_axes: Sequence[int | None], chunk: int | None = None) -> Callable:
    """``f`` of one session -> function of a leading session axis on the args with axis 0.

    ``chunk=None``: one ``vmap``; else ``lax.map(batch_size=chunk)`` (``chunk``
    sessions at a time, the remainder in one smaller batch).
    """
    in_axes = tuple(in_axes)
    if not chunk:
        return jax.vmap(f, in_axes=in_axes)

    def g(*args):
        batched = tuple(a for a, ax in zip(args, in_axes) if ax == 0)

        def one(bs):
            it = iter(bs)
            return f(*[next(it) if ax == 0 else a for a, ax in zip(args, in_axes)])

        return jax.lax.map(one, batched, batch_size=int(chunk))

    return g


def shard_sessions(fn: Callable, mesh: Mesh | None, replicated_args: Sequence[int], n_args: int) -> Callable:
    """``jit`` of ``fn`` (args/outputs with a leading session axis, except the
    ``replicated_args``) split over the mesh's session axis with ``shard_map``."""
    if mesh is None:
        return jax.jit(fn)
    in_specs = tuple(P() if i in replicated_args else P(AXIS) for i in range(n_args))
    return jax.jit(jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=P(AXIS), check_vma=False))


def memory_limit(device: jax.Device | None = None) -> int | None:
    """The device's memory limit in bytes, or None where the backend reports none (CPU)."""
    device = device or jax.local_devices()[0]
    try:
        stats = device.memory_stats()
    except Exception:  # some backends raise instead of returning None
        return None
    return int(stats["bytes_limit"]) if stats and stats.get("bytes_limit") else None


def auto_session_chunk(jitted: Callable, args: tuple, sessions_per_device: int,
                       device: jax.Device | None = None, fraction: float = 0.8) -> int | None:
    """Sessions per device that fit ``fraction`` of the free device memory.

    Compiles ``jitted`` for ``args`` (concrete or ``ShapeDtypeStruct``) and
    scales its ``memory_analysis()`` temporaries (roughly linear in the
    session batch). ``None`` (no chunking) when everything fits or the
    backend reports no memory limit (CPU).
    """
    device = device or jax.local_devices()[0]
    if memory_limit(device) is None:
        return None
    stats = device.memory_stats()
    budget = fraction * (stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    ma = jitted.lower(*args).compile().memory_analysis()
    if ma is None:
        return None
    fixed = ma.argument_size_in_bytes + ma.output_size_in_bytes
    temp = ma.temp_size_in_bytes
    if fixed + temp <= budget:
        return None
    per_session = max(temp / max(sessions_per_device, 1), 1.0)
    return max(1, min(sessions_per_device, int((budget - fixed) // per_session)))
