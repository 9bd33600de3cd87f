"""Figures and clips of skill-graph runs (matplotlib, Agg backend: headless, no GL).

* :func:`draw_scene`: 2-D side view (hole frame, mm) of the hole, the peg, the
  gripper and the arm block at one ``qpos``, the paper's Fig. 3 drawing.
* :func:`write_clip`: a GIF (matplotlib's PillowWriter) of one run from its
  ``qpos_trace`` / ``node_trace`` / ``obs_trace`` (a :class:`GraphResult`'s).
* :func:`plot_trajectory`: y, z, alpha of the peg tip against time with the
  primitives shaded (Fig. 3's analogue as a time series).
* :func:`render_snapshots`: MuJoCo offscreen side views at every primitive's
  start (needs a GL context: MUJOCO_GL=egl or osmesa); False where unavailable.
* :func:`plot_graph_success`: bar chart of the skill graph's per-primitive and
  end-to-end success per variant with Wilson 95 % intervals (from
  :func:`softpeg_jax.envs.skill_graph.summarise_graph`).

Every function takes numpy arrays (``jax.tree_util.tree_map(np.asarray, res)``)
and writes one file.
"""

from __future__ import annotations

import os
import sys
from typing import Mapping, Sequence

import numpy as np

from softpeg_jax.names import LEARNED, ORDER

NODE_COLORS = ("#dddddd", "#f2e6c9", "#cfe3f5", "#d8f0d0", "#f5d0d0")  # approach .. insertion


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _geometry(config, params):
    from softpeg_jax.envs.model import PegConfig, default_params

    c = config if config is not None else PegConfig()
    p = params if params is not None else default_params(c)
    f = lambda x: float(np.asarray(x))  # noqa: E731
    return c, dict(width=f(p.peg_width), clearance=f(p.clearance), depth=f(p.hole_depth),
                   hole_y=f(p.hole_y))


def _box(cy, cz, half_w, half_h, angle=0.0):
    """Corners (5, 2) of a box centred at (cy, cz), rotated by angle about +x."""
    loc = np.array([[-half_w, -half_h], [half_w, -half_h], [half_w, half_h], [-half_w, half_h],
                    [-half_w, -half_h]])
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    return loc @ rot.T + np.array([cy, cz])


def draw_scene(ax, qpos, config=None, params=None, title: str | None = None):
    """Draw the scene at ``qpos`` (5,) [arm_y, arm_z, wrist_y, wrist_z, wrist_a] on ``ax``.

    Hole frame in mm: y from the hole axis, z from the surface top. Draws the
    surface blocks and the slot, the arm block (blue, outline), the wrist
    frame (dashed: the wrist's slide range), the springs (arm to wrist), the
    gripper and the peg (rotated by wrist_a) and the peg tip centre.
    ``config``/``params``: PegConfig / one PegParams set (defaults: the defaults).
    """
    c, g = _geometry(config, params)
    q = np.asarray(qpos, float).reshape(-1)
    if q.shape != (5,):
        raise ValueError(f"qpos must have 5 entries [arm_y, arm_z, wrist_y, wrist_z, wrist_a], got {q.shape}")
    mm = 1e3
    ay, az, wy, wz, a = q[0] - g["hole_y"], q[1], q[2], q[3], q[4]
    hw = 0.5 * (g["width"] + g["clearance"])
    s, d = c.surface_half_len, g["depth"]
    brown, dark = "#8c7355", "#735c40"
    ax.fill_between([-(hw + s) * mm, -hw * mm], [-d * mm] * 2, [0, 0], color=brown, lw=0)
    ax.fill_between([hw * mm, (hw + s) * mm], [-d * mm] * 2, [0, 0], color=brown, lw=0)
    ax.fill_between([-(hw + s) * mm, (hw + s) * mm], [(-d - 0.01) * mm] * 2, [-d * mm] * 2, color=dark, lw=0)
    # arm block and the wrist frame around the arm's wrist point
    arm = _box(ay, az + 0.012, 0.02, 0.008) * mm
    ax.plot(arm[:, 0], arm[:, 1], color="#4d4dcc", lw=1.2)
    fr = _box(ay, az, c.wrist_range_y + c.gripper_width / 2, c.wrist_range_z + c.gripper_height / 2) * mm
    ax.plot(fr[:, 0], fr[:, 1], color="#4d4dcc", lw=0.6, ls="--")
    # wrist point, springs, gripper, peg
    py, pz = ay + wy, az + wz
    ax.plot([ay * mm, py * mm], [(az + 0.004) * mm, pz * mm], color="#999999", lw=0.8, ls=":")
    ca, sa = np.cos(a), np.sin(a)
    off = lambda dz: (py - dz * sa, pz + dz * ca)  # noqa: E731  point at local (0, dz), rotated
    gc = off(-c.gripper_height / 2)
    grip = _box(gc[0], gc[1], c.gripper_width / 2, c.gripper_height / 2, a) * mm
    ax.fill(grip[:, 0], grip[:, 1], color="#4d4d4d")
    pc = off(-c.gripper_height - c.peg_length / 2)
    peg = _box(pc[0], pc[1], g["width"] / 2, c.peg_length / 2, a) * mm
    ax.fill(peg[:, 0], peg[:, 1], color="#d99933")
    tip = off(-c.gripper_height - c.peg_length)
    ax.plot([tip[0] * mm], [tip[1] * mm], "k.", ms=3)
    ax.set_aspect("equal")
    ax.set_xlim(-32, 24)
    ax.set_ylim(-18, 76)
    ax.set_xlabel("y [mm]")
    ax.set_ylabel("z [mm]")
    if title:
        ax.set_title(title, fontsize=8)


