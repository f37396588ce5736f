"""Drawing helpers: robot shapes (backbone, discs, cables) and the reachable workspace.

Like the paper's Fig. 6, for every segment of a robot (a description, or today's geometry).
Uses matplotlib's object API with the Agg canvas (no global backend switch, no display
needed); axes passed to :func:`plot_robot` and :func:`plot_workspace` must be 3-D
(``fig.add_subplot(projection="3d")``). Coordinates are plotted in millimetres.
The figure of ``cablectl workspace`` is :func:`save_workspace_png`: the
3-D view beside the density of tip positions in three projections and in the (r, z)
half-plane (the workspace is a solid of revolution up to the cable layout), with colour bars,
a legend and units.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cablectl.kinematics.geometry import RobotGeometry
from cablectl.kinematics.robot import routed_model_of
from cablectl.kinematics.workspace import sample_valid_arcs, sample_workspace
from cablectl.robot import kinematics as rk
from cablectl.robot.legacy import Robot

FloatArray = NDArray[np.float64]

__all__ = ["plot_robot", "plot_robot_projection", "plot_workspace", "save_workspace_png"]

_MM = 1e3
_SEGMENT_COLOURS = ("tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:olive")
_CABLE_COLOURS = ("tab:red", "tab:green", "tab:pink", "tab:gray", "tab:cyan")
_DISC_SCALE = 1.25  # discs drawn this much larger than their cable-hole circle


def _model(robot: Robot) -> rk.RoutedModel:
    return routed_model_of(robot) if isinstance(robot, RobotGeometry) else rk.routed_model(robot)


def _sections(m: rk.RoutedModel, j: int) -> str:
    n = m.sections[j]
    return "continuous" if n is None else f"{n} sections"


def _cable_list(m: rk.RoutedModel, j: int) -> str:
    return ", ".join(str(c + 1) for c in m.own_cables[j])


def _discs(arcs: ArrayLike, robot: Robot) -> tuple[FloatArray, list[tuple[int, int]], FloatArray]:
    """Disc frames (D, 4, 4), each segment's (first, end) disc range, and disc radii (D,)."""
    m = _model(robot)
    frames = rk.disc_frames(np.asarray(arcs, dtype=np.float64), m)
    counts = [rk.CONTINUOUS_DRAW_INTERVALS if n is None else n for n in m.sections]
    first = np.concatenate([[0], np.cumsum(counts)]).astype(int)
    ranges = [(int(first[j]), int(first[j] + counts[j] + 1)) for j in range(m.segment_count)]
    hole_radius = np.max(np.hypot(m.hole_x_m, m.hole_y_m) * m.passes, axis=0)  # (N,)
    radii = np.concatenate(
        [[hole_radius[0]], *[np.full(counts[j], hole_radius[j]) for j in range(len(counts))]]
    )
    return frames, ranges, radii


def plot_robot(ax: Any, arcs: ArrayLike, geometry: Robot, *, alpha: float = 1.0) -> None:
    """Draw one configuration ``arcs`` (N, 3): backbone through the discs, discs, cables.

    Segment 1 is blue with red cables (the cables ending on it), segment 2 orange with green
    cables, and so on. In the n-section model the backbone and cables are straight between
    discs, which is what is drawn.
    """
    frames, ranges, radii = _discs(arcs, geometry)
    centres = frames[:, :3, 3] * _MM
    for seg, (lo, hi) in enumerate(ranges):
        colour = _SEGMENT_COLOURS[seg % len(_SEGMENT_COLOURS)]
        ax.plot(*centres[lo:hi].T, color=colour, lw=2.5, alpha=alpha)
    angle = np.linspace(0.0, 2.0 * np.pi, 25)
    ring = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], axis=1)
    for frame, radius in zip(frames, radii, strict=True):
        pts = (ring * radius * _DISC_SCALE) @ frame[:3, :3].T + frame[:3, 3]
        ax.plot(*(pts * _MM).T, color="0.35", lw=0.8, alpha=alpha)
    m = _model(geometry)
    points = rk.cable_hole_points(np.asarray(arcs, dtype=np.float64), m)
    for end, path in zip(m.ends_on.tolist(), points, strict=True):
        colour = _CABLE_COLOURS[end % len(_CABLE_COLOURS)]
        ax.plot(*(path * _MM).T, color=colour, lw=0.9, alpha=alpha)


