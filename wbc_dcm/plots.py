"""Matplotlib figures (Agg backend, headless): the plan's top view and time plots, and the paper's
Figures 7-11 for closed-loop runs. World frame: x forward (sagittal), y left (coronal)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_feet(ax, feet: np.ndarray, sole_size, **kw) -> None:
    """``feet`` rows: (side 0=left 1=right, x, y, z, yaw, ...)."""
    from matplotlib.patches import Polygon

    from .lipm import foot_corners

    for f in feet:
        corners = foot_corners(f[1:3], f[4], *sole_size)
        color = "tab:blue" if f[0] == 0 else "tab:red"
        ax.add_patch(Polygon(corners, closed=True, fc=color, alpha=kw.get("alpha", 0.12), ec="none"))
        ax.add_patch(Polygon(corners, closed=True, fill=False, ec=kw.get("ec", color), lw=kw.get("lw", 0.8),
                             ls=kw.get("ls", "-"), alpha=0.6))


def plot_plan(path: str | Path, plan: dict, sole_size=(0.22, 0.12)) -> None:
    """Top view (footsteps, CoP, DCM, CoM paths) and x / y against time of a ``wbc-dcm plan`` export."""
    plt = _plt()
    fig = plt.figure(figsize=(12, 8))
    ax = fig.add_subplot(2, 1, 1)
    _draw_feet(ax, plan["footsteps"], sole_size)
    ax.plot(plan["cop"][:, 0], plan["cop"][:, 1], color="tab:green", lw=1.2, label="CoP reference")
    ax.plot(plan["dcm"][:, 0], plan["dcm"][:, 1], color="tab:orange", lw=1.2, label="DCM reference")
    ax.plot(plan["com"][:, 0], plan["com"][:, 1], color="k", lw=1.0, label="CoM")
    ax.plot(plan["step_cop"][:, 0], plan["step_cop"][:, 1], "x", color="tab:purple", label="step CoP r_i (eq. 9)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("DCM plan: top view (blue left foot, red right foot)")
    ax.legend(loc="upper right", fontsize=8)
    t = plan["t"]
    for i, lab in enumerate(("x", "y")):
        a = fig.add_subplot(2, 2, 3 + i)
        for w in plan["blend"]:
            a.axvspan(w[0], w[1], color="0.9", lw=0)
        a.plot(t, plan["cop"][:, i], color="tab:green", label="CoP")
        a.plot(t, plan["dcm"][:, i], color="tab:orange", label="DCM")
        a.plot(t, plan["com"][:, i], color="k", lw=0.8, label="CoM")
        a.set_xlabel("t (s)  (grey: double support, Hermite blend)")
        a.set_ylabel(f"{lab} (m)")
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