def _active(node_trace, n):
    if node_trace is None:
        return np.arange(n)
    nodes = np.asarray(node_trace).reshape(-1)
    if nodes.shape[0] != n:
        raise ValueError(f"node_trace has {nodes.shape[0]} steps, qpos_trace {n}")
    return np.flatnonzero(nodes >= 0)


def write_clip(path: str, qpos_trace, node_trace=None, obs_trace=None, config=None, params=None,
               dt: float | None = None, stride: int = 1, fps: float | None = None,
               title: str = "skill graph") -> int:
    """Write a GIF of one run, one frame per ``stride`` active control steps.

    Args:
      path: output file (.gif).
      qpos_trace: (S, 5) qpos after every control step (``GraphResult.qpos_trace``).
      node_trace: (S,) node per step (-1 = finished: those steps are left out);
        None: every step is a frame.
      obs_trace: (S, 6) observations, shown in the frame titles (y, z mm, alpha deg).
      config, params: the scene's PegConfig / PegParams (defaults: the defaults).
      dt: control period, s (default config.dt) for the time stamps.
      stride: keep every stride-th active step (>= 1).
      fps: frames per second of the GIF (default real time: 1 / (dt * stride)).
      title: prefix of each frame's title.
    Returns: the number of frames written (>= 1).
    Raises: ValueError for mismatched traces, a bad stride, or no active step.
    """
    from matplotlib.animation import PillowWriter

    plt = _plt()
    c, _ = _geometry(config, params)
    dt = c.dt if dt is None else float(dt)
    q = np.asarray(qpos_trace, float)
    if q.ndim != 2 or q.shape[1] != 5:
        raise ValueError(f"qpos_trace must have shape (steps, 5), got {q.shape}")
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
    steps = _active(node_trace, q.shape[0])[::int(stride)]
    if steps.size == 0:
        raise ValueError("no active control step to draw")
    obs = None if obs_trace is None else np.asarray(obs_trace, float)
    nodes = None if node_trace is None else np.asarray(node_trace).reshape(-1)
    fps = 1.0 / (dt * stride) if fps is None else float(fps)
    fig, ax = plt.subplots(figsize=(4.0, 4.8))
    writer = PillowWriter(fps=fps)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with writer.saving(fig, path, dpi=80):
        for i in steps:
            ax.clear()
            label = f"{title}  t = {(i + 1) * dt:.2f} s"
            if nodes is not None:
                label += f"  {ORDER[int(nodes[i])]}"
            if obs is not None:
                o = obs[i]
                label += f"\ny {o[0] * 1e3:+.1f} mm  z {o[1] * 1e3:+.1f} mm  α {np.rad2deg(o[2]):+.1f}°"
            draw_scene(ax, q[i], c, params, title=label)
            fig.tight_layout()
            writer.grab_frame()
    plt.close(fig)
    return int(steps.size)


