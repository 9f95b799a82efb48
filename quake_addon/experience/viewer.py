"""Where the viewer sits, how their head shakes, and the stereo HMD camera (thesis 3.6, 4.2.1).

The thesis placed its participants by hand, seated in the scanned room, and
named placing them automatically as future work.  This module does it from
the scene model, and models the one bodily cue a seated HMD user still gets
from the shaking in a visual-only system: the lag of their head behind the
floor.

Placement rule (:func:`place_viewer`; pure numpy/scipy, no bpy)
----------------------------------------------------------------
1. Candidates: a grid (``grid_step``, 0.1 m) over the room frame polygon;
   a candidate is the viewer's head, at ``eye_height`` above the floor
   (1.2 m seated, 1.6 m standing: seated and standing eye heights of adults
   are about 1.15-1.25 m and 1.5-1.65 m).  Kept when it lies inside the
   polygon, at least :data:`WALL_CLEARANCE_M` (0.3 m) from every wall and at
   least :data:`OBJECT_CLEARANCE_M` (0.5 m, room for a chair and knees) from
   every object's footprint (the 2-D convex hull of its collider corners).
2. Safety: a dynamic object whose top is at least :data:`TALL_FRACTION`
   (half) of the eye height above the floor can fall on the viewer's body.
   Toppling about a base edge, its top lands at most its height ``h`` (of
   the top above the floor) from that edge, so the viewer is within its
   reach when the footprint distance is below ``h`` +
   :data:`BODY_RADIUS_M` (0.3 m, the torso).  Each such object costs
   :data:`THREAT_PENALTY` (1000) points: a penalty, not an exclusion, so a
   room with no safe spot still gets the least dangerous one.
   With ``trajectories`` (a recorded run), every candidate where any
   object actually passed within :data:`HEAD_CLEARANCE_M` (0.5 m) of the
   head is excluded outright (if that leaves none, the candidate with the
   largest such distance is used and ``fallback`` says so).
3. Visibility: each object is sampled at the centre and the eight corners
   (pulled 20 % towards the centre) of each collider box (a hull part by its
   bounding box); the segment from the eye to a sample is blocked by another
   object's collider box (exact slab test on oriented boxes) or by a wall
   (2-D segment crossing of the polygon edges, for rooms that are not
   convex).  An object is visible when one of its samples is.
4. Score = visible objects - 1000 x threats.  Ties are broken, in this
   order, by the number of objects inside the HMD's field of view when
   facing the centroid (step 5), by the safety margin (distance beyond the
   nearest threat's reach, capped at 1 m, rounded to 1 cm), then by grid
   order (x, then y, from the polygon's lower left): the same model always
   gives the same pose.
5. Facing: horizontally towards the centroid of the visible objects'
   centres (the room centroid when none is visible); the gaze is level
   (pitch 0) because a tilted horizon in an HMD is uncomfortable, and the
   ~107 degree vertical field of view already shows the floor from about
   0.9 m ahead of a seated viewer.

Head shake (:func:`head_motion`)
--------------------------------
The viewer sits (or stands) on the shaking floor.  Their head is a mass on
the torso, driven at its base: per axis, with the floor displacement d(t)
and the head's displacement relative to the floor z(t),

    z'' + 2 zeta omega z' + omega^2 z = -d''(t),
    Z(s) / D(s) = -s^2 / (s^2 + 2 zeta omega s + omega^2),

discretised with the bilinear transform pre-warped at omega (the resonance
lands exactly on ``f_n``), zero initial state (the room starts at rest).
Values (:class:`HeadModel`): horizontal (X, Y) ``f_n`` = 1.75 Hz, ``zeta`` =
0.4; vertical (Z) ``f_n`` = 4.5 Hz, ``zeta`` = 0.4.  Reasoning: measured
seat-to-head transmissibility of seated people peaks at about 4-5 Hz in
vertical vibration (the whole-body resonance, Griffin 1990, *Handbook of
Human Vibration*; ISO 5982:2001) and at about 1-2 Hz in fore-aft and
lateral vibration, where the upper body rocks on the pelvis (Paddan &
Griffin 1998, J. Sound Vib. 215(4), a review of seat-to-head
transmissibility); the peaks are broad, about 1.5-2x at resonance, which a
single degree of freedom gives with zeta 0.3-0.5 (peak transmissibility
1.5-2.0 at zeta 0.4-0.3).  Standing people show similar vertical and
lower horizontal resonances; the same values are used (the earthquake's
horizontal energy lies at 0.5-10 Hz, around both).  Head rotation is not
modelled: translation only.

Frame of reference.  The simulation keeps the room still and varies gravity
(thesis 3.5.1): it is the room's frame.  The viewer moves with the room
(seat on the floor), so in that frame everything the viewer sees stays put
except for their own head's lag: the camera's offset from its rest pose is
the head's displacement relative to the floor, ``z(t)`` (not ``z - d``:
``d`` is the room's own motion, which the room frame has removed).

The stereo HMD camera itself (field of view, interocular, convergence) is made in
``quake_addon.blender.viewer.apply_viewer``.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..geometry import (convex_hull_2d, distance_to_edges, distance_to_polygon, matrix_to_quat, points_in_polygon,
                        quat_to_matrix)

EYE_HEIGHT_M = {"seated": 1.2, "standing": 1.6}
WALL_CLEARANCE_M = 0.3
OBJECT_CLEARANCE_M = 0.5
HEAD_CLEARANCE_M = 0.5
BODY_RADIUS_M = 0.3
TALL_FRACTION = 0.5
THREAT_PENALTY = 1000.0
GRID_STEP_M = 0.1
SAMPLE_SHRINK = 0.8
HFOV_DEG = 100.0               # Oculus Rift DK2, nominal (thesis Table 4.1)
EYE_ASPECT = 960 / 1080        # per-eye width / height (thesis Table 4.1)
INTEROCULAR_M = 0.064
CLIP_START_M = 0.05


# --------------------------------------------------------------------------
# result type
# --------------------------------------------------------------------------
@dataclass
class ViewerPose:
    """The viewer's eye (centre between the eyes) and facing, in the room frame (m)."""

    position: tuple                   # (3,) eye point
    forward: tuple                    # (3,) unit, horizontal
    up: tuple = (0.0, 0.0, 1.0)
    posture: str = "seated"
    eye_height: float = 1.2
    visible: list = field(default_factory=list)   # ids of visible objects
    in_view: list = field(default_factory=list)   # ids inside the field of view when facing ``forward``
    threats: list = field(default_factory=list)   # ids within topple reach
    score: float = 0.0
    min_trajectory_distance_m: float | None = None
    candidates: int = 0
    fallback: str | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("position", "forward", "up"):
            d[k] = [float(x) for x in d[k]]
        d["yaw_deg"] = float(math.degrees(math.atan2(self.forward[1], self.forward[0])))
        return d

    def listener(self):
        """The audio layer's :class:`~quake_addon.audio.playback.Listener` at this pose."""
        from ..audio.playback import Listener
        return Listener(position=tuple(self.position), forward=tuple(self.forward), up=tuple(self.up))