def plot_robot_projection(
    ax: Any, arcs: ArrayLike, geometry: Robot, axes: tuple[int, int], *, lw: float = 1.6
) -> None:
    """Draw the backbone of one configuration projected on two base axes (0 x, 1 y, 2 z), mm."""
    frames, ranges, _ = _discs(arcs, geometry)
    centres = frames[:, :3, 3] * _MM
    i, j = axes
    for seg, (lo, hi) in enumerate(ranges):
        colour = _SEGMENT_COLOURS[seg % len(_SEGMENT_COLOURS)]
        ax.plot(centres[lo:hi, i], centres[lo:hi, j], color=colour, lw=lw)
    ax.plot(centres[:, i], centres[:, j], ".", color="0.25", ms=2.5)


def plot_workspace(ax: Any, points_m: ArrayLike, *, size: float = 3.0) -> Any:
    """Scatter workspace tip positions ``points_m`` (N, 3) [m] into 3-D axes (in mm).

    Points are coloured by height; returns the scatter (for a colour bar).
    """
    pts = np.asarray(points_m, dtype=np.float64) * _MM
    return ax.scatter(
        pts[:, 0],
        pts[:, 1],
        pts[:, 2],
        s=size,
        c=pts[:, 2],
        cmap="viridis",
        alpha=0.45,
        linewidths=0,
        rasterized=True,
    )


