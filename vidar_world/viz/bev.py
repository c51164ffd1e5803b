"""Bird's-eye-view scatter of a point cloud, the one BEV picture everyone draws.

Convention: ego / LiDAR frame x forward drawn *up*, y left drawn *left* (the
horizontal axis shows y, increasing to the left), as a driver looking down.
"""
from __future__ import annotations

import numpy as np


def plot_bev(ax, points, *, color_by="height", title=None, extent=51.2, ego=True, s=0.6, cmap="viridis", **scatter_kw):
    """Scatter `points [N, 3]` (x fwd, y left, z up) into matplotlib `ax`.

    `color_by`: "height" (z), "range" (distance in the plane), None (one colour), or an array `[N]`
    of values. `extent`: half width of the square view in metres. `ego`: draw the ego box and heading.
    Returns the scatter artist.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if isinstance(color_by, str):
        if color_by == "height":
            c, vmin, vmax = p[:, 2], -2.5, 4.0
        elif color_by == "range":
            c, vmin, vmax = np.hypot(p[:, 0], p[:, 1]), 0.0, extent
        else:
            raise ValueError(f"plot_bev: color_by must be 'height', 'range', None or an array, got {color_by!r}")
        art = ax.scatter(p[:, 1], p[:, 0], c=c, s=s, cmap=cmap, vmin=vmin, vmax=vmax, linewidths=0, **scatter_kw)
    elif color_by is None:
        art = ax.scatter(p[:, 1], p[:, 0], s=s, c="tab:blue", linewidths=0, **scatter_kw)
    else:
        c = np.asarray(color_by)
        if len(c) != len(p):
            raise ValueError(f"plot_bev: color_by array has {len(c)} values for {len(p)} points")
        art = ax.scatter(p[:, 1], p[:, 0], c=c, s=s, cmap=cmap, linewidths=0, **scatter_kw)
    ax.set_xlim(extent, -extent)  # y to the left
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("y (left) [m]")
    ax.set_ylabel("x (forward) [m]")
    if ego:
        # 4.5 x 1.9 m box around the LiDAR-frame origin, nose up
        bx = np.array([-1.9, 2.6, 2.6, -1.9, -1.9])
        by = np.array([-0.95, -0.95, 0.95, 0.95, -0.95])
        ax.plot(by, bx, color="red", lw=1.0)
        ax.annotate("", xy=(0, 6.0), xytext=(0, 0), arrowprops=dict(arrowstyle="->", color="red", lw=1.0))
    if title:
        ax.set_title(title, fontsize=9)
    return art