# --------------------------------------------------------------------------
# geometry helpers
# --------------------------------------------------------------------------
def footprint(points_xyz: np.ndarray) -> np.ndarray:
    """2-D convex hull (K, 2) of points seen from above (a tiny square for degenerate input)."""
    xy = np.asarray(points_xyz, float)[:, :2]
    hull = convex_hull_2d(xy)
    if len(hull) >= 3:
        return hull
    # collinear or coincident points: their bounding rectangle, padded
    lo, hi = xy.min(axis=0) - 1e-3, xy.max(axis=0) + 1e-3
    return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])


@dataclass
class _Box:
    centre: np.ndarray     # (3,) room frame
    rot: np.ndarray        # (3, 3) box -> room
    half: np.ndarray       # (3,)
    owner: int


def object_boxes(model) -> list[_Box]:
    """Every object's collider parts as oriented boxes in the room frame (hulls by their bounding box)."""
    from ..scene_model import BoxCollider
    boxes = []
    for o, so in enumerate(model.objects):
        r_obj = quat_to_matrix(so.pose.rotation)
        t_obj = np.asarray(so.pose.location, float)
        for part in so.colliders:
            if isinstance(part, BoxCollider):
                c_loc = np.asarray(part.center, float)
                r_loc = quat_to_matrix(part.rotation)
                half = np.asarray(part.size, float) / 2
            else:
                pts = np.asarray(part.points, float)
                lo, hi = pts.min(axis=0), pts.max(axis=0)
                c_loc, r_loc, half = (lo + hi) / 2, np.eye(3), np.maximum((hi - lo) / 2, 1e-3)
            boxes.append(_Box(r_obj @ c_loc + t_obj, r_obj @ r_loc, half, o))
    return boxes