def _set_equal(ax: Any, points_mm: NDArray[np.float64]) -> None:
    lo = points_mm.min(axis=0)
    hi = points_mm.max(axis=0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * float(np.max(hi - lo))
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(max(centre[2] - half, min(0.0, lo[2])), centre[2] + half)


_BIN_MM = 10.0


def _density(
    ax: Any, u: NDArray[np.float64], v: NDArray[np.float64], norm: Any, u_lo: float | None = None
) -> Any:
    """2-D histogram of tip positions (counts per _BIN_MM² bin), empty bins left white."""
    lo_u = np.floor((u.min() if u_lo is None else u_lo) / _BIN_MM) * _BIN_MM
    bins_u = np.arange(lo_u, u.max() + _BIN_MM, _BIN_MM)
    bins_v = np.arange(np.floor(v.min() / _BIN_MM) * _BIN_MM, v.max() + _BIN_MM, _BIN_MM)
    counts, eu, ev = np.histogram2d(u, v, bins=(bins_u, bins_v))
    masked = np.ma.masked_equal(counts.T, 0)
    return ax.pcolormesh(eu, ev, masked, cmap="magma_r", norm=norm, rasterized=True)


def _max_count(uv: NDArray[np.float64]) -> float:
    edges = [
        np.arange(np.floor(c.min() / _BIN_MM) * _BIN_MM, c.max() + _BIN_MM, _BIN_MM) for c in uv.T
    ]
    counts, _, _ = np.histogram2d(uv[:, 0], uv[:, 1], bins=edges)
    return float(counts.max())


def save_workspace_png(
    path: str | Path,
    geometry: Robot,
    *,
    samples: int = 20000,
    shapes: int = 3,
    rng: np.random.Generator | None = None,
) -> Path:
    """Write the workspace figure: 3-D view with robot shapes, and tip-position densities.

    Left, the tip positions of ``samples`` random valid configurations in 3-D (coloured by
    height) with the straight shape and ``shapes`` random ones (discs, backbone, cables);
    right, the density of the same positions seen from above (x-y), from the front (x-z) and
    the side (y-z), and in the half-plane (r, z) with r the distance from the base axis, on a
    common logarithmic colour scale. Returns the path written. ``rng`` defaults to a fixed
    seed so the figure is repeatable.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    generator = np.random.default_rng(0) if rng is None else rng
    points = sample_workspace(samples, geometry, generator)
    pts = points * _MM
    arcs_shown = sample_valid_arcs(shapes, geometry, generator)
    m = _model(geometry)
    straight = np.zeros((m.segment_count, 3))
    straight[:, 0] = m.rest_length_m

    fig = Figure(figsize=(17, 9.5), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 3, width_ratios=(1.7, 1.0, 1.0))

    ax = fig.add_subplot(grid[:, 0], projection="3d")
    cloud = plot_workspace(ax, points)
    plot_robot(ax, straight, geometry, alpha=0.5)
    for arcs in arcs_shown:
        plot_robot(ax, arcs, geometry)
    _set_equal(ax, pts)
    ax.set_box_aspect((1.0, 1.0, 1.0), zoom=1.0)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")
    ax.set_title(f"Tip positions of {samples} random valid configurations, and robot shapes")
    bar = fig.colorbar(cloud, ax=ax, shrink=0.55, pad=0.02, location="left")
    bar.set_label("tip height z [mm]")
    if bar.solids is not None:  # the points are translucent, their colour bar need not be
        bar.solids.set_alpha(1.0)
    ax.legend(
        handles=[
            Line2D([], [], color="tab:green", marker=".", ls="", ms=8, label="tip positions"),
            *(
                Line2D(
                    [],
                    [],
                    color=_SEGMENT_COLOURS[j % len(_SEGMENT_COLOURS)],
                    lw=2.5,
                    label=f"segment {j + 1} backbone, {_sections(m, j)}",
                )
                for j in range(m.segment_count)
            ),
            *(
                Line2D(
                    [],
                    [],
                    color=_CABLE_COLOURS[j % len(_CABLE_COLOURS)],
                    lw=1,
                    label=f"cables {_cable_list(m, j)} (ending on segment {j + 1})",
                )
                for j in range(m.segment_count)
            ),
            Line2D([], [], color="0.35", lw=0.8, label="discs"),
        ],
        loc="upper left",
        fontsize=8.5,
    )

    r = np.hypot(pts[:, 0], pts[:, 1])
    views = (
        (grid[0, 1], (0, 1), "Top view", "x [mm]", "y [mm]"),
        (grid[0, 2], (0, 2), "Front view", "x [mm]", "z [mm]"),
        (grid[1, 1], (1, 2), "Side view", "y [mm]", "z [mm]"),
    )
    peak = max(_max_count(pts[:, [i, j]]) for _, (i, j), *_ in views)
    norm = LogNorm(vmin=1, vmax=max(2.0, peak))
    projection_axes = []
    mesh: Any = None
    for spec, (i, j), name, xlabel, ylabel in views:
        a2 = fig.add_subplot(spec)
        mesh = _density(a2, pts[:, i], pts[:, j], norm)
        plot_robot_projection(a2, straight, geometry, (i, j), lw=1.0)
        for arcs in arcs_shown:
            plot_robot_projection(a2, arcs, geometry, (i, j))
        a2.set_aspect("equal")
        a2.set_title(f"{name} ({ylabel[0]} over {xlabel[0]})")
        a2.set_xlabel(xlabel)
        a2.set_ylabel(ylabel)
        a2.grid(alpha=0.25)
        projection_axes.append(a2)
    # One scale for the three projections, beside the front view (right column, top).
    bar2 = fig.colorbar(mesh, ax=projection_axes[1], shrink=0.95, pad=0.01)
    bar2.set_label(f"per {_BIN_MM:g} × {_BIN_MM:g} mm bin, top/front/side (log)")
    a2 = fig.add_subplot(grid[1, 2])
    radial = _density(a2, r, pts[:, 2], LogNorm(vmin=1), u_lo=0.0)
    a2.set_aspect("equal")
    a2.set_xlim(0.0, None)
    a2.set_title("Radial section (z over r, all azimuths)")
    a2.set_xlabel("distance from the base axis r = √(x² + y²) [mm]")
    a2.set_ylabel("z [mm]")
    a2.grid(alpha=0.25)
    bar3 = fig.colorbar(radial, ax=a2, shrink=0.9, pad=0.01)
    bar3.set_label(f"per {_BIN_MM:g} mm ring × {_BIN_MM:g} mm, radial (log)")
    z = pts[:, 2]
    limits = "/".join(f"{np.degrees(b):.0f}°" for b in rk.bend_limits_rad(m))
    travel = np.diff(m.usable_mm, axis=1)[:, 0]
    fig.suptitle(
        f"Reachable workspace of the {m.segment_count}-segment robot: z "
        f"{z.min():.0f}…{z.max():.0f} mm, reach up to {r.max():.0f} mm from the axis (bend ≤ "
        f"{limits}, actuator travel up to {travel.max():.0f} mm)",
        fontsize=13,
    )
    out = Path(path)
    fig.savefig(out, format="png")
    return out
