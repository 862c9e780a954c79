"""Figures of an opening run, like the paper's Fig. 5 and Fig. 6, plus the grasp forces."""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")   # files only: no display on a service host
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

# Columns of Recording.phase() arrays.
T, DOOR, RADIAL, VERTICAL, TANGENTIAL, BX, BY, BYAW = range(8)
Q = slice(8, 13)


def _door_u(angle: np.ndarray | float, side: str) -> np.ndarray:
    s = 1.0 if side == "left" else -1.0
    return np.stack([-np.sin(angle), -s * np.cos(angle)], axis=-1)


def top_view(rec, result: dict, path: Path, side: str) -> Path:
    """Fig. 5: the base and the arm seen from above at several door angles."""
    pull, arm = rec.phase("pull")
    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    leaf = result["truth"]["radius_m"] + 0.08
    align, _ = rec.phase("align")
    if len(align):
        ax.plot(align[:, BX], align[:, BY], ":", color="0.4", lw=1.2, label="alignment, door at rest (J1)")
    ax.plot(pull[:, BX], pull[:, BY], "-", color="0.6", lw=1, label="base path (J1)")
    picks = np.linspace(0, len(pull) - 1, 7).astype(int) if len(pull) else []
    colors = plt.cm.viridis(np.linspace(0, 1, len(picks)))
    for k, c in zip(picks, colors):
        u = _door_u(pull[k, DOOR], side)
        ax.plot([0, leaf * u[0]], [0, leaf * u[1]], "-", color=c, lw=3, alpha=0.7)
        a = arm[k]
        ax.plot(a[:, 0], a[:, 1], "o-", color=c, ms=3, lw=1.5)
        x, y, yaw = pull[k, BX], pull[k, BY], pull[k, BYAW]
        box = np.array([[0.35, 0.275], [-0.35, 0.275], [-0.35, -0.275], [0.35, -0.275], [0.35, 0.275]])
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        b = box @ R.T + [x, y]
        ax.plot(b[:, 0], b[:, 1], "-", color=c, lw=0.8)
        ax.annotate(f"{math.degrees(pull[k, DOOR]):.0f}°", (leaf * u[0], leaf * u[1]), fontsize=8, color=c)
    ax.plot([0], [0], "ks", label="hinge")
    ax.set_aspect("equal")
    ax.set_xlabel("x in G (m)")
    ax.set_ylabel("y in G (m)")
    ax.set_title(f"Top view during opening ({result['strategy']})")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def joint_angles(rec, result: dict, path: Path) -> Path:
    """Fig. 6: the joint angles against the door opening angle."""
    pull, _ = rec.phase("pull")
    fig, ax = plt.subplots(figsize=(7, 4))
    door = np.degrees(pull[:, DOOR])
    for i in range(5):
        ax.plot(door, np.degrees(pull[:, 8 + i]), label=f"J{i + 1}")
    ax.set_xlabel("door opening angle (deg)")
    ax.set_ylabel("joint angle (deg)")
    ax.set_title("Joint angles vs door angle")
    ax.legend(ncol=5, fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def forces(rec, result: dict, path: Path) -> Path:
    """The grasp force the robot exerts on the knob, split as the paper's Fig. 4."""
    pull, _ = rec.phase("pull")
    fig, ax = plt.subplots(figsize=(7, 4))
    door = np.degrees(pull[:, DOOR])
    ax.plot(door, pull[:, TANGENTIAL], label="tangential (useful pull)")
    ax.plot(door, pull[:, RADIAL], label="radial (internal)")
    ax.plot(door, pull[:, VERTICAL], label="vertical (internal)")
    ax.set_xlabel("door opening angle (deg)")
    ax.set_ylabel("force on the knob (N)")
    ax.set_title(f"Grasp forces while pulling ({result['strategy']}, hinge error "
                 f"{result['hinge_error_mm']:g} mm)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_figures(rec, result: dict, directory: Path, side: str = "left") -> list[Path]:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tag = f"{result['strategy']}"
    return [top_view(rec, result, directory / f"fig5_top_view_{tag}.png", side),
            joint_angles(rec, result, directory / f"fig6_joint_angles_{tag}.png"),
            forces(rec, result, directory / f"grasp_forces_{tag}.png")]
