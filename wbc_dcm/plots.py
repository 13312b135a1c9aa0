"""Matplotlib figures: the plan's top view and time plots, the paper's Figures 7-11 for
closed-loop runs, the kinematic walk's tracking. World frame: x forward (sagittal), y left (coronal).

Each ``*_figure`` function returns a :class:`matplotlib.figure.Figure` made without pyplot: the
caller's backend is left alone (a notebook keeps its inline backend, a GUI session its windows) and
no figure stays open in pyplot's registry. Saving works headless (``fig.savefig(path)``: the file's
format picks its renderer). In a notebook a figure shows as a cell's value (through the inline
backend, or without one: :class:`ShownFigure` renders itself as PNG). The ``plot_*`` functions
are the CLI's: they draw, save to ``path`` and return the figure.

>>> from wbc_dcm.plots import run_figure
>>> fig = run_figure(result.log, result.summary)     # result = simulate(...)
>>> fig.savefig("run.png", dpi=100)
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # (no backend is chosen by importing it)

DPI = 100  # pixels per inch of the saved images (a 16 x 11 in run figure: 1600 x 1100 pixels)


class ShownFigure(Figure):
    """A :class:`~matplotlib.figure.Figure` that IPython shows as a PNG without any backend."""

    def _repr_png_(self) -> bytes:
        buf = io.BytesIO()
        self.savefig(buf, format="png", dpi=DPI)
        return buf.getvalue()


def _figure(figsize) -> ShownFigure:
    return ShownFigure(figsize=figsize)


def _save(fig, path) -> None:
    if path is not None:
        fig.savefig(path, dpi=DPI)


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


def plot_plan(path: str | Path | None, plan: dict, sole_size=(0.22, 0.12)):
    """:func:`plan_figure`, saved to ``path`` (None: not saved); returns the figure."""
    fig = plan_figure(plan, sole_size)
    _save(fig, path)
    return fig


def plan_figure(plan: dict, sole_size=(0.22, 0.12)):
    """Top view (footsteps, CoP, DCM, CoM paths) and x / y against time of a ``wbc-dcm plan`` export."""
    fig = _figure((12, 8))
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
    return fig


def plot_run(path: str | Path | None, log: dict, summary: dict, compare: dict | None = None):
    """:func:`run_figure`, saved to ``path`` (None: not saved); returns the figure."""
    fig = run_figure(log, summary, compare)
    _save(fig, path)
    return fig


def run_figure(log: dict, summary: dict, compare: dict | None = None):
    """The paper's figures for one closed-loop run (``log.npz`` arrays).

    Row 1: CoM in the coronal plane (y, Fig. 7), sagittal plane (x, Fig. 8) and its height (Fig. 9).
    Row 2: DCM x / y against reference and estimate; CoP x / y (true, commanded, reference) against
    the reference (Fig. 10-11). Row 3: top view of nominal, adapted and executed footsteps with the
    CoM, DCM and CoP paths. ``compare``: another run's log (e.g. EKF off) overlaid in grey.
    """
    t = log["t"]
    if len(t) == 0:  # stopped before its first tick: nothing to draw but why
        fig = _figure((8, 2))
        fig.text(0.5, 0.5, f"{summary.get('scenario', '')}: no samples ({summary.get('error') or 'zero duration'})",
                 ha="center", va="center")
        return fig
    fig = _figure((16, 11))
    axes = fig.subplots(3, 3)
    title = (f"{summary.get('scenario', '')} on {summary.get('robot', '')}: {summary.get('steps', 0)} steps, "
             f"{summary.get('distance', 0):.2f} m, max DCM error {100 * summary.get('max_dcm_error', 0):.1f} cm"
             + (f", FELL at {summary['fall_time']:.2f} s ({summary.get('fall_reason', '')})" if summary.get("fell") else ""))
    fig.suptitle(title)
    push_t = float(log["push_time"]) if "push_time" in log else None
    for ax, (i, lab, fig_n) in zip(axes[0], ((1, "CoM y (coronal) [m]", 7), (0, "CoM x (sagittal) [m]", 8),
                                              (2, "CoM z (height) [m]", 9))):
        ax.plot(t, log["com"][:, i], color="tab:red", label="CoM (true)")
        if i < 2 and "com_plan" in log:
            ax.plot(t, log["com_plan"][:, i], color="tab:orange", lw=0.8, label="CoM plan")
        ax.plot(t, log["com_cmd"][:, i], color="k", lw=0.7, ls="--", label="CoM command")
        if compare is not None:
            ax.plot(compare["t"], compare["com"][:, i], color="0.6", lw=0.8, label="comparison run")
        ax.set_title(f"Fig. {fig_n}")
        ax.set_ylabel(lab)
        ax.set_xlabel("t [s]")
        if push_t is not None:
            ax.axvline(push_t, color="m", lw=0.8, label="push")
        ax.legend(fontsize=7)
    for j, (i, lab) in enumerate(((0, "x"), (1, "y"))):
        ax = axes[1, j]
        ax.plot(t, log["dcm_ref"][:, i], color="tab:orange", label="DCM reference")
        ax.plot(t, log["dcm"][:, i], color="tab:red", lw=0.9, label="DCM (true)")
        ax.plot(t, log["dcm_est"][:, i], color="tab:blue", lw=0.7, label="DCM (estimate)")
        ax.plot(t, log["cop_ref"][:, i], color="tab:green", lw=0.8, ls="--", label="CoP reference")
        ax.set_ylabel(f"{lab} [m]")
        ax.set_xlabel("t [s]")
        ax.set_title(f"DCM {lab}: reference, truth, estimate")
        ax.legend(fontsize=7)
    ax = axes[1, 2]
    ax.plot(t, log["cop_ref"][:, 1], color="tab:green", label="CoP reference y")
    ax.plot(t, log["cop_cmd"][:, 1], color="tab:purple", lw=0.7, label="CoP MPC command y")
    ax.plot(t, log["cop"][:, 1], color="k", lw=0.6, label="CoP (true) y")
    if compare is not None:
        ax.plot(compare["t"], compare["cop"][:, 1], color="0.6", lw=0.6, label="comparison CoP y")
    ax.set_title("Fig. 11: CoP in the coronal plane")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=7)
    gs = axes[2, 0].get_gridspec()
    for a in axes[2]:
        a.remove()
    ax = fig.add_subplot(gs[2, :])
    sole = tuple(log["sole_size"]) if "sole_size" in log else (0.22, 0.12)
    if "footsteps_nominal" in log:
        _draw_feet(ax, log["footsteps_nominal"], sole, ec="0.5", ls=":", alpha=0.05)
    _draw_feet(ax, log["footsteps_planned"], sole)
    ex = log["footsteps_executed"]
    if len(ex):
        ax.plot(ex[:, 2], ex[:, 3], "k+", ms=8, label="touchdowns (measured)")
    ax.plot(log["com"][:, 0], log["com"][:, 1], color="tab:red", lw=1.0, label="CoM")
    ax.plot(log["dcm"][:, 0], log["dcm"][:, 1], color="tab:orange", lw=0.8, label="DCM")
    cop = log["cop"]
    ax.plot(cop[:, 0], cop[:, 1], color="tab:green", lw=0.5, alpha=0.7, label="CoP (true)")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("top view: footsteps (dotted: nominal, blue/red: adapted), touchdowns, CoM, DCM, CoP")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return fig


def plot_ik(path: str | Path | None, res: dict):
    """:func:`ik_figure`, saved to ``path`` (None: not saved); returns the figure."""
    fig = ik_figure(res)
    _save(fig, path)
    return fig


def ik_figure(res: dict):
    """Kinematic walk (``wbc-dcm ik``): CoM and sole trajectories against their references, errors."""
    t = res["t"]
    fig = _figure((13, 8))
    ax = fig.subplots(2, 2)
    for i, lab in enumerate("xy"):
        ax[0, i].plot(t, res["com_ref"][:, i], color="k", lw=2, alpha=0.4, label="CoM reference")
        ax[0, i].plot(t, res["com"][:, i], color="tab:red", lw=0.8, label="CoM achieved")
        ax[0, i].set_ylabel(f"CoM {lab} [m]")
        ax[0, i].set_xlabel("t [s]")
        ax[0, i].legend(fontsize=8)
    for side, c in (("left_foot", "tab:blue"), ("right_foot", "tab:red")):
        ax[1, 0].plot(t, res[f"{side}_ref"][:, 2], color=c, lw=2, alpha=0.3, label=f"{side} z reference")
        ax[1, 0].plot(t, res[side][:, 2], color=c, lw=0.8, label=f"{side} z")
        ax[1, 1].semilogy(t, np.maximum(res[f"{side}_error"], 1e-9) * 1e3, color=c, lw=0.7, label=f"{side} error")
    ax[1, 1].semilogy(t, np.maximum(res["com_error"], 1e-9) * 1e3, color="k", lw=0.7, label="CoM error")
    ax[1, 0].set_ylabel("sole height [m]")
    ax[1, 1].set_ylabel("tracking error [mm]")
    for a in ax[1]:
        a.set_xlabel("t [s]")
        a.legend(fontsize=8)
    fig.tight_layout()
    return fig
