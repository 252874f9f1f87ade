"""The paper's figures from a :class:`~aerobat_mj.trajectory.Trajectory`, as PNG files.

Matplotlib's Agg canvas is used directly (no pyplot, no display, no global
backend switch).  Every file is written atomically (temporary name in the same
directory, then ``os.replace``).

Each figure is built by a ``*_figure`` function (a :class:`~matplotlib.figure.Figure`) and written
by its ``plot_*`` function.

* :func:`plot_gait` — Fig. 5: torso Euler angles, angular momentum Π, torso
  linear velocity and joint angles during the flapping gait.
* :func:`plot_perching` — Fig. 6: roll rate ω_B,x against its target φ̇_r,
  and the Euler angles, during the open-loop perching manoeuvre.
* :func:`plot_control` — Fig. 7: the closed-loop (PID) run: the same plus the
  joint offsets the controller applies.

Units on the axes: s, deg, deg/s, kg·m²/s, m/s.  Euler angles are roll,
pitch, yaw (ZYX), unwrapped in time so a 180° roll is drawn continuously.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ._atomic import atomic_output, check_output_path
from .gait import JOINT_ORDER, FlappingGait, Gait, RollTarget
from .trajectory import Trajectory

__all__ = ["plot_gait", "plot_perching", "plot_control", "gait_figure", "perching_figure", "control_figure",
           "joint_offsets", "roll_target_of", "has_perching", "NO_PERCHING"]

_XYZ = ("x", "y", "z")
_EULER = ("roll φ", "pitch θ", "yaw ψ")
_JOINT_LABELS = ("plunge θp", "mediolateral θm", "elbow θe", "feathering θf")
_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def _check_traj(traj: Trajectory) -> None:
    if not isinstance(traj, Trajectory):
        raise TypeError(f"expected an aerobat_mj.trajectory.Trajectory, got {type(traj).__name__}")
    if len(traj) < 2:
        raise ValueError(f"the trajectory has {len(traj)} sample(s); a plot needs at least 2")


NO_PERCHING = "this run has no perching manoeuvre: no roll target to track"
"""The note a perching or control figure carries for a run whose gait has no perching offset."""


def has_perching(traj: Trajectory) -> bool | None:
    """Whether the run's gait (``traj.meta["gait"]``, :func:`aerobat_mj.gait.describe_gait`) carries a
    perching offset anywhere in it; None when the trajectory does not say (no gait in its meta)."""
    gait = traj.meta.get("gait") if isinstance(traj.meta, dict) else None
    if not isinstance(gait, dict):
        return None

    def walk(d) -> bool:
        if isinstance(d, dict):
            return d.get("type") == "PerchingGait" or any(walk(v) for v in d.values())
        return False

    return walk(gait)


def roll_target_of(traj: Trajectory, roll_target: RollTarget | None = None) -> RollTarget | None:
    """The roll target to plot: ``roll_target`` if given, else ``traj.meta['roll_target']``
    (a dict of :class:`~aerobat_mj.gait.RollTarget` fields) if present, else None for a run whose
    gait has no perching offset (:func:`has_perching`), else ``RollTarget()`` (the paper's t0 and
    T = 0.2 s)."""
    if roll_target is not None:
        return roll_target
    spec = traj.meta.get("roll_target") if isinstance(traj.meta, dict) else None
    if isinstance(spec, dict):
        return RollTarget(**{k: spec[k] for k in ("t0", "T", "literal", "sign") if k in spec})
    if has_perching(traj) is False:
        return None
    return RollTarget()


def joint_offsets(traj: Trajectory, base_gait: Gait | None = None) -> np.ndarray:
    """Joint offsets θ_c − θ_base (N, 8), rad, paper order: what the controller (or
    the perching offset) adds to the base flapping gait (default ``FlappingGait.paper()``)."""
    base = FlappingGait.paper() if base_gait is None else base_gait
    return np.asarray(traj.target, dtype=float) - base(np.asarray(traj.time, dtype=float))[0]


def _euler_deg(traj: Trajectory) -> np.ndarray:
    return np.rad2deg(np.unwrap(np.asarray(traj.euler, dtype=float), axis=0))


def _save(fig: Figure, p: Path) -> Path:
    FigureCanvasAgg(fig)
    with atomic_output(p) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    return p


def _new_figure(rows: int, title: str) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(8.0, 2.3 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, 1, sharex=True))
    fig.suptitle(title)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time t [s]")
    return fig, axes


def _panel_euler(ax, traj: Trajectory) -> None:
    e = _euler_deg(traj)
    for j in range(3):
        ax.plot(traj.time, e[:, j], color=_COLORS[j], label=_EULER[j])
    ax.set_ylabel("Euler angle [deg]")
    ax.legend(loc="best", fontsize="small", ncol=3)


def _panel_joints(ax, t: np.ndarray, theta: np.ndarray, ylabel: str) -> None:
    th = np.rad2deg(theta)
    for j in range(4):
        ax.plot(t, th[:, j], color=_COLORS[j], label=_JOINT_LABELS[j])
        ax.plot(t, th[:, j + 4], color=_COLORS[j], ls="--")
    ax.plot([], [], color="0.3", ls="-", label="left wing")
    ax.plot([], [], color="0.3", ls="--", label="right wing")
    ax.set_ylabel(ylabel)
    ax.legend(loc="best", fontsize="x-small", ncol=3, framealpha=0.8)


def _panel_roll_rate(ax, traj: Trajectory, target: RollTarget | None) -> None:
    t = np.asarray(traj.time, dtype=float)
    ax.plot(t, np.rad2deg(traj.omega_body[:, 0]), color="tab:blue", label="ω_B,x (simulated)")
    if target is None:
        ax.set_title(NO_PERCHING, fontsize="small")
        ax.set_ylabel("roll rate [deg/s]")
        ax.legend(loc="best", fontsize="small")
        return
    ax.plot(t, np.rad2deg(target.rate(t)), color="k", ls="--", label="φ̇_r (target)")
    win = target.window(t)
    if np.any(win):
        ax.axvspan(target.t0, target.t0 + 2.0 * target.T, color="0.85", alpha=0.5, lw=0, label="cost window")
    ax.set_ylabel("roll rate [deg/s]")
    ax.legend(loc="best", fontsize="small")


def _plot_roll_reference(ax, traj: Trajectory, target: RollTarget | None) -> None:
    """φ_r, shifted to start at the run's initial roll (φ_r itself spans −90°..+90°); nothing without a target."""
    if target is None:
        ax.legend(loc="best", fontsize="small", ncol=2)
        return
    t = np.asarray(traj.time, dtype=float)
    ref = target.angle(t) - target.angle(t[0]) + np.unwrap(np.asarray(traj.euler, dtype=float)[:, 0])[0]
    ax.plot(t, np.rad2deg(ref), color="k", ls=":", label="φ_r target (from initial roll)")
    ax.legend(loc="best", fontsize="small", ncol=2)


