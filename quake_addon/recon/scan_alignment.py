"""Alignment of the scans into one frame (thesis 3.3.2): the stage that runs the three steps.

1. :mod:`.ceiling_alignment`: each scan's ceiling becomes z = 0 (3 DoF remain);
2. :mod:`.pose_invariant_similarity`: d_inv for all pairs and the coarse transforms;
3. :mod:`.pose_tree`: Prim's minimum spanning tree, point-to-plane ICP on its edges, poses composed
   along it; then (better than the thesis) every overlapping pair as a pose-graph edge and a global
   optimisation, with suspicious edges flagged.

The result's frame is the root scan's ceiling-aligned frame (its ceiling at z = 0, its heading);
the room-frame stage (3.3.3) later turns it so the walls run along X and Y and the floor is z = 0.
``poses[i]`` maps scan i's own points into that frame.  Parameters: :class:`AlignmentParams`
(``root``: the scan the frame is anchored to, default the first by name).
"""
from __future__ import annotations

import dataclasses
import time
from typing import Callable, Sequence

import numpy as np

from ..geometry import apply_transform, invert_transform, rotation_angle, transform_normals
from .ceiling_alignment import CeilingParams, detect_ceiling
from .inputs import ReconError, ScanInput
from .pose_invariant_similarity import SimilarityParams, similarity_matrix
from .pose_tree import (EdgeResult, PoseTreeParams, compose_tree_poses, edge_flags, icp, overlap_fitness,
                        prepare_icp_cloud, prim_tree, refine_with_pose_graph)

__all__ = ["AlignmentParams", "AlignmentResult", "align_scans"]

POSE_DECIMALS = 10          # poses are rounded to 1e-10 (see align_scans)


@dataclasses.dataclass(frozen=True)
class AlignmentParams:
    ceiling: CeilingParams = CeilingParams()
    similarity: SimilarityParams = SimilarityParams()
    tree: PoseTreeParams = PoseTreeParams()
    root: str | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class AlignmentResult:
    """Poses and everything that explains them (plots, flags, metrics)."""

    names: list[str]
    root: int
    poses: np.ndarray                 # (n, 4, 4) aligned frame from scan
    tree_poses: np.ndarray            # before the pose graph
    ceilings: list[dict]
    ceiling_transforms: np.ndarray    # (n, 4, 4)
    similarity: np.ndarray            # d_inv (n, n)
    overlap_voxels: np.ndarray
    coarse: np.ndarray                # (n, n, 4, 4) d_inv arg-min transforms
    tree_edges: list[tuple[int, int]]
    edges: list[dict]                 # per ICP edge: source, target, in_tree, fitness, rmse, kept, flags
    suspicious: dict                  # scan name -> reasons
    seconds: dict

    def to_dict(self) -> dict:
        return {"names": self.names, "root": self.root, "poses": self.poses.tolist(),
                "tree_poses": self.tree_poses.tolist(), "ceilings": self.ceilings,
                "ceiling_transforms": self.ceiling_transforms.tolist(),
                "similarity": [[v if np.isfinite(v) else None for v in row] for row in self.similarity.tolist()],
                "overlap_voxels": self.overlap_voxels.tolist(), "coarse": self.coarse.tolist(),
                "tree_edges": [list(e) for e in self.tree_edges], "edges": self.edges,
                "suspicious": self.suspicious, "seconds": self.seconds}

    @classmethod
    def from_dict(cls, d: dict) -> "AlignmentResult":
        sim = np.array([[np.inf if v is None else v for v in row] for row in d["similarity"]], dtype=np.float64)
        return cls(names=list(d["names"]), root=int(d["root"]), poses=np.asarray(d["poses"], dtype=np.float64),
                   tree_poses=np.asarray(d["tree_poses"], dtype=np.float64), ceilings=list(d["ceilings"]),
                   ceiling_transforms=np.asarray(d["ceiling_transforms"], dtype=np.float64), similarity=sim,
                   overlap_voxels=np.asarray(d["overlap_voxels"], dtype=np.int64),
                   coarse=np.asarray(d["coarse"], dtype=np.float64),
                   tree_edges=[tuple(e) for e in d["tree_edges"]], edges=list(d["edges"]),
                   suspicious=dict(d["suspicious"]), seconds=dict(d["seconds"]))

    def metrics(self) -> dict:
        """Flat figures for the scene model's provenance."""
        fit = [e["fitness"] for e in self.edges if e["in_tree"]]
        rmse = [e["rmse_m"] for e in self.edges if e["in_tree"]]
        shift = [float(np.linalg.norm(a[:3, 3] - b[:3, 3])) for a, b in zip(self.poses, self.tree_poses)]
        return {"scans": len(self.names), "ceilings_found": sum(1 for c in self.ceilings if c["found"]),
                "tree_edges": len(self.tree_edges), "graph_edges": len(self.edges),
                "graph_edges_kept": sum(1 for e in self.edges if e.get("kept", True)),
                "min_tree_fitness": round(min(fit), 4) if fit else 1.0,
                "max_tree_rmse_m": round(max(rmse), 5) if rmse else 0.0,
                "max_graph_shift_m": round(max(shift), 5) if shift else 0.0,
                "suspicious_scans": len(self.suspicious), "seconds": round(sum(self.seconds.values()), 3)}


