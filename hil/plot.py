"""Figures of tracks and drives (matplotlib, written to PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.track import Track, TrackError


def _axes(title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 8))
    ax.set_title(title)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return fig, ax


def draw_track(ax, track: Track) -> None:
    """Draw a track's cones on matplotlib axes."""
    ax.scatter(*track.blue.T, s=12, c="tab:blue", label="blue (left)", zorder=3)
    ax.scatter(*track.yellow.T, s=12, c="gold", edgecolors="k", linewidths=0.3, label="yellow (right)", zorder=3)
    if len(track.orange):
        ax.scatter(*track.orange.T, s=20, c="darkorange", label="orange", zorder=3)
    try:
        g = track.geometry()
    except TrackError:
        return
    for pts, order, c in ((track.blue, g.blue_order, "tab:blue"), (track.yellow, g.yellow_order, "goldenrod")):
        ring = pts[order]
        ring = np.vstack([ring, ring[:1]])
        ax.plot(ring[:, 0], ring[:, 1], "-", c=c, lw=0.6)
    c = np.vstack([g.centreline, g.centreline[:1]])
    ax.plot(c[:, 0], c[:, 1], "--", c="0.6", lw=0.6, label="centreline")
    a, b = g.start_line
    ax.plot([a[0], b[0]], [a[1], b[1]], "-", c="k", lw=2, label="start/finish")
    x, y, yaw = g.start_pose
    ax.annotate("", xy=(x + np.cos(yaw) * g.width.mean(), y + np.sin(yaw) * g.width.mean()), xytext=(x, y),
                arrowprops=dict(arrowstyle="->", color="red"))


def plot_track(track: Track, out: str | Path, title: str | None = None) -> Path:
    """A PNG of the track."""
    fig, ax = _axes(title or track.name)
    draw_track(ax, track)
    ax.legend(loc="best", fontsize=8)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return Path(out)


def plot_drive(track: Track, path: np.ndarray, out: str | Path, title: str | None = None,
               hits: np.ndarray | None = None) -> Path:
    """Cones, boundaries and the driven path (t, x, y, speed) coloured by speed."""
    fig, ax = _axes(title or track.name)
    draw_track(ax, track)
    if len(path):
        sc = ax.scatter(path[:, 1], path[:, 2], c=path[:, 3], s=2, cmap="viridis", zorder=2)
        fig.colorbar(sc, ax=ax, label="speed [m/s]", shrink=0.7)
    if hits is not None and len(hits):
        ax.scatter(*hits.T, marker="x", c="red", s=40, label="cones hit", zorder=4)
    ax.legend(loc="best", fontsize=8)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return Path(out)


def plot_slam(track: Track, paths: dict, out: str | Path, title: str | None = None) -> Path:
    """The seed report's SLAM figures, together: paths, cones and the map with 2-sigma ellipses, and
    the pose error over time against dead reckoning."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(16, 7), gridspec_kw={"width_ratios": [3, 2]})
    ax.set_aspect("equal")
    ax.set_title(title or track.name)
    draw_track(ax, track)
    tr, sl, dr = paths["truth"], paths["slam"], paths["dead_reckoning"]
    if len(tr):
        ax.plot(tr[:, 0], tr[:, 1], "-", c="k", lw=1.0, label="true path")
        ax.plot(sl[:, 0], sl[:, 1], "-", c="tab:green", lw=1.0, label="SLAM path")
        ax.plot(dr[:, 0], dr[:, 1], "-", c="tab:pink", lw=1.0, label="dead reckoning")
    m = paths["map"]
    for xy, cov in zip(m["xy"], m["cov"]):
        vals, vecs = np.linalg.eigh(cov)
        ang = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
        ax.add_patch(Ellipse(xy, 4 * np.sqrt(max(vals[1], 0)), 4 * np.sqrt(max(vals[0], 0)), angle=ang,
                             fill=False, ec="tab:red", lw=0.6))
    if len(m["xy"]):
        ax.scatter(m["xy"][:, 0], m["xy"][:, 1], marker="+", c="tab:red", s=20, label="map (2-sigma)")
    ax.legend(loc="best", fontsize=8)
    t = paths["times"]
    ax2.plot(t, paths["errors"], c="tab:green", label="SLAM position error")
    if len(tr):
        ax2.plot(t, np.hypot(dr[:, 0] - tr[:, 0], dr[:, 1] - tr[:, 1]), c="tab:pink", label="dead reckoning error")
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("error [m]")
    ax2.legend()
    ax2.grid(alpha=0.3)
    fig.savefig(out, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return Path(out)
