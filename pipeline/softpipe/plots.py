"""Figures of one trial, built from arrays (no file I/O): matplotlib, Agg backend.

- :func:`fig_trajectory`: Fig. 5 style: x, y, z and the tip z-axis direction over time,
  ground truth solid, SLAM dashed, projected dotted.
- :func:`fig_errors`: translation and z-axis angle error over time, SLAM and projected.
- :func:`fig_shape`: 3-D backbone at a few instants with the camera frames (Fig. 2 style),
  the estimate beside the ground truth.
- :func:`fig_sync`: the camera-to-mocap cross-correlation with the chosen offset.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from softpipe.geometry import matrix_from_quat_wxyz

STYLE = {"groundtruth": "-", "slam": "--", "projected": ":"}
COLOR = {"groundtruth": "black", "slam": "tab:orange", "projected": "tab:blue"}
LABEL = {"groundtruth": "ground truth", "slam": "SLAM", "projected": "projected (PCC)"}


def zaxis(quat_wxyz: NDArray[np.float64]) -> NDArray[np.float64]:
    """Third rotation columns (N, 3) of quaternions (N, 4) wxyz; NaN rows stay NaN."""
    out = np.full((len(quat_wxyz), 3), np.nan)
    ok = np.all(np.isfinite(quat_wxyz), axis=1)
    if ok.any():
        out[ok] = matrix_from_quat_wxyz(quat_wxyz[ok])[:, :, 2]
    return out


def fig_trajectory(series: Mapping[str, Mapping[str, NDArray[np.float64]]], title: str) -> Figure:
    """``series[kind] = {"t_s": (N,), "pose": (N, 7)}`` for kind in groundtruth/slam/projected."""
    fig, axes = plt.subplots(2, 3, figsize=(11, 5.2), sharex=True, constrained_layout=True)
    names = ("x", "y", "z")
    for kind, data in series.items():
        t, pose = data["t_s"], data["pose"]
        z = zaxis(pose[:, 3:])
        for j in range(3):
            axes[0, j].plot(t, pose[:, j], STYLE[kind], color=COLOR[kind], lw=1.4, label=LABEL[kind])
            axes[1, j].plot(t, z[:, j], STYLE[kind], color=COLOR[kind], lw=1.4)
    for j, n in enumerate(names):
        axes[0, j].set_ylabel(f"{n} [m]")
        axes[1, j].set_ylabel(f"tip z-axis, {n} component")
        axes[1, j].set_xlabel("time [s]")
        for i in range(2):
            axes[i, j].grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(title, fontsize=10)
    return fig


def fig_errors(errors: Mapping[str, Mapping[str, NDArray[np.float64]]], title: str) -> Figure:
    """``errors[kind] = {"t_s", "e_t_m", "e_theta_z_rad"}`` for kind in slam/projected."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.0), constrained_layout=True)
    for kind, data in errors.items():
        axes[0].plot(data["t_s"], 1000 * data["e_t_m"], STYLE[kind], color=COLOR[kind], label=LABEL[kind])
        axes[1].plot(data["t_s"], np.degrees(data["e_theta_z_rad"]), STYLE[kind], color=COLOR[kind])
    axes[0].set_ylabel("translation error [mm]")
    axes[1].set_ylabel("tip z-axis angle error [deg]")
    for ax in axes:
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    return fig


def fig_shape(
    backbones: Mapping[str, Mapping[int, NDArray[np.float64]]],
    camera_poses: Mapping[str, Mapping[int, NDArray[np.float64]]],
    title: str,
) -> Figure:
    """3-D backbones: ``backbones[kind][frame] = (M, 3)`` points; ``camera_poses[kind][frame] = (nC, 7)``."""
    fig = plt.figure(figsize=(6.5, 5.5), constrained_layout=True)
    ax: Any = fig.add_subplot(projection="3d")
    colors = plt.get_cmap("viridis")
    frames = sorted(
        {f for per in backbones.values() for f in per} | {f for p in camera_poses.values() for f in p}
    )
    scale = 0.0
    for kind_style, kind in (("-", "estimate"), ("--", "truth")):
        for k, frame in enumerate(frames):
            pts = backbones.get(kind, {}).get(frame)
            if pts is None:
                continue
            c = colors(k / max(1, len(frames) - 1))
            ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], kind_style, color=c, lw=2 if kind == "estimate" else 1)
            scale = max(scale, float(np.nanmax(np.abs(pts))) if pts.size else 0.0)
    axis_len = 0.15 * (scale or 0.1)
    for kind, per in camera_poses.items():
        for poses in per.values():
            for pose in np.atleast_2d(poses):
                if not np.all(np.isfinite(pose)):
                    continue
                R = matrix_from_quat_wxyz(pose[3:])
                for j, col in enumerate(("red", "green", "blue")):
                    end = pose[:3] + axis_len * R[:, j]
                    ax.plot(
                        *zip(pose[:3], end, strict=True),
                        color=col,
                        lw=1.5 if kind == "groundtruth" else 0.8,
                        alpha=1.0 if kind == "groundtruth" else 0.6,
                    )
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(
        title + "\nbackbone: estimate solid, truth dashed; camera axes x/y/z = red/green/blue", fontsize=9
    )
    try:
        ax.set_box_aspect((1, 1, 1))
    except (AttributeError, TypeError):  # older matplotlib
        pass
    lim = scale or 0.1
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_zlim(-0.1 * lim, 1.1 * lim)
    return fig


def fig_sync(lags_s: Sequence[float], correlation: Sequence[float], offset_s: float, title: str) -> Figure:
    fig, ax = plt.subplots(figsize=(6.5, 2.6), constrained_layout=True)
    ax.plot(lags_s, correlation, color="tab:blue", lw=1)
    ax.axvline(offset_s, color="tab:red", ls="--", label=f"offset {offset_s * 1000:.1f} ms")
    ax.set_xlabel("t_mocap - t_camera [s]")
    ax.set_ylabel("rotation-rate correlation")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    return fig
