"""Pose tree, fine alignment and pose-graph refinement (thesis 3.3.2, Figs. 3.23-3.25).

The d_inv matrix is a complete graph over the scans.  A spanning tree leaves exactly one path
between any two scans, so their relative pose is unique; the minimum spanning tree (Prim's
algorithm) keeps the most similar, hence most trustworthy, pairs.  Every tree edge's coarse
transform (accurate to about a voxel) is refined by point-to-plane ICP (open3d; the thesis used
PCL's), and the poses are composed along the tree from the root.

Better than the thesis: the tree uses each scan's overlap with one neighbour only, so an error on
one edge carries into every scan beyond it.  After the tree, each scan's ``loop_neighbours`` most
similar partners (by d_inv; the tree's own edges aside) get an ICP edge too where they overlap,
and open3d's pose graph optimisation (Levenberg-Marquardt, line processes pruning edges that
disagree) finds the poses that satisfy all edges best.  The tree edges are the graph's odometry
(certain), the others loop closures (uncertain).

Suspicious edges: an edge is flagged when its ICP *fitness* (share of source points with a
partner within the correspondence distance) is below ``min_fitness``, its inlier RMSE above
``max_rmse_m``, or when the graph moved it by more than ``max_graph_shift_m`` / ``max_graph_turn_deg``
from its own ICP result (the other edges disagree with it).  A flagged scan is the one an artist
should check (or re-pose by hand) instead of rescanning.

Parameters (:class:`PoseTreeParams`): ``icp_scales`` ((voxel, max correspondence distance) in
metres, coarse to fine), ``hypothesis_scales`` (how many of the coarse scales every d_inv
hypothesis of a tree edge gets; the winner goes on through the finer ones),
``hypothesis_distance_m`` and ``hypothesis_margin`` (the winner is the hypothesis with the most
points within that distance afterwards; a later one must beat an earlier one by the margin: a
nearly symmetric room aligned half a turn wrong fits almost as well at the coarse scales),
``icp_iterations`` per scale, ``tukey_k`` (robust kernel width as a fraction of the
correspondence distance), ``graph`` (refine with the pose graph), ``loop_neighbours``,
``loop_voxel_m``, ``loop_max_distance_m`` and ``loop_iterations`` (ICP of the loop-closure edges:
they start from the tree's poses, already within a centimetre or so), ``loop_min_fitness`` (a pair
overlaps enough to be an edge), ``edge_prune_threshold`` and ``preference_loop_closure`` (open3d's
global optimisation), and the flag thresholds above.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..geometry import invert_transform, rotation_angle

__all__ = ["PoseTreeParams", "EdgeResult", "prim_tree", "tree_order", "compose_tree_poses", "icp", "overlap_fitness",
           "prepare_icp_cloud", "refine_with_pose_graph", "edge_flags"]


@dataclasses.dataclass(frozen=True)
class PoseTreeParams:
    icp_scales: tuple = ((0.25, 1.0), (0.10, 0.40), (0.05, 0.10))
    hypothesis_scales: int = 2
    hypothesis_distance_m: float = 0.05
    hypothesis_margin: float = 0.01
    icp_iterations: int = 40
    tukey_k: float = 0.5
    graph: bool = True
    loop_voxel_m: float = 0.05
    loop_max_distance_m: float = 0.08
    loop_min_fitness: float = 0.3
    loop_neighbours: int = 4
    loop_iterations: int = 20
    edge_prune_threshold: float = 0.25
    preference_loop_closure: float = 1.0
    min_fitness: float = 0.3
    max_rmse_m: float = 0.045
    max_graph_shift_m: float = 0.05
    max_graph_turn_deg: float = 1.0


@dataclasses.dataclass
class EdgeResult:
    """One pairwise fine alignment: ``transform`` maps scan ``source`` into scan ``target``'s frame."""

    source: int
    target: int
    transform: np.ndarray
    fitness: float
    rmse_m: float
    information: np.ndarray
    in_tree: bool
    coarse: np.ndarray | None = None

    def summary(self, names) -> dict:
        return {"source": names[self.source], "target": names[self.target], "in_tree": self.in_tree,
                "fitness": round(float(self.fitness), 4), "rmse_m": round(float(self.rmse_m), 5)}


# ------------------------------------------------------------------------------------ the tree
def prim_tree(D: np.ndarray, root: int = 0) -> list[tuple[int, int]]:
    """Minimum spanning tree of the symmetric distance matrix by Prim's algorithm.

    Returns the edges ``(parent, child)`` in the order they were added (parents first).  Pairs with
    an infinite distance are not edges; a graph that is not connected raises ValueError naming the
    scans that could not be reached.
    """
    n = len(D)
    in_tree = np.zeros(n, dtype=bool)
    in_tree[root] = True
    best = np.asarray(D[root], dtype=np.float64).copy()
    parent = np.full(n, root)
    edges: list[tuple[int, int]] = []
    for _ in range(n - 1):
        cand = np.where(in_tree, np.inf, best)
        j = int(np.argmin(cand))
        if not np.isfinite(cand[j]):
            raise ValueError(f"scans {np.flatnonzero(~in_tree).tolist()} match no other scan")
        edges.append((int(parent[j]), j))
        in_tree[j] = True
        closer = ~in_tree & (np.asarray(D[j]) < best)
        best[closer] = np.asarray(D[j])[closer]
        parent[closer] = j
    return edges