def gait_figure(traj: Trajectory) -> Figure:
    """Fig. 5 as a matplotlib :class:`~matplotlib.figure.Figure`: four panels over time — torso Euler
    angles (deg), Π = angular momentum about the CoM (kg·m²/s, world frame), torso linear velocity
    ṗ_B (m/s, world frame) and the joint angles (deg; left solid, right dashed)."""
    _check_traj(traj)
    fig, ax = _new_figure(4, "Flapping gait (paper Fig. 5)")
    _panel_euler(ax[0], traj)
    for j in range(3):
        ax[1].plot(traj.time, traj.angular_momentum[:, j], color=_COLORS[j], label=f"Π_{_XYZ[j]}")
    ax[1].set_ylabel("Π [kg·m²/s]")
    ax[1].legend(loc="best", fontsize="small", ncol=3)
    ax[1].ticklabel_format(axis="y", style="sci", scilimits=(-3, 3))
    v = traj.body_vel
    for j in range(3):
        ax[2].plot(traj.time, v[:, j], color=_COLORS[j], label=f"ṗ_B,{_XYZ[j]}")
    ax[2].set_ylabel("velocity [m/s]")
    ax[2].legend(loc="best", fontsize="small", ncol=3)
    _panel_joints(ax[3], traj.time, traj.joints, "joint angle [deg]")
    return fig


