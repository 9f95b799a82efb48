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


def _points_image(ax, x, y, rgb, *, cell_m: float = 0.02, extent=None, categorical: bool = False) -> tuple:
    """Draw points as an image of ``cell_m`` cells (mean colour per cell; the last point's colour
    when ``categorical``), not as a scatter: a scatter of 10^5 points takes matplotlib seconds to
    draw, the image milliseconds, and a cell of the clouds' 2 cm spacing leaves no gaps.
    ``rgb`` (N, 3) in 0..1 or one colour; ``extent`` (x0, x1, y0, y1) to share a grid between
    layers.  Returns the extent used."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if extent is None:
        if not len(x):
            return (0.0, 1.0, 0.0, 1.0)
        extent = (float(x.min()), float(x.max()) + cell_m, float(y.min()), float(y.max()) + cell_m)
    x0, x1, y0, y1 = extent
    nx, ny = max(1, int(np.ceil((x1 - x0) / cell_m))), max(1, int(np.ceil((y1 - y0) / cell_m)))
    if not len(x):
        return extent
    rgb = np.broadcast_to(np.asarray(rgb, dtype=float), (len(x), 3))
    cell = (np.clip(((y - y0) / cell_m).astype(np.int64), 0, ny - 1) * nx
            + np.clip(((x - x0) / cell_m).astype(np.int64), 0, nx - 1))
    image = np.zeros((ny * nx, 4))
    if categorical:
        image[cell, :3] = rgb                           # fancy assignment: the last point wins
        image[cell, 3] = 1.0
    else:
        count = np.bincount(cell, minlength=nx * ny)
        for c in range(3):
            image[:, c] = np.bincount(cell, weights=rgb[:, c], minlength=nx * ny) / np.maximum(count, 1)
        image[:, 3] = count > 0
    ax.imshow(image.reshape(ny, nx, 4), origin="lower", extent=(x0, x0 + nx * cell_m, y0, y0 + ny * cell_m),
              interpolation="nearest")
    return extent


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
    p = apply_transform(F, points)
    _points_image(ax, p[:, 0], p[:, 1], (0.75, 0.75, 0.75))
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
    p = points
    ax = fig.add_subplot(121)
    if colours is not None:
        _points_image(ax, p[:, 0], p[:, 1], np.asarray(colours, dtype=float) / 255.0)
    else:
        z = p[:, 2]
        _points_image(ax, p[:, 0], p[:, 1],
                      plt.get_cmap("viridis")((z - z.min()) / max(float(np.ptp(z)), 1e-9))[:, :3])
    ax.set_aspect("equal")
    ax.set_title(f"Merged cloud from above ({len(points):,} points after a 2 cm average)", fontsize=9)
    ax2 = fig.add_subplot(122)
    cmap = plt.get_cmap("tab20")
    n_scans = max(1, int(np.max(scan_index)) + 1) if len(scan_index) else 1
    # the highest point of a cell on top: sorted by height, so that the last one drawn is it
    order = np.argsort(p[:, 2], kind="stable")
    _points_image(ax2, p[order, 0], p[order, 1], cmap(np.asarray(scan_index)[order] % 20)[:, :3], categorical=True)
    ax2.set_aspect("equal")
    ax2.set_title("coloured by scan", fontsize=9)
    if names is not None and len(names) <= 20:
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import BoundaryNorm, ListedColormap
        shown = ListedColormap([cmap(k % 20) for k in range(n_scans)])
        sc = ScalarMappable(norm=BoundaryNorm(np.arange(n_scans + 1) - 0.5, n_scans), cmap=shown)
        cb = fig.colorbar(sc, ax=ax2, ticks=range(n_scans))
        cb.ax.set_yticklabels(names[:n_scans], fontsize=6)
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
    bg = np.asarray(background, dtype=float)
    parts = [a for a in [bg] + [o.points for o in objects] if len(a)]
    lo = np.min([a.min(axis=0) for a in parts], axis=0) if parts else np.zeros(3)
    hi = np.max([a.max(axis=0) for a in parts], axis=0) if parts else np.ones(3)
    pts = np.vstack([o.points for o in objects]) if objects else np.zeros((0, 3))
    colour = (np.vstack([np.tile(cmap(n % 20)[:3], (len(o.points), 1)) for n, o in enumerate(objects)])
              if objects else np.zeros((0, 3)))
    cell = 0.02
    for k, (ax, (i, j), title) in enumerate(zip((fig.add_subplot(121), fig.add_subplot(122)),
                                               ((0, 1), (0, 2)), ("from above", "from the side (x-z)"))):
        extent = (float(lo[i]), float(hi[i]) + cell, float(lo[j]), float(hi[j]) + cell)   # one grid, both layers
        _points_image(ax, bg[:, i], bg[:, j], (0.8, 0.8, 0.8), cell_m=cell, extent=extent)
        _points_image(ax, pts[:, i], pts[:, j], colour, cell_m=cell, extent=extent, categorical=True)
        if k == 0:
            for o in objects:
                c = np.median(o.points, axis=0)
                ax.annotate(o.id.replace("object_", ""), (c[i], c[j]), fontsize=7, ha="center",
                            bbox=dict(boxstyle="round,pad=0.1", fc="white", alpha=0.7, lw=0))
        ax.set_aspect("equal")
        ax.set_title(f"{len(objects)} objects {title}", fontsize=10)
    _save(plt, fig, path)
