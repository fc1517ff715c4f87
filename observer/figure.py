"""``figure.png`` of a run, in the paper's two-panel style, from the run's own files
(``trajectory.npz`` with its per-tick series, and ``report.json``): the initial positions with
the communication graph; the trajectories with start and end markers and the final links, the
leader in blue with L-i (its initial position) and L-d (its goal) marked, unicycle headings at
the start and the end; under them V(t), the minimum pair distance against ``min_distance``
and the maximum speed.

matplotlib is an optional extra (``pip install 'zswarm[plot]'``); it is imported only here,
through its object API (no pyplot: no global state, no display needed).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "FIGURE_DPI",
    "FIGURE_INCHES",
    "INSTALL_HINT",
    "PlotUnavailable",
    "available",
    "figure",
    "write_figure",
]

FIGURE_INCHES = (12.0, 9.0)
FIGURE_DPI = 100  # 1200 x 900 pixels
INSTALL_HINT = "pip install 'zswarm[plot]' (matplotlib), then: zswarm plot {run}"
AGENT_COLOR, LEADER_COLOR, GOAL_COLOR, LINK_COLOR = "#e63c3c", "#285aff", "#28c85a", "#5a8ce6"
MAX_POINTS = 600  # per path: longer runs are drawn at every k-th tick
MAX_PATHS = 500  # more agents: the paths of every k-th (and the leader)
FloatArray = npt.NDArray[np.float64]


class PlotUnavailable(RuntimeError):
    """matplotlib is not installed."""


def available() -> bool:
    """Whether matplotlib can be imported."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def figure(run_dir: Path) -> Any:
    """The run's figure (a ``matplotlib.figure.Figure``).

    Raises:
        PlotUnavailable: no matplotlib.
        FileNotFoundError: ``run_dir`` lacks trajectory.npz or report.json.
        ValueError: a trajectory.npz without the per-tick series (an older zswarm's).
    """
    try:
        from matplotlib.collections import LineCollection
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise PlotUnavailable(INSTALL_HINT.format(run=run_dir)) from exc
    report = json.loads((run_dir / "report.json").read_text(encoding="utf-8"))
    if not isinstance(report, dict):
        raise ValueError(f"{run_dir / 'report.json'} is not a report (not a JSON object)")
    with np.load(run_dir / "trajectory.npz") as z:
        missing = [k for k in ("t", "q", "theta", "edges", "leader") if k not in z.files]
        if missing:
            raise ValueError(f"{run_dir / 'trajectory.npz'} has no {', '.join(missing)}")
        if not len(z["t"]):
            raise ValueError(f"{run_dir / 'trajectory.npz'}: no ticks recorded")
        missing = [k for k in ("V", "min_distance", "max_speed") if k not in z.files]
        if missing:
            raise ValueError(
                f"{run_dir / 'trajectory.npz'} has no {', '.join(missing)} series "
                "(written by an older zswarm): run the scenario again"
            )
        data = {
            k: z[k]
            for k in (
                "t",
                "q",
                "theta",
                "edges",
                "leader",
                "V",
                "min_distance",
                "max_speed",
                "kinematics",
            )
            if k in z.files
        }  # not u
    t, q, theta = data["t"], data["q"], data["theta"]
    edges, leader = data["edges"].reshape(-1, 2), int(data["leader"])
    n = q.shape[1]
    unicycle = str(data.get("kinematics", "")) == "unicycle"
    colors = [LEADER_COLOR if i == leader else AGENT_COLOR for i in range(n)]
    goal = report.get("goal")

    fig = Figure(figsize=FIGURE_INCHES, dpi=FIGURE_DPI)
    grid = fig.add_gridspec(
        2,
        3,
        height_ratios=[2.2, 1.0],
        left=0.07,
        right=0.98,
        bottom=0.06,
        top=0.93,
        wspace=0.32,
        hspace=0.25,
    )
    start_ax = fig.add_subplot(grid[0, 0])
    path_ax = fig.add_subplot(grid[0, 1:])
    v_ax, d_ax, s_ax = (fig.add_subplot(grid[1, i]) for i in range(3))

    def links(ax: Any, qk: FloatArray) -> None:
        if len(edges):
            ax.add_collection(
                LineCollection(list(qk[edges]), colors=LINK_COLOR, linewidths=1.0, zorder=1)
            )

    def headings(ax: Any, qk: FloatArray, th: FloatArray) -> None:
        span = float(max(np.ptp(q[..., 0]), np.ptp(q[..., 1]))) or 1.0  # arrows 8 % of it
        ax.quiver(
            qk[:, 0],
            qk[:, 1],
            np.cos(th),
            np.sin(th),
            color=colors,
            angles="xy",
            scale_units="xy",
            scale=12.5 / span,
            width=0.003,
            zorder=3,
        )

    def mark_leader(ax: Any, at_start: bool) -> None:
        if leader < 0:
            return
        li = q[0, leader]
        ax.annotate("L-i", li, textcoords="offset points", xytext=(6, 6), color=LEADER_COLOR)
        if goal is not None:
            ax.plot(*goal, marker="*", markersize=14, color=GOAL_COLOR, zorder=4)
            ax.annotate("L-d", goal, textcoords="offset points", xytext=(6, -12), color=GOAL_COLOR)
        if not at_start:
            ax.annotate(
                "L", q[-1, leader], textcoords="offset points", xytext=(6, 6), color=LEADER_COLOR
            )

    links(start_ax, q[0])
    start_ax.scatter(q[0, :, 0], q[0, :, 1], c=colors, s=36, zorder=2)
    for i in range(n if n <= 50 else 0):
        start_ax.annotate(str(i), q[0, i], textcoords="offset points", xytext=(4, -10), fontsize=8)
    if unicycle:
        headings(start_ax, q[0], theta[0])
    mark_leader(start_ax, at_start=True)
    start_ax.set_title("initial positions and communication graph")

    step = max(1, math.ceil((len(t) - 1) / MAX_POINTS))
    sub = q[::step] if (len(t) - 1) % step == 0 else np.concatenate([q[::step], q[-1:]])
    shown = list(range(0, n, math.ceil(n / MAX_PATHS)))
    if 0 <= leader < n and leader not in shown:
        shown.append(leader)
    path_ax.add_collection(
        LineCollection(
            list(np.transpose(sub[:, shown], (1, 0, 2))),
            colors=[colors[i] for i in shown],
            linewidths=0.8,
            alpha=0.8,
            zorder=1,
        )
    )
    links(path_ax, q[-1])
    path_ax.scatter(
        q[0, :, 0], q[0, :, 1], facecolors="none", edgecolors=colors, s=36, zorder=2, label="start"
    )
    path_ax.scatter(q[-1, :, 0], q[-1, :, 1], c=colors, s=36, zorder=2, label="end")
    if unicycle:
        headings(path_ax, q[0], theta[0])
        headings(path_ax, q[-1], theta[-1])
    mark_leader(path_ax, at_start=False)
    path_ax.set_title(
        f"trajectories, t = 0 to {t[-1]:g} s, and the final links"
        + ("" if len(shown) == n else f" (paths of {len(shown)} of {n} agents)")
    )
    path_ax.legend(loc="best", fontsize=8)
    for ax in (start_ax, path_ax):
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)

    v_ax.plot(t, data["V"], color="#0078ff")
    v_ax.set_title("V(t)")
    d_ax.plot(t, data["min_distance"], color="#ff0000", label="closest pair")
    limit = report.get("checks", {}).get("collision_free", {}).get("limit")
    if limit is not None:
        d_ax.axhline(limit, color="#780000", linestyle="--", label=f"min_distance {limit:g}")
    d_ax.set_title("minimum pair distance [m]")
    d_ax.legend(loc="best", fontsize=8)
    s_ax.plot(t, data["max_speed"], color="#00aa00")
    s_ax.set_title("maximum speed [m/s]")
    for ax in (v_ax, d_ax, s_ax):
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    verdict = "PASSED" if report.get("passed") else "FAILED"
    incomplete = "" if report.get("complete", True) else " (run incomplete)"
    fig.suptitle(
        f"{report.get('scenario', run_dir.name)} ({report.get('mode', '?')}): {verdict}{incomplete}"
    )
    return fig


def write_figure(run_dir: Path, out: Path | None = None) -> Path:
    """Draw :func:`figure` to ``out`` (default ``run_dir / "figure.png"``) as a PNG.

    Raises: as :func:`figure`.
    """
    fig = figure(run_dir)
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    out = out if out is not None else run_dir / "figure.png"
    tmp = out.with_name(out.stem + ".tmp.png")
    canvas: Any = FigureCanvasAgg(fig)  # (print_png is untyped)
    canvas.print_png(str(tmp))
    tmp.replace(out)
    return out