def tree_order(edges: list[tuple[int, int]], n: int, root: int = 0) -> list[int]:
    """Scans in breadth-first order from the root (the order poses can be composed in)."""
    order, seen = [root], {root}
    children: dict[int, list[int]] = {}
    for a, b in edges:
        children.setdefault(a, []).append(b)
        children.setdefault(b, []).append(a)
    k = 0
    while k < len(order):
        for c in sorted(children.get(order[k], [])):
            if c not in seen:
                seen.add(c)
                order.append(c)
        k += 1
    if len(order) != n:
        raise ValueError("the pose tree does not reach every scan")
    return order


def compose_tree_poses(edges: list[tuple[int, int]], rel: dict, n: int, root: int = 0) -> np.ndarray:
    """Poses ``W[i]`` (root frame from scan i) composed along the tree.

    ``rel[(parent, child)]`` maps the child's points into the parent's frame.
    """
    W = np.tile(np.eye(4), (n, 1, 1))
    parent_of = {b: a for a, b in edges}
    for i in tree_order(edges, n, root)[1:]:
        p = parent_of[i]
        W[i] = W[p] @ rel[(p, i)]
    return W


# -------------------------------------------------------------------------------------- ICP
def prepare_icp_cloud(points, normals, voxel_m: float):
    """An open3d cloud averaged on a ``voxel_m`` grid, with unit normals."""
    import open3d as o3d
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    ds = pc.voxel_down_sample(voxel_m)
    n = np.asarray(ds.normals)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    ds.normals = o3d.utility.Vector3dVector(n)
    return ds


def icp(source_levels, target_levels, init: np.ndarray, scales, iterations: int, tukey_k: float, *,
        information: bool = True):
    """Coarse-to-fine point-to-plane ICP of ``source`` onto ``target`` (lists of clouds per scale).

    Returns (transform, fitness, inlier RMSE, 6 x 6 information matrix or None) at the finest scale.
    """
    import open3d as o3d
    reg = o3d.pipelines.registration
    T = np.asarray(init, dtype=np.float64).copy()
    result = None
    for (voxel, dist), src, tgt in zip(scales, source_levels, target_levels):
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=tukey_k * dist))
        result = reg.registration_icp(src, tgt, dist, T, est,
                                      reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7,
                                                                 max_iteration=iterations))
        T = np.asarray(result.transformation).copy()
    if not information:
        return T, float(result.fitness), float(result.inlier_rmse), None
    dist = scales[-1][1]
    info = np.asarray(reg.get_information_matrix_from_point_clouds(source_levels[-1], target_levels[-1], dist, T))
    return T, float(result.fitness), float(result.inlier_rmse), info


def overlap_fitness(source, target, T: np.ndarray, distance: float) -> float:
    """Share of the source points with a target point within ``distance`` after ``T``."""
    import open3d as o3d
    return float(o3d.pipelines.registration.evaluate_registration(source, target, distance, T).fitness)


# ------------------------------------------------------------------------------- pose graph
def refine_with_pose_graph(W_tree: np.ndarray, edges: list[EdgeResult], params: PoseTreeParams, root: int = 0):
    """Global optimisation of the poses over all edges (open3d PoseGraph, Levenberg-Marquardt).

    Returns (poses, per-edge kept flags after line-process pruning as open3d reports them).
    """
    import open3d as o3d
    reg = o3d.pipelines.registration
    graph = reg.PoseGraph()
    for w in W_tree:
        graph.nodes.append(reg.PoseGraphNode(np.asarray(w, dtype=np.float64)))
    for e in edges:
        # open3d: edge (s, t) holds T with  pose_t^-1 · pose_s ≈ T  (source into target's frame)
        graph.edges.append(reg.PoseGraphEdge(e.source, e.target, e.transform, e.information,
                                             uncertain=not e.in_tree))
    option = reg.GlobalOptimizationOption(max_correspondence_distance=params.loop_max_distance_m,
                                          edge_prune_threshold=params.edge_prune_threshold,
                                          preference_loop_closure=params.preference_loop_closure,
                                          reference_node=root)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    W = np.stack([np.asarray(nd.pose) for nd in graph.nodes])
    # pin the root exactly (the optimiser keeps the reference node, but not bit for bit)
    W = np.einsum("ij,njk->nik", invert_transform(W[root]) @ W_tree[root], W)
    kept = []
    for e in edges:
        kept.append(any(ge.source_node_id == e.source and ge.target_node_id == e.target for ge in graph.edges))
    return W, kept


def edge_flags(edge: EdgeResult, W: np.ndarray, params: PoseTreeParams) -> list[str]:
    """Why an edge looks suspicious (empty: it does not)."""
    why = []
    if edge.fitness < params.min_fitness:
        why.append(f"low overlap (fitness {edge.fitness:.2f} < {params.min_fitness})")
    if edge.rmse_m > params.max_rmse_m:
        why.append(f"high residual (rmse {100 * edge.rmse_m:.1f} cm > {100 * params.max_rmse_m:.1f} cm)")
    # how far the final poses are from this edge's own measurement
    implied = invert_transform(W[edge.target]) @ W[edge.source]
    delta = invert_transform(edge.transform) @ implied
    shift = float(np.linalg.norm(delta[:3, 3]))
    turn = math.degrees(rotation_angle(delta[:3, :3]))
    if shift > params.max_graph_shift_m or turn > params.max_graph_turn_deg:
        why.append(f"disagrees with the other edges by {100 * shift:.1f} cm / {turn:.2f}°")
    return why
