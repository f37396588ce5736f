"""Drawing helpers: robot shapes (backbone, discs, six cables) and the workspace point cloud.

Like the paper's Fig. 6, but for both segments. Uses matplotlib's object API with the Agg
canvas (no global backend switch, no display needed); axes passed in must be 3-D
(``fig.add_subplot(projection="3d")``). Coordinates are plotted in millimetres.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cablectl.kinematics.geometry import RobotGeometry
from cablectl.kinematics.robot import cable_paths, disc_frames
from cablectl.kinematics.workspace import sample_valid_arcs, sample_workspace

__all__ = ["plot_robot", "plot_workspace", "save_workspace_png"]

_MM = 1e3
_SEGMENT_COLOURS = ("tab:blue", "tab:orange")
_CABLE_COLOURS = ("tab:red", "tab:green")
_DISC_SCALE = 1.25  # discs drawn this much larger than their cable-hole circle


def plot_robot(ax: Any, arcs: ArrayLike, geometry: RobotGeometry, *, alpha: float = 1.0) -> None:
    """Draw one configuration ``arcs`` (2, 3): backbone through the discs, discs, six cables.

    Segment 1 is blue with red cables, segment 2 orange with green cables. In the n-section
    model the backbone and cables are straight between discs, which is what is drawn.
    """
    a = np.asarray(arcs, dtype=np.float64)
    frames = disc_frames(a, geometry)  # (D, 4, 4)
    n1 = geometry.segment1.sections or (frames.shape[0] - 1) // 2
    centres = frames[:, :3, 3] * _MM
    for seg, (lo, hi) in enumerate(((0, n1 + 1), (n1, frames.shape[0]))):
        ax.plot(*centres[lo:hi].T, color=_SEGMENT_COLOURS[seg], lw=2.5, alpha=alpha)
    angle = np.linspace(0.0, 2.0 * np.pi, 25)
    ring = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], axis=1)
    radii = [geometry.segment1.cable_radius_m] * (n1 + 1) + [geometry.segment2.cable_radius_m] * (
        frames.shape[0] - n1 - 1
    )
    for frame, radius in zip(frames, radii, strict=True):
        pts = (ring * radius * _DISC_SCALE) @ frame[:3, :3].T + frame[:3, 3]
        ax.plot(*(pts * _MM).T, color="0.35", lw=0.8, alpha=alpha)
    cables_1, cables_2 = cable_paths(a, geometry)
    for group, cables in enumerate((cables_1, cables_2)):
        for cable in cables:
            ax.plot(*(cable * _MM).T, color=_CABLE_COLOURS[group], lw=0.9, alpha=alpha)


def plot_workspace(ax: Any, points_m: ArrayLike, *, size: float = 2.0) -> None:
    """Scatter workspace tip positions ``points_m`` (N, 3) [m] into 3-D axes (in mm).

    Points are coloured by height.
    """
    pts = np.asarray(points_m, dtype=np.float64) * _MM
    ax.scatter(
        pts[:, 0],
        pts[:, 1],
        pts[:, 2],
        s=size,
        c=pts[:, 2],
        cmap="viridis",
        alpha=0.3,
        linewidths=0,
    )


def _set_equal(ax: Any, points_mm: NDArray[np.float64]) -> None:
    lo = points_mm.min(axis=0)
    hi = points_mm.max(axis=0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * float(np.max(hi - lo))
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(max(centre[2] - half, min(0.0, lo[2])), centre[2] + half)


def save_workspace_png(
    path: str | Path,
    geometry: RobotGeometry,
    *,
    samples: int = 20000,
    shapes: int = 3,
    rng: np.random.Generator | None = None,
) -> Path:
    """Write a PNG of the reachable workspace with a few random valid robot shapes.

    Returns the path written. ``rng`` defaults to a fixed seed so the figure is repeatable.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    generator = np.random.default_rng(0) if rng is None else rng
    points = sample_workspace(samples, geometry, generator)
    fig = Figure(figsize=(8, 7), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    plot_workspace(ax, points)
    straight = np.array(
        [[geometry.segment1.rest_length_m, 0.0, 0.0], [geometry.segment2.rest_length_m, 0.0, 0.0]]
    )
    plot_robot(ax, straight, geometry, alpha=0.6)
    for arcs in sample_valid_arcs(shapes, geometry, generator):
        plot_robot(ax, arcs, geometry)
    _set_equal(ax, points * _MM)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")
    ax.set_title(f"Reachable workspace, {samples} valid configurations (both segments)")
    out = Path(path)
    fig.savefig(out, format="png")
    return out