def plot_trajectory(path: str, obs_trace, node_trace, dt: float, depth: float,
                    title: str = "Skill graph on the MJX compliant-wrist model (peg tip, hole frame)") -> None:
    """y, z, alpha of the peg tip (mm, mm, deg) against time, each node's steps shaded.

    Args: path (.png); obs_trace (S, 6); node_trace (S,) (-1 steps left out);
    dt control period, s; depth hole depth, m (dotted line on z).
    """
    plt = _plt()
    nodes = np.asarray(node_trace).reshape(-1)
    keep = nodes >= 0
    obs = np.asarray(obs_trace)[keep]
    nodes = nodes[keep]
    t = (np.arange(len(nodes)) + 1) * dt
    fig, axes = plt.subplots(3, 1, figsize=(7, 6.5), sharex=True)
    series = [(obs[:, 0] * 1e3, "y [mm]"), (obs[:, 1] * 1e3, "z [mm]"), (np.rad2deg(obs[:, 2]), "alpha [deg]")]
    starts = np.flatnonzero(np.diff(np.concatenate([[-1], nodes])) != 0)
    for ax, (v, lab) in zip(axes, series):
        ax.plot(t, v, "k.-", ms=3, lw=1)
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        for j, s in enumerate(starts):
            e = starts[j + 1] if j + 1 < len(starts) else len(nodes)
            ax.axvspan(t[s] - dt, t[e - 1], color=NODE_COLORS[nodes[s]], alpha=0.8, lw=0)
    for s in starts:
        axes[0].text(t[s] - dt + 0.01, axes[0].get_ylim()[1], ORDER[nodes[s]], va="top", fontsize=8)
    axes[1].axhline(0.0, color="brown", lw=0.8, ls="--")
    axes[1].axhline(-float(depth) * 1e3, color="brown", lw=0.8, ls=":")
    axes[2].set_xlabel(f"time [s] ({1.0 / dt:g} Hz control)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def render_snapshots(path: str, qpos_trace, node_trace, config=None) -> bool:
    """MuJoCo offscreen side views at the start of every node and at the end.

    Returns False (and writes nothing) if offscreen rendering is unavailable
    (headless without MUJOCO_GL=egl or osmesa).
    """
    import mujoco

    from softpeg_jax.envs import model as pm
    from softpeg_jax.envs.model import PegConfig

    plt = _plt()
    m = pm.build_mj_model(config if config is not None else PegConfig())
    try:
        r = mujoco.Renderer(m, 240, 320)
    except Exception as e:  # no GL context headless
        print(f"offscreen rendering unavailable ({type(e).__name__}: {e}); set MUJOCO_GL=egl or osmesa",
              file=sys.stderr)
        return False
    d = mujoco.MjData(m)
    nodes = np.asarray(node_trace).reshape(-1)
    keep = np.flatnonzero(nodes >= 0)
    idx = [int(np.flatnonzero(nodes == i)[0]) for i in range(len(ORDER)) if np.any(nodes == i)] + [int(keep[-1])]
    labels = [f"{n} (start)" for i, n in enumerate(ORDER) if np.any(nodes == i)] + ["end"]
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = [0.0, -0.004, 0.012]
    cam.distance, cam.azimuth, cam.elevation = 0.1, 180.0, 0.0  # looking along -x: +y to the right
    fig, axes = plt.subplots(1, len(idx), figsize=(2.4 * len(idx), 2.4))
    q = np.asarray(qpos_trace)
    for ax, i, lab in zip(np.atleast_1d(axes), idx, labels):
        d.qpos[:] = q[max(i - 1, 0)]  # state at the START of node i = qpos after the previous step
        mujoco.mj_forward(m, d)
        r.update_scene(d, camera=cam)
        ax.imshow(r.render())
        ax.set_title(lab, fontsize=8)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def plot_graph_success(path: str, summaries: Mapping[str, Mapping],
                       primitives: Sequence[str] = LEARNED,
                       title: str = "Learned skill graph: success per primitive (Wilson 95 % CI)") -> None:
    """Bar chart: per variant, each learned primitive's success from where the earlier
    nodes left the peg, and the end-to-end graph success, with Wilson intervals.

    Args:
      path: output file (.png).
      summaries: variant -> :func:`~softpeg_jax.envs.skill_graph.summarise_graph` dict
        (reads success_rate, ci95, primitive_success, primitive_ci95, runs).
      primitives: which primitives to show before the "graph" group.
    Raises: ValueError for no variants.
    """
    if not summaries:
        raise ValueError("summaries is empty: nothing to plot")
    plt = _plt()
    groups = list(primitives) + ["graph"]
    variants = list(summaries)
    width = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(groups), 3.6))
    x = np.arange(len(groups))
    colors = ("#1f5fbf", "#c0392b", "#27ae60", "#8e44ad")
    for j, v in enumerate(variants):
        s = summaries[v]
        rate, lo, hi = [], [], []
        for gname in groups:
            if gname == "graph":
                r, ci = s["success_rate"], s["ci95"]
            else:
                r, ci = s["primitive_success"].get(gname), s["primitive_ci95"].get(gname, [0.0, 1.0])
            r = np.nan if r is None else float(r)
            rate.append(r)
            lo.append(0.0 if np.isnan(r) else max(0.0, r - ci[0]))
            hi.append(0.0 if np.isnan(r) else max(0.0, ci[1] - r))
        pos = x - 0.4 + width * (j + 0.5)
        ax.bar(pos, np.nan_to_num(rate), width * 0.9, yerr=[lo, hi], capsize=3,
               color=colors[j % len(colors)], label=f"{v} ({s['runs']} runs)")
        for px, r in zip(pos, rate):
            if not np.isnan(r):
                ax.text(px, min(r, 1.0) + 0.02, f"{r:.2f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x)
    ax.set_xticklabels(groups)
    ax.set_ylim(0, 1.12)
    ax.set_ylabel("success rate")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=len(variants), frameon=False)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