def _say(progress, line):
    if progress:
        progress(line)


def align_scans(scans: Sequence[ScanInput], params: AlignmentParams = AlignmentParams(),
                progress: Callable[[str], None] | None = None, workers=None) -> AlignmentResult:
    """Run ceiling alignment, d_inv, the pose tree with ICP and the pose graph (module docstring).
    ``workers``: a ``map(fn, jobs)`` that runs d_inv's blocks of rotations in other processes
    (:func:`~.pose_invariant_similarity.similarity_matrix`), or None (here)."""
    n = len(scans)
    names = [s.name for s in scans]
    if params.root is not None and params.root not in names:
        raise ReconError(f"root scan {params.root!r} is not among the scans ({', '.join(names)})")
    root = names.index(params.root) if params.root is not None else 0
    secs: dict[str, float] = {}

    # 1. ceiling (Eq. 3.5)
    t0 = time.perf_counter()
    C, ceilings, aligned = [], [], []
    for s in scans:
        res = detect_ceiling(s.cloud.points, params.ceiling)
        if not res.found:
            _say(progress, f"align: {s.name}: no ceiling ({res.reason}); its tilt and height are left to ICP")
        C.append(res.transform)
        ceilings.append(dict(res.summary(), scan=s.name))
        aligned.append((apply_transform(res.transform, s.cloud.points),
                        transform_normals(res.transform, s.cloud.normals).astype(np.float64),
                        s.cloud.colors))
    C = np.stack(C)
    secs["ceiling"] = round(time.perf_counter() - t0, 3)
    _say(progress, f"align: ceilings found in {sum(c['found'] for c in ceilings)}/{n} scans "
                   f"({secs['ceiling']:.1f} s)")
    if n == 1:
        W = np.eye(4)[None]
        return AlignmentResult(names, 0, W @ C, W @ C, ceilings, C, np.zeros((1, 1)), np.zeros((1, 1), np.int64),
                               np.eye(4)[None, None], [], [], {}, secs)

    # 2. d_inv (Eq. 3.6-3.12)
    t0 = time.perf_counter()
    D, T_coarse, M, hypotheses = similarity_matrix(aligned, params.similarity, progress=progress, workers=workers)
    secs["similarity"] = round(time.perf_counter() - t0, 3)
    _say(progress, f"align: d_inv for {n * (n - 1) // 2} pairs x {params.similarity.k_rot} rotations "
                   f"({secs['similarity']:.1f} s)")

    # 3. tree (Prim), ICP on its edges, composition
    t0 = time.perf_counter()
    try:
        tree = prim_tree(D, root)
    except ValueError as exc:
        raise ReconError(f"alignment: {exc}: they share too little with the others to be placed") from None
    tp = params.tree
    levels = [[prepare_icp_cloud(p, nn, v) for v, _ in tp.icp_scales] for p, nn, _ in aligned]
    rel, edges = {}, []
    for k, (p, c) in enumerate(tree):
        # every d_inv hypothesis of the pair (the arg-min first); the best ICP fitness wins
        # (the coarse scales for each, judged by the share of points that then lie within
        # hypothesis_distance_m on the next finer level; the fine scales for the winner only)
        nc = tp.hypothesis_scales
        best = None
        for h, init in enumerate(hypotheses.get((p, c), [T_coarse[p, c]])):
            T, _, _, _ = icp(levels[c][:nc], levels[p][:nc], init, tp.icp_scales[:nc], tp.icp_iterations,
                             tp.tukey_k, information=False)
            fit = overlap_fitness(levels[c][nc], levels[p][nc], T, tp.hypothesis_distance_m)
            if best is None or fit > best[1] + tp.hypothesis_margin:
                best = (T, fit, init, h)
        T0, _, init, h = best
        T, fit, rmse, info = icp(levels[c][nc:], levels[p][nc:], T0, tp.icp_scales[nc:], tp.icp_iterations,
                                 tp.tukey_k)
        rel[(p, c)] = T
        edges.append(EdgeResult(c, p, T, fit, rmse, info, True, init))
        _say(progress, f"align: ICP {names[c]} -> {names[p]}: fitness {fit:.2f}, rmse {100 * rmse:.1f} cm"
                       + (f" (from d_inv's hypothesis {h + 1})" if h else "") + f" ({k + 1}/{len(tree)})")
    W_tree = compose_tree_poses(tree, rel, n, root)
    secs["tree_icp"] = round(time.perf_counter() - t0, 3)

    # 4. pose graph over every overlapping pair
    W = W_tree.copy()
    kept = [True] * len(edges)
    if tp.graph and n > 2:
        t0 = time.perf_counter()
        in_tree = {frozenset(e) for e in tree}
        loop_levels = [levels[i][-1] if abs(tp.icp_scales[-1][0] - tp.loop_voxel_m) < 1e-9 else
                       prepare_icp_cloud(aligned[i][0], aligned[i][1], tp.loop_voxel_m) for i in range(n)]
        scale = ((tp.loop_voxel_m, tp.loop_max_distance_m),)
        # each scan's ``loop_neighbours`` most similar partners (by d_inv) outside the tree
        pairs = set()
        for i in range(n):
            order = [j for j in np.argsort(D[i], kind="stable") if j != i and np.isfinite(D[i, j])]
            for j in [j for j in order if frozenset((i, j)) not in in_tree][:tp.loop_neighbours]:
                pairs.add((min(i, j), max(i, j)))
        loops = 0
        for i, j in sorted(pairs):
            init = invert_transform(W_tree[i]) @ W_tree[j]          # j into i
            T, fit, rmse, info = icp([loop_levels[j]], [loop_levels[i]], init, scale, tp.loop_iterations, tp.tukey_k)
            if fit >= tp.loop_min_fitness:
                edges.append(EdgeResult(j, i, T, fit, rmse, info, False, None))
                loops += 1
        W, kept = refine_with_pose_graph(W_tree, edges, tp, root)
        secs["pose_graph"] = round(time.perf_counter() - t0, 3)
        _say(progress, f"align: pose graph with {len(tree)} tree + {loops} overlap edges "
                       f"({secs['pose_graph']:.1f} s)")

    suspicious: dict[str, list[str]] = {}
    edge_out = []
    for e, k in zip(edges, kept):
        why = edge_flags(e, W, tp) if (e.in_tree or k) else []
        d = e.summary(names)
        d.update(kept=bool(k), flags=why)
        if e.coarse is not None:
            delta = invert_transform(e.coarse) @ e.transform
            d["coarse_to_fine_m"] = round(float(np.linalg.norm(delta[:3, 3])), 4)
            d["coarse_to_fine_deg"] = round(float(np.degrees(rotation_angle(delta[:3, :3]))), 3)
        edge_out.append(d)
        if why and e.in_tree:
            # the child of a tree edge is the scan placed by it
            suspicious.setdefault(names[e.source], []).extend(f"{names[e.source]} -> {names[e.target]}: {w}"
                                                              for w in why)
    for name, why in suspicious.items():
        _say(progress, f"align: check the pose of {name}: {'; '.join(why)}")
    # open3d's threaded ICP sums in thread order, so its last bits vary from run to run; rounded to
    # 1e-10 (far below the scanner's noise) the poses repeat exactly, and so does everything built
    # on them (patch membership, object meshes): the same inputs give the same scene
    return AlignmentResult(names, root, np.round(W @ C, POSE_DECIMALS), np.round(W_tree @ C, POSE_DECIMALS),
                           ceilings, C, D, M, T_coarse, tree, edge_out, suspicious, secs)