def _box_samples(b: _Box) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    local = np.vstack([np.zeros(3), signs * b.half * SAMPLE_SHRINK])
    return local @ b.rot.T + b.centre


def segments_blocked_by_boxes(starts: np.ndarray, ends: np.ndarray, boxes: list[_Box],
                              skip_owner: np.ndarray) -> np.ndarray:
    """(N,) True where segment start->end passes through a box not owned by ``skip_owner[n]``."""
    blocked = np.zeros(len(starts), dtype=bool)
    for b in boxes:
        active = (skip_owner != b.owner) & ~blocked
        if not active.any():
            continue
        o = (starts[active] - b.centre) @ b.rot          # box frame
        d = (ends[active] - starts[active]) @ b.rot
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)
        t1 = (-b.half - o) / d
        t2 = (b.half - o) / d
        tmin = np.max(np.minimum(t1, t2), axis=1)
        tmax = np.min(np.maximum(t1, t2), axis=1)
        hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin < 1.0 - 1e-6)
        idx = np.flatnonzero(active)
        blocked[idx[hit]] = True
    return blocked


def segments_cross_polygon(starts: np.ndarray, ends: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) True where the 2-D projection of a segment properly crosses a polygon edge."""
    p, r = starts[:, None, :2], (ends - starts)[:, None, :2]
    q = poly[None]
    s = (np.roll(poly, -1, axis=0) - poly)[None]
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    qp = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / denom
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / denom
    eps = 1e-9
    hit = (np.abs(denom) > 1e-15) & (t > eps) & (t < 1 - eps) & (u > eps) & (u < 1 - eps)
    return np.any(hit, axis=1)


def _trajectory_distances(heads: np.ndarray, trajectories: dict, frame_step: int = 1) -> np.ndarray:
    """(C,) smallest distance over all frames from each head point to any object's collider bounds."""
    pos = np.asarray(trajectories["positions"], float)[::frame_step]      # (T, O, 3)
    quat = np.asarray(trajectories["quaternions"], float)[::frame_step]
    lo = np.asarray(trajectories["bounds_min"], float)
    hi = np.asarray(trajectories["bounds_max"], float)
    out = np.full(len(heads), np.inf)
    signs = np.array([[sx, sy, sz] for sx in (0, 1) for sy in (0, 1) for sz in (0, 1)], float)
    for o in range(pos.shape[1]):
        rot = quat_to_matrix(quat[:, o])                                 # (T, 3, 3)
        corners = lo[o] + signs * (hi[o] - lo[o])                          # (8, 3) body frame
        world = np.einsum("tij,kj->tki", rot, corners) + pos[:, o, None]   # (T, 8, 3)
        wlo, whi = world.min(axis=(0, 1)), world.max(axis=(0, 1))          # swept bounds
        gap = np.linalg.norm(np.maximum(np.maximum(wlo - heads, heads - whi), 0.0), axis=1)
        dist = gap.copy()               # a lower bound: exact only where it matters (near)
        near = np.flatnonzero(gap < 2.0)
        centre, half = (lo[o] + hi[o]) / 2, (hi[o] - lo[o]) / 2
        for chunk in np.array_split(near, max(1, len(near) // 64)) if len(near) else []:
            rel = heads[chunk][None] - pos[:, o, None]                    # (T, c, 3)
            local = np.einsum("tji,tcj->tci", rot, rel) - centre           # R^T (h - p) - centre
            dist[chunk] = np.linalg.norm(np.maximum(np.abs(local) - half, 0.0), axis=-1).min(axis=0)
        out = np.minimum(out, dist)
    return out


# --------------------------------------------------------------------------
# placement
# --------------------------------------------------------------------------
def place_viewer(model, trajectories: dict | None = None, *, posture: str = "seated",
                 eye_height: float | None = None, grid_step: float = GRID_STEP_M) -> ViewerPose:
    """Choose the viewer's eye point and facing in ``model``'s room (the rule in the module docstring).

    Args:
        model: a :class:`~quake_addon.scene_model.SceneModel` (room frame
            polygon, floor ``z_min``, objects with collider parts and poses).
        trajectories: optional recorded run (:func:`recording.load_trajectories`
            dict: positions, quaternions, bounds_min, bounds_max): candidates
            any object passed within 0.5 m of are excluded.
        posture: "seated" (thesis 4.2.1: the participants sat) or "standing".
        eye_height: metres above the floor (default 1.2 seated, 1.6 standing).
        grid_step: candidate spacing (m).
    """
    if posture not in EYE_HEIGHT_M:
        from ..errors import UsageError
        raise UsageError(f"posture must be one of {', '.join(EYE_HEIGHT_M)}, got {posture!r}")
    eye = float(EYE_HEIGHT_M[posture] if eye_height is None else eye_height)
    poly = np.asarray(model.room.frame, dtype=np.float64)
    floor = float(model.room.z_min)
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    xs = np.arange(lo[0] + grid_step / 2, hi[0], grid_step)
    ys = np.arange(lo[1] + grid_step / 2, hi[1], grid_step)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")                 # grid order: x, then y
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    keep = points_in_polygon(pts, poly) & (distance_to_edges(pts, poly) >= WALL_CLEARANCE_M)
    objects = list(model.objects)
    world = [so.world_points() for so in objects]
    prints = [footprint(w) for w in world]
    for fp in prints:
        keep &= distance_to_polygon(pts, fp) >= OBJECT_CLEARANCE_M
    pts = pts[keep]
    order = np.flatnonzero(keep)
    if not len(pts):
        from ..errors import QuakeError
        raise QuakeError("no free floor for the viewer: every grid point is within 0.3 m of a wall "
                         "or 0.5 m of an object")
    heads = np.column_stack([pts, np.full(len(pts), floor + eye)])

    # safety: topple reach of tall dynamic objects
    n_threat = np.zeros(len(pts), dtype=int)
    margin = np.full(len(pts), 1.0)
    threat_sets = [[] for _ in range(len(pts))]
    for o, so in enumerate(objects):
        top = float(world[o][:, 2].max() - floor)
        if so.fixed or top < TALL_FRACTION * eye:
            continue
        d = distance_to_polygon(pts, prints[o])
        reach = top + BODY_RADIUS_M
        inside = d < reach
        n_threat += inside
        margin = np.minimum(margin, np.where(inside, 0.0, np.minimum(d - reach, 1.0)))
        for c in np.flatnonzero(inside):
            threat_sets[c].append(so.id)

    # recorded trajectories: exclude where anything passed near the head
    traj_d = None
    fallback = None
    if trajectories is not None:
        traj_d = _trajectory_distances(heads, trajectories)
        ok = traj_d >= HEAD_CLEARANCE_M
        if not ok.any():
            fallback = ("every candidate had an object pass within 0.5 m of the head; "
                        "took the one with the largest distance")
            ok = traj_d >= traj_d.max()
    else:
        ok = np.ones(len(pts), dtype=bool)

    # visibility
    boxes = object_boxes(model)
    samples, owner = [], []
    for b in boxes:
        s = _box_samples(b)
        samples.append(s)
        owner.extend([b.owner] * len(s))
    samples = np.concatenate(samples) if samples else np.zeros((0, 3))
    owner = np.asarray(owner, dtype=int)
    n_obj = len(objects)
    visible = np.zeros((len(pts), n_obj), dtype=bool)
    convex = _is_convex(poly)
    for c in np.flatnonzero(ok):
        starts = np.repeat(heads[c][None], len(samples), axis=0)
        blocked = segments_blocked_by_boxes(starts, samples, boxes, owner)
        if not convex:
            blocked |= segments_cross_polygon(starts, samples, poly)
        seen = ~blocked
        if len(owner):
            visible[c] = np.bincount(owner[seen], minlength=n_obj)[:n_obj] > 0

    centres = np.array([(w.min(axis=0) + w.max(axis=0)) / 2 for w in world]).reshape(-1, 3)
    room_centre = np.array([*poly.mean(axis=0), floor + eye])
    best = None
    for c in np.flatnonzero(ok):
        vis = visible[c]
        target = centres[vis].mean(axis=0) if vis.any() else room_centre
        fwd = _horizontal_unit(target - heads[c])
        in_fov = _in_fov(heads[c], fwd, centres) & vis
        score = float(vis.sum()) - THREAT_PENALTY * n_threat[c]
        key = (score, int(in_fov.sum()), round(float(margin[c]), 2), -int(order[c]))
        if best is None or key > best[0]:
            best = (key, c, fwd, in_fov)
    key, c, fwd, in_fov = best
    ids = [so.id for so in objects]
    return ViewerPose(
        position=tuple(float(x) for x in heads[c]), forward=tuple(float(x) for x in fwd), up=(0.0, 0.0, 1.0),
        posture=posture, eye_height=eye, visible=[ids[o] for o in np.flatnonzero(visible[c])],
        in_view=[ids[o] for o in np.flatnonzero(in_fov)], threats=threat_sets[c], score=key[0],
        # no object at all: nothing comes near (inf), which JSON cannot hold: None
        min_trajectory_distance_m=None if traj_d is None or not np.isfinite(traj_d[c]) else float(traj_d[c]),
        candidates=int(ok.sum()), fallback=fallback)


def _is_convex(poly: np.ndarray) -> bool:
    e = np.roll(poly, -1, axis=0) - poly
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    return bool(np.all(cross >= -1e-12) or np.all(cross <= 1e-12))


def _horizontal_unit(v) -> np.ndarray:
    v = np.array([v[0], v[1], 0.0], dtype=np.float64)
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])