def perching_figure(traj: Trajectory, roll_target: RollTarget | None = None) -> Figure:
    """Fig. 6 as a Figure: roll rate ω_B,x (deg/s) against the target φ̇_r of
    :class:`~aerobat_mj.gait.RollTarget` (shaded: its cost window [t0, t0 + 2T]), and the
    torso Euler angles (deg) with the target roll φ_r (shifted to start at the run's
    initial roll, since φ_r itself runs from −90° to +90°).

    Args:
        roll_target: default :func:`roll_target_of` (``traj.meta`` or the paper's).
    """
    _check_traj(traj)
    target = roll_target_of(traj, roll_target)
    fig, ax = _new_figure(2, "Perching roll (paper Fig. 6)")
    _panel_roll_rate(ax[0], traj, target)
    _panel_euler(ax[1], traj)
    _plot_roll_reference(ax[1], traj, target)
    return fig


def control_figure(traj: Trajectory, roll_target: RollTarget | None = None, *, base_gait: Gait | None = None,
                   offsets: np.ndarray | None = None) -> Figure:
    """Fig. 7 as a Figure: the closed-loop (PID) roll — roll rate vs target (deg/s), Euler angles
    (deg) and the joint offsets (deg) the controller adds to the base gait.

    Args:
        roll_target: default :func:`roll_target_of`.
        base_gait: the gait the offsets are taken from (default ``FlappingGait.paper()``).
        offsets: (N, 8) joint offsets in rad, paper order, to plot instead of
            :func:`joint_offsets` ``(traj, base_gait)``.
    """
    _check_traj(traj)
    target = roll_target_of(traj, roll_target)
    d = joint_offsets(traj, base_gait) if offsets is None else np.asarray(offsets, dtype=float)
    if d.shape != (len(traj), len(JOINT_ORDER)):
        raise ValueError(f"offsets must have shape ({len(traj)}, 8) in rad, got {d.shape}")
    fig, ax = _new_figure(3, "Closed-loop roll control (paper Fig. 7)")
    _panel_roll_rate(ax[0], traj, target)
    _panel_euler(ax[1], traj)
    _plot_roll_reference(ax[1], traj, target)
    _panel_joints(ax[2], traj.time, d, "joint offset [deg]")
    return fig


def plot_gait(traj: Trajectory, path: str | os.PathLike) -> Path:
    """:func:`gait_figure` (Fig. 5) written as a PNG; returns its path."""
    _check_traj(traj)
    p = check_output_path(path, (".png",))
    return _save(gait_figure(traj), p)


def plot_perching(traj: Trajectory, path: str | os.PathLike, roll_target: RollTarget | None = None) -> Path:
    """:func:`perching_figure` (Fig. 6) written as a PNG; returns its path."""
    _check_traj(traj)
    p = check_output_path(path, (".png",))
    return _save(perching_figure(traj, roll_target), p)


def plot_control(traj: Trajectory, path: str | os.PathLike, roll_target: RollTarget | None = None, *,
                 base_gait: Gait | None = None, offsets: np.ndarray | None = None) -> Path:
    """:func:`control_figure` (Fig. 7) written as a PNG; returns its path."""
    _check_traj(traj)
    p = check_output_path(path, (".png",))
    return _save(control_figure(traj, roll_target, base_gait=base_gait, offsets=offsets), p)
