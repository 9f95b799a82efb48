"""Impacts (collision events) from recorded rigid-body trajectories.

Blender exposes no contact or impulse API to Python (docs/blender-facts.md),
so the collision events that thesis 3.6.2 (Algorithm 2) reacts to are
recovered from the recorded trajectories.

Frame of reference.  The simulation runs in the room's accelerated frame
(thesis 3.5.1): positions are room-frame coordinates and free bodies
accelerate with the effective gravity ``g_eff(t) = g - a_room(t)``.  The
room (floor, walls, ceiling) is at rest in this frame, so an object's
velocity *is* its velocity relative to the room.

Method, per object (all thresholds are :class:`ImpactParameters` fields):

1. Velocities on each frame interval: ``v = Δx/Δt``; angular velocities from
   consecutive quaternions (world-frame ω, shortest rotation).
2. Residual impulse per unit mass at frame k:
   ``r_k = Δv_k - g_eff(t_k) Δt_k`` (Δt_k = half the two neighbouring
   intervals): the velocity change gravity does not explain.  In free flight
   r = 0.
3. Sustained contact is not an impact.  A box resting (or sliding) on a
   shaking floor carries a contact impulse of about ``-g_eff Δt`` *every*
   frame (0.16 m/s at 60 fps), larger than any sensible threshold, so the
   plain ``|Δv - g_eff Δt|`` test would fire on every frame.  The smooth part
   is therefore removed with two one-sided baselines, the component-wise
   medians of r over frames k-4..k-2 and k+2..k+4 (``baseline_offsets``; k±1
   are left out because one impact splits its impulse over two frames when
   it happens between them).  The spike is the smaller of the deviations
   ``|r_k - b_past|`` and ``|r_k - b_future|``: a contact that starts or
   ends (a box coming to rest) is a step, explained by one side, while an
   impact stands out from both.  Spike frames are left out and the baselines
   recomputed, so dense bounces do not bias them.  The spike, and the same
   for angular velocity scaled by the object's bounding radius (a
   surface-speed change, m/s), is compared with ``dv_threshold`` (0.05 m/s).
   Noise floor: for a jittery track both thresholds rise to
   ``noise_sigmas`` (6) times the object's median spike, so white jitter
   cannot pass for impacts; a clean track keeps the defaults.
4. Spike frames of one object closer than ``merge_frames`` (2) are one
   contact (runs longer than ``max_cluster_frames`` are split at their
   weakest frame).  Its time comes from the first impulse: for an impact at
   ``t_k + α Δt`` the impulse splits (1-α):α over frames k, k+1, so the
   spike-weighted mean of those two frame times recovers the exact instant.
5. Pre-impact velocity: the mean of up to ``velocity_window`` (3) interval
   velocities before the cluster (not reaching across another spike), each
   carried to the impact time with the object's own smooth acceleration
   there (``g_eff`` plus the pre-impact baseline: gravity for a falling body,
   about zero for a resting or sliding one).  Likewise after it.
6. Partner by proximity, at the cluster's frames ±1: the room's floor
   (``floor_z``), walls (vertical, the room polygon's edges), ceiling, or any
   other object.  Object geometry is the oriented bounding box (object space,
   scale applied) sampled at 26 surface points (corners, edge midpoints, face
   centres); box-box distance is the smaller of the points-of-A-to-box-B and
   points-of-B-to-box-A distances, exact for vertex-face contacts and within
   half an edge sample spacing for edge-edge contacts.  Against the room
   every sample point near the surface is a candidate, so a rocking box's
   landing edge (not the edge it pivots on) is the contact.  Without boxes
   the bounding sphere (``size``) is used.  A partner qualifies within
   ``contact_tolerance`` plus the distance covered in one frame at the
   relative speed; among those, the one closed on fastest along the contact
   normal wins (a box resting on the floor and struck from the side is hit
   by the other box, not by the floor).
7. Approach test: the relative velocity at the contact point (v + ω×r of
   both bodies) must close along the normal at ``min_approach_speed``
   (0.03 m/s) or more, and the velocity change must push the bodies apart
   along it.  Resting jitter and sliding have (almost) no normal velocity,
   whatever their spikes: they make no impact.
8. A collision between two objects shows in both; it is reported once,
   for the object whose velocity jumped more (the lighter one, which sounds
   most), with the other as partner.

``relative_speed`` is Algorithm 2's ``rvel = |vel0 - vel1|``, taken at the
contact point just before the impact.  ``energy_proxy`` is the kinetic energy
of the relative motion, ``½ μ rvel²`` with the reduced mass
``μ = m1 m2 / (m1 + m2)`` (μ = m against the room).

Units: SI throughout (s, m, m/s, kg, J).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import QuakeError
from ..geometry import polygon_signed_area, quat_to_matrix

ROOM = -1
_NEAR = 0.05          # m: surface sample points this close to the nearest are contact candidates


@dataclass(frozen=True)
class ImpactParameters:
    dv_threshold: float = 0.05            # m/s: velocity spike beyond gravity and sustained contact
    baseline_offsets: tuple[int, int] = (2, 4)   # frames k±2..k±4 give the sustained-contact baseline
    merge_frames: int = 2                 # spikes this close (frames) are one contact
    contact_tolerance: float = 0.01       # m, plus the distance covered in one frame
    min_approach_speed: float = 0.03      # m/s along the contact normal
    surface_grid: int = 3                 # box surface sampling points per edge (3 -> 26 points)
    use_angular: bool = True              # angular velocity jumps count too (rocking, tipping)
    velocity_window: int = 3              # intervals averaged for the velocities before/after
    max_cluster_frames: int = 4           # longer spike runs are split at their weakest frame
    noise_sigmas: float = 6.0             # thresholds rise to this many noise sigmas of jittery tracks


@dataclass(frozen=True)
class RoomGeometry:
    """Static room surfaces in the room frame: floor plane, optional wall polygon and ceiling."""
    floor_z: float = 0.0
    polygon: np.ndarray | None = None     # (K, 2) x,y corners of the walls (either orientation)
    ceiling_z: float | None = None


@dataclass
class Impact:
    frame: int                     # index into ``times`` nearest to the impact
    time_s: float
    object_index: int
    partner_index: int             # another object, or -1 for the room
    relative_speed: float          # m/s, |v_obj - v_partner| at the contact just before
    position: np.ndarray           # (3,) contact point, room frame
    energy_proxy: float            # J, ½ μ relative_speed²
    normal_speed: float = 0.0      # m/s, closing speed along the contact normal
    normal: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) from partner to object
    surface: str = "object"        # "floor", "wall", "ceiling" or "object"
    mass: float = 1.0              # kg, of the object
    size: float = 0.1              # m, bounding radius of the object
    partner_mass: float = float("inf")
    impulse: float = 0.0           # m/s, |velocity jump| of the object (spike sum)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["position"] = [float(v) for v in self.position]
        d["normal"] = [float(v) for v in self.normal]
        if not np.isfinite(d["partner_mass"]):
            d["partner_mass"] = None
        return d


class ImpactList(list):
    """A list of :class:`Impact` with ``report``: counts of candidates and why some were dropped."""

    report: dict


# --------------------------------------------------------------------------- kinematics

def angular_velocity(quats: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(T, O, 4) quaternions -> (T-1, O, 3) room-frame angular velocity on each interval."""
    q = np.asarray(quats, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    a, b = q[:-1], q[1:]
    # dq = b ⊗ conj(a): the rotation taking orientation a to b, in the room frame.
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    ax, ay, az = -ax, -ay, -az
    w = bw * aw - bx * ax - by * ay - bz * az
    x = bw * ax + bx * aw + by * az - bz * ay
    y = bw * ay - bx * az + by * aw + bz * ax
    z = bw * az + bx * ay - by * ax + bz * aw
    sign = np.where(w < 0, -1.0, 1.0)          # q and -q are one rotation: take the short way
    w, v = w * sign, np.stack([x, y, z], -1) * sign[..., None]
    s = np.linalg.norm(v, axis=-1)
    angle = 2 * np.arctan2(s, w)
    with np.errstate(invalid="ignore", divide="ignore"):
        axis = np.where(s[..., None] > 1e-15, v / s[..., None], 0.0)
    dt = np.diff(np.asarray(times, dtype=np.float64))
    return axis * (angle / dt[:, None])[..., None]


def _side_baselines(r: np.ndarray, offsets: tuple[int, int], mask: np.ndarray | None = None):
    """Past and future baselines: component-wise medians of r over frames k-hi..k-lo and
    k+lo..k+hi, leaving out masked (spike) frames; NaN where a side has no usable frame.

    r: (n, O, 3); mask: (n, O) True where a frame is a spike and must not count.
    """
    lo, hi = offsets
    n = r.shape[0]
    rr = r.copy()
    if mask is not None:
        rr[mask] = np.nan
    pad = np.full((hi,) + r.shape[1:], np.nan)
    rp = np.concatenate([pad, rr, pad])
    past = np.stack([rp[hi + d: hi + d + n] for d in range(-hi, -lo + 1)], 0)
    fut = np.stack([rp[hi + d: hi + d + n] for d in range(lo, hi + 1)], 0)
    return _nanmedian0(past), _nanmedian0(fut)


def _nanmedian0(a: np.ndarray) -> np.ndarray:
    """Median over axis 0 ignoring NaN (NaN where all are NaN); np.nanmedian is 10x slower."""
    k = np.sum(~np.isnan(a), axis=0)
    if a.shape[0] == 3:
        # Three values: the median is sum - max - min; two: their mean; one: itself.
        total = np.nansum(a, axis=0)
        mx = np.fmax(np.fmax(a[0], a[1]), a[2])
        mn = np.fmin(np.fmin(a[0], a[1]), a[2])
        return np.where(k == 3, total - mx - mn, np.where(k == 2, total / 2, np.where(k == 1, total, np.nan)))
    s = np.sort(a, axis=0)                       # NaN sorts last
    lo = np.take_along_axis(s, (np.maximum(k - 1, 0) // 2)[None], axis=0)[0]
    hi = np.take_along_axis(s, np.minimum(k // 2, s.shape[0] - 1)[None], axis=0)[0]
    return np.where(k > 0, 0.5 * (lo + hi), np.nan)


def _spikes(r: np.ndarray, offsets, threshold: float, scale=None, passes: int = 3):
    """Spike size per frame and object, and the past baseline (for pre-impact accelerations).

    The spike is the smaller of ``|r - b_past|`` and ``|r - b_future|``: a
    sustained contact force that switches on or off (a box coming to rest, a
    slide that stops) is a *step* in r, which one side explains, while an
    impact differs from both.  Spike frames are masked and the baselines
    recomputed (``passes`` times): a plain running median is pulled by dense
    spikes (a bouncing box hits the floor every few frames), which would fill
    the gaps between bounces with false spikes.
    """
    scale = 1.0 if scale is None else scale
    bp0, bf0 = _side_baselines(r, offsets)     # unmasked: the fallback where masking left nothing
    mask = None
    for _ in range(passes):
        bp, bf = _side_baselines(r, offsets, mask)
        gone = np.isnan(bp) & np.isnan(bf)
        bp = np.where(gone, bp0, bp)
        bf = np.where(gone, bf0, bf)
        sp = np.linalg.norm(r - bp, axis=-1)
        sf = np.linalg.norm(r - bf, axis=-1)
        both_missing = np.isnan(sp) & np.isnan(sf)
        spike = np.fmin(sp, sf)            # fmin ignores a NaN side
        spike = np.where(both_missing, np.linalg.norm(r, axis=-1), spike) * scale
        new = spike > threshold
        if mask is not None and np.array_equal(new, mask):
            break
        mask = new
    # Where one side has no usable frame (recording ends, dense spikes), take the other:
    # assuming free flight there would add a spurious g·Δt to a resting body's velocity.
    bp_f = np.where(np.isnan(bp), bf, bp)
    bf_f = np.where(np.isnan(bf), bp, bf)
    return spike, np.nan_to_num(bp_f), np.nan_to_num(bf_f)


def _cross(a, b) -> np.ndarray:
    """Cross product of a 3-vector with a 3-vector or with rows (k, 3); np.cross is slow here."""
    b = np.asarray(b)
    if b.ndim == 1:
        return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
    out = np.empty_like(b)
    out[:, 0] = a[1] * b[:, 2] - a[2] * b[:, 1]
    out[:, 1] = a[2] * b[:, 0] - a[0] * b[:, 2]
    out[:, 2] = a[0] * b[:, 1] - a[1] * b[:, 0]
    return out


def _clusters(frames: np.ndarray, merge: int, weights: np.ndarray | None = None,
              max_len: int | None = None) -> list[np.ndarray]:
    """Group spike frames closer than ``merge``; split groups spanning more than
    ``max_len`` frames at their weakest spike (one contact lasts a frame or two;
    a long run is several contacts, or noise)."""
    if frames.size == 0:
        return []
    groups = np.split(frames, np.flatnonzero(np.diff(frames) > merge) + 1)
    if max_len is None or weights is None:
        return groups
    out = []
    stack = groups[::-1]
    while stack:
        g = stack.pop()
        if g[-1] - g[0] + 1 <= max_len or g.size < 2:
            out.append(g)
            continue
        inner = np.argmin(weights[g[1:-1]]) + 1 if g.size > 2 else 1
        stack.extend([g[inner:], g[:inner]])
    return out


# --------------------------------------------------------------------------- geometry

def box_surface_points(box_min: np.ndarray, box_max: np.ndarray, grid: int = 3) -> np.ndarray:
    """Points on a box's surface: a grid x grid x grid lattice without its interior."""
    u = np.linspace(0.0, 1.0, max(2, grid))
    g = np.stack(np.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3)
    on_surface = np.any((g == 0.0) | (g == 1.0), axis=1)
    g = g[on_surface]
    return box_min + g * (box_max - box_min)


def _points_to_box(points: np.ndarray, centre: np.ndarray, rot: np.ndarray,
                   bmin: np.ndarray, bmax: np.ndarray):
    """Distance of room-frame points to an oriented box; closest box points and outward normals."""
    local = (points - centre) @ rot          # rot columns are the box axes
    clamped = np.clip(local, bmin, bmax)
    diff = local - clamped
    d = np.linalg.norm(diff, axis=1)
    inside = d < 1e-12
    n_local = np.where(inside[:, None], 0.0, diff / np.maximum(d, 1e-300)[:, None])
    if inside.any():
        # A point inside (penetration): the normal of the nearest face.
        li = local[inside]
        dist_faces = np.concatenate([li - bmin, bmax - li], axis=1)   # (m, 6)
        f = np.argmin(dist_faces, axis=1)
        nl = np.zeros((li.shape[0], 3))
        nl[np.arange(li.shape[0]), f % 3] = np.where(f < 3, -1.0, 1.0)
        n_local[inside] = nl
    return d, clamped @ rot.T + centre, n_local @ rot.T


class _Shapes:
    """Per-object collision geometry: oriented boxes (sampled) or bounding spheres."""

    def __init__(self, boxes, size, grid):
        self.size = size
        self.boxes = None if boxes is None else np.asarray(boxes, dtype=np.float64)
        if self.boxes is not None:
            self.local_pts = [box_surface_points(b[0], b[1], grid) for b in self.boxes]

    def points(self, o, centre, rot):
        if self.boxes is None:
            return None
        return self.local_pts[o] @ rot.T + centre


def _polygon_edges(polygon):
    poly = np.asarray(polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
        raise QuakeError(f"room polygon must be (K>=3, 2), got shape {poly.shape}", field="polygon")
    a = poly
    b = np.roll(poly, -1, axis=0)
    e = b - a
    inward = np.stack([-e[:, 1], e[:, 0]], 1) if polygon_signed_area(poly) > 0 else np.stack([e[:, 1], -e[:, 0]], 1)
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    return a, b, inward


# --------------------------------------------------------------------------- detection

def detect_impacts(times, positions, quaternions, mass, size=None, a_room=None,
                   gravity=(0.0, 0.0, -9.81), boxes=None, room: RoomGeometry | None = None,
                   params: ImpactParameters | None = None, **overrides) -> ImpactList:
    """Collision events from recorded trajectories (see the module docstring).

    times: (T,) s, strictly increasing, seconds since motion start (sound sample 0).
    positions: (T, O, 3) m, object origins (= centres of mass) in the room frame.
    quaternions: (T, O, 4) (w, x, y, z), object -> room rotation.
    mass: (O,) kg.  size: (O,) bounding radius in m (default: from ``boxes``).
    a_room: (T, 3) m/s², room (ground) acceleration; g_eff = gravity - a_room.
    boxes: (O, 2, 3) object-space bounding box [min, max] corners, object scale applied.
    room: floor height, wall polygon, ceiling (default: a floor at z = 0).
    Returns an :class:`ImpactList` in time order.
    """
    p = params or ImpactParameters()
    if overrides:
        p = ImpactParameters(**{**asdict(p), **overrides})
    room = room or RoomGeometry()
    t = np.asarray(times, dtype=np.float64)
    x = np.asarray(positions, dtype=np.float64)
    q = np.asarray(quaternions, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3:
        raise QuakeError(f"positions must be (T, O, 3), got {x.shape}", field="positions")
    T, O = x.shape[:2]
    if t.shape != (T,):
        raise QuakeError(f"times must be ({T},), got {t.shape}", field="times")
    if q.shape != (T, O, 4):
        raise QuakeError(f"quaternions must be ({T}, {O}, 4), got {q.shape}", field="quaternions")
    if T >= 2 and not np.all(np.diff(t) > 0):
        raise QuakeError("times must be strictly increasing", field="times")
    m = np.broadcast_to(np.asarray(mass, dtype=np.float64), (O,)).copy()
    if boxes is not None:
        boxes = np.asarray(boxes, dtype=np.float64)
        if boxes.shape != (O, 2, 3):
            raise QuakeError(f"boxes must be ({O}, 2, 3), got {boxes.shape}", field="boxes")
    if size is None:
        if boxes is None:
            raise QuakeError("need size (bounding radii) or boxes", field="size")
        corners = np.maximum(np.abs(boxes[:, 0]), np.abs(boxes[:, 1]))
        size = np.linalg.norm(corners, axis=1)
    R = np.broadcast_to(np.asarray(size, dtype=np.float64), (O,)).copy()
    g = np.asarray(gravity, dtype=np.float64).reshape(3)
    a = np.zeros((T, 3)) if a_room is None else np.asarray(a_room, dtype=np.float64)
    if a.shape != (T, 3):
        raise QuakeError(f"a_room must be ({T}, 3), got {a.shape}", field="a_room")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(q)) and np.all(np.isfinite(a))):
        raise QuakeError("trajectories contain non-finite values", field="positions")

    out = ImpactList()
    report = {"n_frames": int(T), "n_objects": int(O), "candidates": 0, "no_partner": 0,
              "not_approaching": 0, "not_pushed_apart": 0, "pair_duplicates": 0, "impacts": 0, "parameters": asdict(p)}
    out.report = report
    if T < 3 or O == 0:
        return out

    g_eff = g[None, :] - a                                   # (T, 3)
    dt = np.diff(t)                                          # (T-1,)
    v = np.diff(x, axis=0) / dt[:, None, None]               # (T-1, O, 3) on intervals
    w = angular_velocity(q, t)                               # (T-1, O, 3)
    span = 0.5 * (dt[:-1] + dt[1:])                          # (T-2,) around frames 1..T-2
    r = np.diff(v, axis=0) - (g_eff[1:-1] * span[:, None])[:, None, :]   # (T-2, O, 3)
    # Noise floor per object: a jittery track (white position noise σ gives residuals of
    # about sqrt(6)·σ/Δt per axis) raises the thresholds to ``noise_sigmas`` times its
    # robust spread (the median spike), so its jitter cannot pass for impacts; clean
    # tracks keep the defaults.  Spikes are then recomputed with the raised threshold,
    # which decides which frames the baselines leave out.
    first_pass, _, _ = _spikes(r, p.baseline_offsets, p.dv_threshold)
    dv_min = np.maximum(p.dv_threshold, p.noise_sigmas * np.median(first_pass, axis=0))  # (O,)
    approach_min = np.maximum(p.min_approach_speed, dv_min / (1.54 * np.sqrt(3.0)))
    spike_lin, b_past, b_fut = _spikes(r, p.baseline_offsets, dv_min[None, :])   # (T-2, O), 2 x (T-2, O, 3)
    is_spike = spike_lin > dv_min[None, :]                   # (T-2, O): residual k = frame k+1
    spike = spike_lin
    if p.use_angular:
        dw = np.diff(w, axis=0)
        first_a, _, _ = _spikes(dw, p.baseline_offsets, p.dv_threshold, R[None, :])
        da_min = np.maximum(p.dv_threshold, p.noise_sigmas * np.median(first_a, axis=0))
        spike_ang = _spikes(dw, p.baseline_offsets, da_min[None, :], R[None, :])[0]
        is_spike |= spike_ang > da_min[None, :]
        spike = np.maximum(spike_lin, spike_ang)
    rot = quat_to_matrix(q)                                  # (T, O, 3, 3)
    shapes = _Shapes(boxes, R, p.surface_grid)
    walls = _polygon_edges(room.polygon) if room.polygon is not None else None
    t_mid = 0.5 * (t[:-1] + t[1:])
    n_int = T - 1

    def window(o, start, step):
        """Up to ``velocity_window`` intervals from ``start`` in direction ``step`` (-1 past,
        +1 future) without crossing a velocity spike of object o."""
        idx = [start]
        while len(idx) < p.velocity_window:
            nxt = idx[-1] + step
            between = min(idx[-1], nxt)           # residual between intervals nxt and idx[-1]
            if nxt < 0 or nxt >= n_int or is_spike[between, o]:
                break
            idx.append(nxt)
        return np.array(idx)

    cache: dict = {}

    def state(o, k0, k1, t_imp, side):
        key = (o, k0, k1, t_imp, side)
        if key not in cache:
            cache[key] = _state(o, k0, k1, t_imp, side)
        return cache[key]

    def _state(o, k0, k1, t_imp, side):
        """Mean velocity and ω of object o just before (side=-1) or after (+1) the cluster
        k0..k1, each interval velocity carried to t_imp with the smooth acceleration there
        (gravity plus sustained contact: ~0 when resting or sliding, g_eff in flight)."""
        if side < 0:
            idx, base, kb = window(o, k0, -1), b_past, k0
        else:
            idx, base, kb = window(o, min(k1 + 1, n_int - 1), +1), b_fut, k1
        acc = g_eff[kb + 1] + base[kb, o] / span[kb]
        vv = v[idx, o] + acc[None, :] * (t_imp - t_mid[idx])[:, None]
        return vv.mean(axis=0), w[idx, o].mean(axis=0)

    raw: list[Impact] = []
    for o in range(O):
        for cl in _clusters(np.flatnonzero(is_spike[:, o]), p.merge_frames, spike[:, o],
                            p.max_cluster_frames):
            report["candidates"] += 1
            fr = cl + 1                                       # residual index -> frame index
            k0, k1 = int(cl[0]), int(cl[-1])
            # Impact time from the split of the *first* impulse over its two frames
            # (later spikes of a merged contact, like a small second bounce, would pull
            # the weighted time late and the extrapolated speed up).
            head = cl[:2] if cl.size > 1 and cl[1] == k0 + 1 else cl[:1]
            wts = spike[head, o]
            t_imp = float(np.sum(wts * t[head + 1]) / np.sum(wts))
            v_o, w_o = state(o, k0, k1, t_imp, -1)
            found = []
            # Geometry at the frames around the first impulse (before, at, after it).
            for f in range(max(0, fr[0] - 1), min(T, fr[0] + 2)):
                for gaps, points, normal, partner, surface in _contacts(o, f, x, rot, shapes, room, walls, O):
                    v_rel = v_o + _cross(w_o, points - x[f, o])          # (k, 3)
                    if partner >= 0:
                        vp, wp = state(partner, k0, k1, t_imp, -1)
                        v_rel = v_rel - (vp + _cross(wp, points - x[f, partner]))
                    speed = np.linalg.norm(v_rel, axis=1)
                    ok = gaps <= p.contact_tolerance + speed * float(dt[min(f, T - 2)])
                    appr = -(v_rel @ normal)
                    for kk in np.flatnonzero(ok):
                        found.append((float(appr[kk]), float(speed[kk]), points[kk], normal, int(partner),
                                      surface, f, v_rel[kk]))
            if not found:
                report["no_partner"] += 1
                continue
            best = max(found, key=lambda c: c[0])
            approach, speed, point, normal, partner, surface, f, v_rel = best
            # A face landing flat closes equally at all its points: report their centre.
            tie = [c[2] for c in found if c[4] == partner and c[5] == surface and c[6] == f
                   and c[0] >= approach - 0.05 * abs(approach) - 1e-12]
            point = np.mean(tie, axis=0)
            if approach < approach_min[o]:
                report["not_approaching"] += 1
                continue
            # A real impact pushes the bodies apart along the normal; jitter does not.
            v_after, w_after = state(o, k0, k1, t_imp, +1)
            rel_after = v_after + _cross(w_after, point - x[f, o])
            if partner >= 0:
                vp, wp = state(partner, k0, k1, t_imp, +1)
                rel_after = rel_after - (vp + _cross(wp, point - x[f, partner]))
            if float(np.dot(rel_after - v_rel, normal)) < 0.5 * approach_min[o]:
                report["not_pushed_apart"] += 1
                continue
            # The contact point was found at frame f; carry it to the impact instant.
            if t[f] <= t_imp:
                point = point + (v_o + _cross(w_o, point - x[f, o])) * (t_imp - t[f])
            else:
                point = point + (v_after + _cross(w_after, point - x[f, o])) * (t_imp - t[f])
            pm = float(m[partner]) if partner >= 0 else float("inf")
            mu = m[o] if partner < 0 else m[o] * pm / (m[o] + pm)
            raw.append(Impact(frame=int(np.argmin(np.abs(t - t_imp))), time_s=t_imp, object_index=o,
                              partner_index=partner, relative_speed=speed,
                              position=np.asarray(point, dtype=np.float64),
                              energy_proxy=float(0.5 * mu * speed * speed), normal_speed=approach,
                              normal=np.asarray(normal, dtype=np.float64), surface=surface,
                              mass=float(m[o]), size=float(R[o]), partner_mass=pm,
                              impulse=float(np.linalg.norm(v_after - v_o))))

    # One object-object collision appears in both objects: keep one (the larger jump).
    raw.sort(key=lambda i: (i.time_s, i.object_index))
    window = p.merge_frames * float(np.max(dt)) + 1e-9
    dropped = set()
    for i, ia in enumerate(raw):
        if ia.partner_index < 0 or i in dropped:
            continue
        for j in range(i + 1, len(raw)):
            ib = raw[j]
            if ib.time_s - ia.time_s > window:
                break
            if j in dropped or ib.object_index != ia.partner_index or ib.partner_index != ia.object_index:
                continue
            dropped.add(j if ia.impulse >= ib.impulse else i)
            break
    report["pair_duplicates"] = len(dropped)
    out.extend(imp for k, imp in enumerate(raw) if k not in dropped)
    report["impacts"] = len(out)
    report["noise_floor_dv"] = [float(d) for d in dv_min]
    report["by_surface"] = {s: sum(1 for i in out if i.surface == s) for s in ("floor", "wall", "ceiling", "object")}
    return out


def _contacts(o, f, x, rot, shapes: _Shapes, room: RoomGeometry, walls, O):
    """Candidate contacts of object o at frame f: groups of (gaps (k,), points (k, 3),
    normal from partner to o, partner, surface)."""
    c = x[f, o]
    Ro = rot[f, o]
    pts = shapes.points(o, c, Ro)
    rad = shapes.size[o]
    res = []
    # Floor, ceiling and walls: every sample point near the lowest (highest, outermost) one is
    # a candidate contact of its own, because in a rocking or tipping impact the edge that
    # lands moves while the edge it pivots on does not; the caller keeps the fastest closing.
    up = np.array([0.0, 0.0, 1.0])
    if pts is not None:
        gaps = pts[:, 2] - room.floor_z
        k = gaps <= gaps.min() + _NEAR
        res.append((gaps[k], pts[k], up, ROOM, "floor"))
        if room.ceiling_z is not None:
            gaps = room.ceiling_z - pts[:, 2]
            k = gaps <= gaps.min() + _NEAR
            res.append((gaps[k], pts[k], -up, ROOM, "ceiling"))
    else:
        res.append((np.array([c[2] - rad - room.floor_z]), (c - rad * up)[None], up, ROOM, "floor"))
        if room.ceiling_z is not None:
            res.append((np.array([room.ceiling_z - c[2] - rad]), (c + rad * up)[None], -up, ROOM, "ceiling"))
    # Walls: signed distance inward from each edge segment's line, within the segment.
    if walls is not None:
        a, b, inward = walls
        P = pts[:, :2] if pts is not None else c[None, :2]
        for e in range(a.shape[0]):
            seg = b[e] - a[e]
            u = ((P - a[e]) @ seg) / (seg @ seg)
            signed = (P - a[e]) @ inward[e] - (rad if pts is None else 0.0)
            ok = (u > 0.0) & (u < 1.0)
            if not ok.any():
                continue
            g = np.where(ok, signed, np.inf)
            n3 = np.array([inward[e, 0], inward[e, 1], 0.0])
            k = g <= g.min() + _NEAR
            points = pts[k] if pts is not None else (c - rad * n3)[None]
            res.append((g[k], points, n3, ROOM, "wall"))
    # Other objects: broad phase by bounding spheres, then the sampled oriented boxes.
    others = np.arange(O) != o
    dcen = np.linalg.norm(x[f] - c, axis=1)
    near = np.flatnonzero(others & (dcen - shapes.size - rad < 0.25 + 0.5 * rad))
    for j in near:
        cj, Rj = x[f, j], rot[f, j]
        if pts is None or shapes.boxes is None:
            d = dcen[j]
            n = (c - cj) / d if d > 0 else np.array([0.0, 0.0, 1.0])
            res.append((np.array([d - rad - shapes.size[j]]), (cj + n * shapes.size[j])[None], n, int(j), "object"))
            continue
        pj = shapes.points(j, cj, Rj)
        d1, cp1, _ = _points_to_box(pts, cj, Rj, shapes.boxes[j, 0], shapes.boxes[j, 1])   # o's points vs box j
        d2, cp2, _ = _points_to_box(pj, c, Ro, shapes.boxes[o, 0], shapes.boxes[o, 1])     # j's points vs box o
        i1, i2 = int(np.argmin(d1)), int(np.argmin(d2))
        if d1[i1] <= d2[i2]:
            gap, pa, pb = d1[i1], pts[i1], cp1[i1]          # pa on o, pb on j
        else:
            gap, pa, pb = d2[i2], cp2[i2], pj[i2]
        diff = pa - pb
        nd = np.linalg.norm(diff)
        if nd > 1e-9:
            n = diff / nd
        else:
            n = (c - cj) / max(np.linalg.norm(c - cj), 1e-12)
        res.append((np.array([float(gap)]), (0.5 * (pa + pb))[None], n, int(j), "object"))
    return res
