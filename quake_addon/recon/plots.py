"""Pictures of the reconstruction for people (thesis Figs. 3.23-3.31), written beside the scene.

- ``similarity.png``: the d_inv matrix of all scan pairs (Fig. 3.23);
- ``pose_tree.png``: the scans where alignment put them, the pose tree's edges (Fig. 3.25), the
  other pose-graph edges faint, suspicious edges red, on the merged cloud seen from above;
- ``merged_cloud.png``: the merged cloud from above, in its colours and by scan (Fig. 3.26);
- ``room_frame.png``: the voxel-filtered points, the concave hull, the snapped and refined frame
  (Figs. 3.27-3.31).

The light mask on the ceiling is drawn by :func:`quake_addon.recon.ceiling_lights.plot_lights`.
Every PNG is written atomically (matplotlib's Agg backend, no display needed).
"""
from __future__ import annotations

import numpy as np

from ..atomic import atomic_path
from ..geometry import apply_transform

__all__ = ["plot_similarity", "plot_pose_tree", "plot_merged_cloud", "plot_room_frame"]


def _figure(*size):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt, plt.figure(figsize=size)


def _save(plt, fig, path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _thin(n: int, limit: int = 200_000) -> slice:
    return slice(None, None, max(1, n // limit))


def plot_similarity(alignment, path) -> None:
    plt, fig = _figure(6.5, 5.5)
    ax = fig.add_subplot(111)
    D = np.array(alignment.similarity, dtype=float)
    shown = np.where(np.isfinite(D), D, np.nan)
    im = ax.imshow(shown, cmap="viridis_r")
    names = alignment.names
    ax.set_xticks(range(len(names)), names, rotation=90, fontsize=7)
    ax.set_yticks(range(len(names)), names, fontsize=7)
    tree = {frozenset(e) for e in alignment.tree_edges}
    for i in range(len(names)):
        for j in range(len(names)):
            if frozenset((i, j)) in tree:
                ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, ec="red", lw=1.5))
    fig.colorbar(im, ax=ax, label="d_inv (Eq. 3.12)")
    ax.set_title("Pose-invariant distance of every scan pair (red: pose tree edges)")
    _save(plt, fig, path)


def plot_pose_tree(alignment, points, path, frame_transform=None, polygon=None) -> None:
    """``points``: the merged cloud in the alignment's frame; ``frame_transform`` maps it (and the
    poses) into the room frame when known."""
    plt, fig = _figure(8, 6)
    ax = fig.add_subplot(111)
    F = np.eye(4) if frame_transform is None else np.asarray(frame_transform)
    p = apply_transform(F, points[_thin(len(points))])
    ax.scatter(p[:, 0], p[:, 1], s=0.05, c="0.75", rasterized=True)
    if polygon is not None:
        q = np.vstack([polygon, polygon[:1]])
        ax.plot(q[:, 0], q[:, 1], "-", color="0.3", lw=1)
    pos = np.array([(F @ W)[:2, 3] for W in alignment.poses])
    index = {n: k for k, n in enumerate(alignment.names)}
    for e in alignment.edges:
        a, b = index[e["source"]], index[e["target"]]
        bad = bool(e.get("flags"))
        if e["in_tree"]:
            ax.plot(*zip(pos[a], pos[b]), "-", color="red" if bad else "tab:blue", lw=2.2, zorder=3)
        elif e.get("kept", True):
            ax.plot(*zip(pos[a], pos[b]), "-", color="red" if bad else "0.55", lw=0.6, alpha=0.7, zorder=2)
    for k, n in enumerate(alignment.names):
        W = F @ alignment.poses[k]
        head = W[:2, 0] * 0.25
        colour = "red" if n in alignment.suspicious else ("black" if k == alignment.root else "tab:blue")
        ax.plot(*pos[k], "o", color=colour, ms=6, zorder=4)
        ax.arrow(pos[k, 0], pos[k, 1], head[0], head[1], width=0.01, color=colour, zorder=4)
        ax.annotate(n, pos[k], xytext=(4, 4), textcoords="offset points", fontsize=7, zorder=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Scan poses: pose tree (blue), other overlap edges (grey), suspicious (red); "
                 f"root {alignment.names[alignment.root]} in black", fontsize=9)
    _save(plt, fig, path)


def plot_merged_cloud(points, colours, scan_index, path, names=None) -> None:
    plt, fig = _figure(13, 5.5)
    sl = _thin(len(points))
    p = points[sl]
    ax = fig.add_subplot(121)
    if colours is not None:
        ax.scatter(p[:, 0], p[:, 1], s=0.05, c=colours[sl] / 255.0, rasterized=True)
    else:
        ax.scatter(p[:, 0], p[:, 1], s=0.05, c=p[:, 2], cmap="viridis", rasterized=True)
    ax.set_aspect("equal")
    ax.set_title(f"Merged cloud from above ({len(points):,} points after a 2 cm average)", fontsize=9)
    ax2 = fig.add_subplot(122)
    sc = ax2.scatter(p[:, 0], p[:, 1], s=0.05, c=scan_index[sl], cmap="tab20", rasterized=True)
    ax2.set_aspect("equal")
    ax2.set_title("coloured by scan", fontsize=9)
    if names is not None and len(names) <= 20:
        cb = fig.colorbar(sc, ax=ax2, ticks=range(len(names)))
        cb.ax.set_yticklabels(names, fontsize=6)
    _save(plt, fig, path)


def plot_room_frame(frame, path) -> None:
    plt, fig = _figure(8, 6)
    ax = fig.add_subplot(111)
    f = frame.filtered
    if len(f):
        ax.scatter(f[:, 0], f[:, 1], s=1.5, c="0.6", label=f"voxel-filtered points ({len(f)})")
    for poly, style, label in ((frame.hull, dict(color="tab:orange", lw=1), f"concave hull ({len(frame.hull)})"),
                               (frame.snapped, dict(color="tab:blue", lw=1.2, ls="--"),
                                f"snapped ({len(frame.snapped)})"),
                               (frame.polygon, dict(color="tab:green", lw=2.2), f"room frame ({len(frame.polygon)})")):
        q = np.vstack([poly, poly[:1]])
        ax.plot(q[:, 0], q[:, 1], label=label, **style)
    ax.plot(frame.polygon[:, 0], frame.polygon[:, 1], "o", color="tab:green", ms=4)
    ax.set_aspect("equal")
    ax.legend(fontsize=8, loc="best")
    m = frame.metrics
    ax.set_title(f"Room frame: {m['area_m2']:.2f} m², height {m['height_m']:.3f} m", fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    _save(plt, fig, path)


def plot_objects(objects, background, path) -> None:
    """The objects found (thesis Fig. 3.39): their points coloured by object, from above and from
    the side, on the merged cloud (grey); ``objects``: items with ``id``, ``points`` (room frame),
    ``support``."""
    plt, fig = _figure(14, 6)
    cmap = plt.get_cmap("tab20")
    bg = background[_thin(len(background), 150_000)]
    for k, (ax, (i, j), title) in enumerate(zip((fig.add_subplot(121), fig.add_subplot(122)),
                                               ((0, 1), (0, 2)), ("from above", "from the side (x-z)"))):
        ax.scatter(bg[:, i], bg[:, j], s=0.03, c="0.8", rasterized=True)
        for n, o in enumerate(objects):
            p = o.points[_thin(len(o.points), 20_000)]
            ax.scatter(p[:, i], p[:, j], s=0.3, color=cmap(n % 20), rasterized=True)
            c = np.median(o.points, axis=0)
            if k == 0:
                ax.annotate(o.id.replace("object_", ""), (c[i], c[j]), fontsize=7, ha="center",
                            bbox=dict(boxstyle="round,pad=0.1", fc="white", alpha=0.7, lw=0))
        ax.set_aspect("equal")
        ax.set_title(f"{len(objects)} objects {title}", fontsize=10)
    _save(plt, fig, path)