def vertical_fov_deg(hfov_deg: float = HFOV_DEG, aspect: float = EYE_ASPECT) -> float:
    """Vertical field of view of a per-eye image of width/height ``aspect``."""
    return math.degrees(2 * math.atan(math.tan(math.radians(hfov_deg) / 2) / aspect))


def _in_fov(eye: np.ndarray, forward: np.ndarray, points: np.ndarray,
            hfov_deg: float = HFOV_DEG, aspect: float = EYE_ASPECT) -> np.ndarray:
    """Points inside the level camera's rectangular frustum at ``eye`` facing ``forward``."""
    right = np.cross(forward, [0.0, 0.0, 1.0])
    d = points - eye
    ahead = d @ forward
    th = math.tan(math.radians(hfov_deg) / 2)
    tv = th / aspect
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = (ahead > 0) & (np.abs(d @ right) <= th * ahead) & (np.abs(d[:, 2]) <= tv * ahead)
    return ok


# --------------------------------------------------------------------------
# head shake
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class HeadModel:
    """Base-excited mass-spring-damper per axis (module docstring gives the reasoning)."""

    horizontal_hz: float = 1.75
    horizontal_zeta: float = 0.4
    vertical_hz: float = 4.5
    vertical_zeta: float = 0.4

    def axis(self, k: int) -> tuple[float, float]:
        return (self.vertical_hz, self.vertical_zeta) if k == 2 else (self.horizontal_hz, self.horizontal_zeta)


def relative_filter(f_n: float, zeta: float, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Digital (b, a) of Z/D = -s^2 / (s^2 + 2 zeta w s + w^2): bilinear, pre-warped at f_n."""
    from scipy import signal
    if not (0 < f_n < rate / 2):
        from ..errors import UsageError
        raise UsageError(f"head-model frequency {f_n:g} Hz must lie below the Nyquist frequency {rate / 2:g} Hz")
    w = 2.0 * rate * math.tan(math.pi * f_n / rate)      # pre-warped analog frequency
    b, a = signal.bilinear([-1.0, 0.0, 0.0], [1.0, 2.0 * zeta * w, w * w], fs=rate)
    return np.asarray(b, float), np.asarray(a, float)


def head_motion(displacement, rate: float, model: HeadModel | None = None) -> np.ndarray:
    """Head displacement relative to the floor, (N, 3) m, from the floor displacement (N, 3) m at ``rate`` Hz.

    This is the camera's offset from its rest pose in the room frame (module
    docstring).  The floor is taken to start at rest (its first sample is the
    reference); zero motion gives exactly zero.
    """
    from scipy import signal
    d = np.asarray(displacement, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        from ..errors import QuakeError
        raise QuakeError(f"displacement must be (N, 3), got {d.shape}", field="displacement")
    model = model or HeadModel()
    out = np.zeros_like(d)
    if not len(d):
        return out
    for k in range(3):
        b, a = relative_filter(*model.axis(k), rate)
        out[:, k] = signal.lfilter(b, a, d[:, k] - d[0, k])
    return out


def floor_displacement_at_frames(motion_displacement: np.ndarray, n_frames: int, lead_in_frames: int) -> np.ndarray:
    """The room displacement at experience frames 1..n_frames (motion sample 0 at frame lead_in + 1).

    Zero before the shake; after the last motion sample the last value holds
    (the motion chain ends at rest at the origin).
    """
    d = np.asarray(motion_displacement, dtype=np.float64)
    out = np.zeros((n_frames, 3))
    j = np.arange(n_frames) - lead_in_frames
    inside = (j >= 0) & (j < len(d))
    out[inside] = d[j[inside]]
    if len(d):
        out[j >= len(d)] = d[-1]
    return out


# --------------------------------------------------------------------------
# Blender camera
# --------------------------------------------------------------------------
CAMERA_NAME = "Viewer"


def camera_quaternion(forward, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """[w, x, y, z] rotation making a Blender camera (looking along -Z, +Y up) look along ``forward``."""
    f = np.asarray(forward, float)
    f = f / np.linalg.norm(f)
    u = np.asarray(up, float)
    right = np.cross(f, u)
    if np.linalg.norm(right) < 1e-9:
        right = np.cross(f, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    true_up = np.cross(right, f)
    m = np.column_stack([right, true_up, -f])            # camera X, Y, Z in the room frame
    return matrix_to_quat(m)


__all__ = ["ViewerPose", "place_viewer", "HeadModel", "head_motion", "relative_filter", "footprint",
           "floor_displacement_at_frames", "camera_quaternion", "vertical_fov_deg", "object_boxes",
           "EYE_HEIGHT_M", "HFOV_DEG", "INTEROCULAR_M", "CLIP_START_M", "BODY_RADIUS_M", "CAMERA_NAME"]
