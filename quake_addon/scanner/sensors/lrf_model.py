"""Hokuyo UTM-30LX sensor model over a virtual room (thesis 3.2.1, Table 3.2).

What the device does and how it is modelled (parameters in
:class:`LRFModelParams`, geometry in docs/scanner_geometry.md):

* **Scan geometry.**  1081 steps of 0.25 deg (1440 per turn, front step
  540) over 270 deg, in the head frame's x-z plane, which contains the
  vertical rotation axis: step s points at alpha = (s - 540) * 2 pi / 1440
  from straight up, d_head = (sin alpha, 0, cos alpha); the head turns by psi
  about the base z axis; the base stands at the spot with its yaw and small
  tilt: d_world = R_world_from_base . Rz(psi) . d_head, from the optical
  centre spot.location + R . Rz(psi) . lrf_offset.  A half turn covers all
  but the 45 deg cone below the scanner.
* **Range and precision** (Table 3.2): 0.1-30 m; Gaussian range noise
  sigma 10 mm up to 10 m and 30 mm beyond; 1 mm resolution (rounded to mm).
* **Mixed pixels.**  The beam is not a line: its footprint diverges by
  ~0.25 deg.  Each step casts ``sub_rays`` rays (centre, +-in plane,
  +-across the plane, at +-half the divergence).  When their ranges differ by
  more than ``mix_threshold_m`` the footprint straddles a depth edge and the
  device reports the power-weighted mean range: a "ghost" point between
  foreground and background, as real LRFs produce at edges.  Echoes farther
  apart than ``echo_separation_m`` separate instead, and the stronger group
  wins.  On a continuous surface the spread is small (or the mean equals the
  centre), so flat walls never give ghosts.
* **Dropouts.**  The return is detected with probability
  ``p = 1 / (1 + (e50 / e)^k1) * 1 / (1 + (P50 / P)^k2)`` with the effective
  reflectance ``e = ir_reflectance * cos(incidence)`` (footprint-weighted)
  and the received power ``P = e / r^2``.  The first factor makes dark,
  glossy surfaces (monitor screens, IR reflectance ~0.02) and glancing hits
  drop out, the second sets the range limit (P50 = 0.9 / 30^2: a white
  sheet at 30 m and a 10 % grey at 10 m are detected half of the time, as
  the data sheet's 30 m / 10 m ranges say).  A dropout reports error code 3.
* **Intensity.**  ``I = I_ref * e / max(r, r_sat)^q`` (1 m reference,
  saturating below ``r_sat``) with 3 % multiplicative noise, clipped to
  [0, 2^15] (the thesis' filter range; the wire carries 18 bits).
* **Error codes** (values below DMIN = 23 mm, as the device sends them):
  1 no object (nothing within 30 m, the beam leaves the world),
  2 too near (range below 0.1 m), 3 measurement error (a dropout),
  4 out of range (a noisy reading beyond DMAX 30 000 mm), 5 other (unused).

Randomness is deterministic: scan ``scan_index`` at spot ``spot.name`` uses
``numpy.random.default_rng([seed, crc32(spot.name), scan_index])``, so
:meth:`UTM30LXModel.scanline` and :meth:`UTM30LXModel.scan_many` give the
same numbers for the same scan in any order.

Throughput on the 2-core development machine: a full spot (720 scanlines x
1081 steps x 5 sub-rays = 3.9 M rays, office preset) takes ~1.9 s, 3-4 s while
the cores are busy (``tests/test_lrf_model.py::test_full_spot_time`` prints it).
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from quake_addon.geometry import rot_z_batch

# error codes below DMIN (docs/scanner_geometry.md, devices.md)
ERR_NO_OBJECT = 1
ERR_TOO_NEAR = 2
ERR_MEASUREMENT = 3
ERR_OUT_OF_RANGE = 4
ERR_OTHER = 5


@dataclass(frozen=True)
class LRFModelParams:
    """Named parameters of the UTM-30LX model (module docstring for the physics).

    Geometry: ``steps`` 1081, ``front_step`` 540, ``steps_per_turn`` 1440
    (0.25 deg), ``lrf_offset`` (m, head frame) of the optical centre from the
    rotation axis.  Range: ``dmin_mm`` 23 (smaller values are error codes),
    ``dmax_mm`` 30000, ``min_range_m`` 0.1, ``max_range_m`` 30.  Noise:
    ``sigma_near_m`` 0.010 up to ``sigma_switch_m`` 10 m, ``sigma_far_m``
    0.030 beyond.  Beam: ``beam_divergence_deg`` 0.25, ``sub_rays`` 1, 3 or
    5, ``sub_ray_weight`` (outer sub-rays' share of the beam profile relative
    to the centre), ``mix_threshold_m`` 0.03, ``echo_separation_m`` 2.0.
    Detection: ``dark_reflectance_50`` 0.05 and ``dark_steepness`` 4 (dark /
    glancing dropouts), ``power_50`` 0.001 and ``power_steepness`` 3 (range
    limit).  Intensity: ``intensity_ref`` 20000 (a 100 % reflector at 1 m,
    normal incidence), ``intensity_range_exponent`` 1, ``intensity_saturation_m``
    0.3, ``intensity_noise`` 0.03, ``intensity_max`` 2^15.
    """

    steps: int = 1081
    front_step: int = 540
    steps_per_turn: int = 1440
    lrf_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dmin_mm: int = 23
    dmax_mm: int = 30000
    min_range_m: float = 0.1
    max_range_m: float = 30.0
    sigma_near_m: float = 0.010
    sigma_far_m: float = 0.030
    sigma_switch_m: float = 10.0
    beam_divergence_deg: float = 0.25
    sub_rays: int = 5
    sub_ray_weight: float = 0.6
    mix_threshold_m: float = 0.03
    echo_separation_m: float = 2.0
    dark_reflectance_50: float = 0.05
    dark_steepness: float = 4.0
    power_50: float = 0.9 / 30.0 ** 2
    power_steepness: float = 3.0
    intensity_ref: float = 20000.0
    intensity_range_exponent: float = 1.0
    intensity_saturation_m: float = 0.3
    intensity_noise: float = 0.03
    intensity_max: int = 2 ** 15

    def __post_init__(self):
        if self.sub_rays not in (1, 3, 5):
            raise ValueError(f"sub_rays must be 1, 3 or 5, got {self.sub_rays}")


def _crc(name: str) -> int:
    return zlib.crc32(name.encode("utf-8"))


class UTM30LXModel:
    """The UTM-30LX over a :class:`~quake_addon.scanner.world.VirtualRoom`.

    ``scanline(room, spot, head_angle, scan_index)`` -> (ranges_mm int32
    (1081,), intensity int32 (1081,)); ``scan_many`` for many head angles in
    one vectorised cast; ``true_ranges`` for ground truth.  Head angles in
    radians (scalar per scan, or one per step for a head that turns during
    the 25 ms scan).
    """

    def __init__(self, params: LRFModelParams | None = None, seed: int = 0):
        self.params = params or LRFModelParams()
        self.seed = int(seed)
        p = self.params
        self._alpha = (np.arange(p.steps) - p.front_step) * (2 * math.pi / p.steps_per_turn)
        h = math.radians(p.beam_divergence_deg) / 2
        # sub-ray offsets (in-plane d_alpha, across-plane beta) and beam-profile weights
        offs = [(0.0, 0.0)]
        if p.sub_rays >= 3:
            offs += [(-h, 0.0), (h, 0.0)]
        if p.sub_rays == 5:
            offs += [(0.0, -h), (0.0, h)]
        self._offsets = np.asarray(offs)
        w = np.full(len(offs), p.sub_ray_weight)
        w[0] = 1.0
        self._profile = w / w.sum()

    # -- geometry -----------------------------------------------------------
    def step_angles(self) -> np.ndarray:
        """(1081,) step angles alpha (rad) from straight up, positive towards head +x."""
        return self._alpha.copy()

    def head_directions(self, sub: bool = False) -> np.ndarray:
        """Head-frame beam directions: (1081, 3), or (1081, S, 3) with the sub-rays."""
        if not sub:
            a = self._alpha
            return np.column_stack([np.sin(a), np.zeros_like(a), np.cos(a)])
        a = self._alpha[:, None] + self._offsets[None, :, 0]
        b = np.broadcast_to(self._offsets[None, :, 1], a.shape)
        cb = np.cos(b)
        return np.stack([np.sin(a) * cb, np.sin(b), np.cos(a) * cb], axis=-1)

    def beam_directions_world(self, spot, head_angle) -> np.ndarray:
        """(1081, 3) unit world directions of the steps' centre rays."""
        R = spot.rotation() @ rot_z_batch(head_angle)   # (3,3) or (1081,3,3)
        d = self.head_directions()
        if R.ndim == 2:
            return d @ R.T
        return np.einsum("nij,nj->ni", R, d)

    def beam_origins_world(self, spot, head_angle) -> np.ndarray:
        """(1081, 3) world positions of the optical centre for each step."""
        R = spot.rotation() @ rot_z_batch(head_angle)
        off = np.asarray(self.params.lrf_offset, float)
        o = np.asarray(spot.location, float) + (R @ off if R.ndim == 2 else np.einsum("nij,j->ni", R, off))
        return np.broadcast_to(o, (self.params.steps, 3)).copy()

    def beam_rays_world(self, spot, head_angle) -> tuple[np.ndarray, np.ndarray]:
        """(origins (1081, 3), directions (1081, 3)) of the centre rays."""
        return self.beam_origins_world(spot, head_angle), self.beam_directions_world(spot, head_angle)

    def _sub_rays_world(self, spot, head_angles: np.ndarray):
        """Origins (K, 3) or (K, 1081, 3) and directions (K, 1081, S, 3)."""
        p = self.params
        K = head_angles.shape[0]
        per_step = head_angles.ndim == 2
        R = spot.rotation()[None] @ rot_z_batch(head_angles.reshape(-1)).reshape(-1, 3, 3)
        dh = self.head_directions(sub=True)          # (1081, S, 3)
        if per_step:
            R = R.reshape(K, p.steps, 3, 3)
            d = np.einsum("knij,nsj->knsi", R, dh)
        else:
            R = R.reshape(K, 3, 3)
            d = np.einsum("kij,nsj->knsi", R, dh)
        off = np.asarray(p.lrf_offset, float)
        if not np.any(off):
            o = np.asarray(spot.location, float)       # one origin for every ray
        elif per_step:
            o = np.asarray(spot.location) + np.einsum("knij,j->kni", R, off)
        else:
            o = np.asarray(spot.location) + np.einsum("kij,j->ki", R, off)
        return o, d

    # -- ground truth -------------------------------------------------------
    def true_ranges(self, room, spot, head_angle) -> tuple[np.ndarray, np.ndarray]:
        """(t (1081,) m, inf on miss; object_index (1081,)) of the centre rays, noise-free."""
        o, d = self.beam_rays_world(spot, head_angle)
        h = room.cast(o, d, with_albedo=False)
        return h.t, h.object_index

    def true_hits(self, room, spot, head_angle):
        """The centre rays' RayHits (noise-free ground truth)."""
        o, d = self.beam_rays_world(spot, head_angle)
        return room.cast(o, d, with_albedo=False)

    # -- the device ---------------------------------------------------------
    def detection_probability(self, eff_reflectance, rng_m) -> np.ndarray:
        """Probability that a return of effective reflectance e at range r is detected."""
        p = self.params
        e = np.maximum(np.asarray(eff_reflectance, float), 1e-12)
        r = np.maximum(np.asarray(rng_m, float), 1e-3)
        power = e / (r * r)
        return (1.0 / (1.0 + (p.dark_reflectance_50 / e) ** p.dark_steepness)
                / (1.0 + (p.power_50 / power) ** p.power_steepness))

    def expected_intensity(self, eff_reflectance, rng_m) -> np.ndarray:
        """Noise-free intensity (before clipping) for effective reflectance e at range r."""
        p = self.params
        r = np.maximum(np.asarray(rng_m, float), p.intensity_saturation_m)
        return p.intensity_ref * np.asarray(eff_reflectance, float) / r ** p.intensity_range_exponent

    def scanline(self, room, spot, head_angle, scan_index: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """One 25 ms scan: (ranges_mm int32 (1081,), intensity int32 (1081,))."""
        ha = np.asarray(head_angle, dtype=np.float64)
        r, i = self.scan_many(room, spot, ha[None], [scan_index])
        return r[0], i[0]

    def scan_many(self, room, spot, head_angles, scan_indices=None, *,
                  chunk_scans: int = 48) -> tuple[np.ndarray, np.ndarray]:
        """K scans: (ranges_mm (K, 1081) int32, intensity (K, 1081) int32).

        ``head_angles``: (K,) radians, or (K, 1081) per step; ``scan_indices``
        (default 0..K-1) pick each scan's random stream.  Cast in chunks of
        ``chunk_scans`` scans (x 1081 x sub-rays rays) to bound memory.
        """
        p = self.params
        ha = np.asarray(head_angles, dtype=np.float64)
        if ha.ndim not in (1, 2) or (ha.ndim == 2 and ha.shape[1] != p.steps):
            raise ValueError(f"head_angles must be (K,) or (K, {p.steps}), got {ha.shape}")
        K = ha.shape[0]
        idx = np.arange(K) if scan_indices is None else np.asarray(scan_indices, dtype=np.int64)
        if idx.shape != (K,):
            raise ValueError(f"scan_indices must have {K} entries, got {idx.shape}")
        ranges = np.empty((K, p.steps), np.int32)
        inten = np.empty((K, p.steps), np.int32)
        for s in range(0, K, chunk_scans):
            e = min(K, s + chunk_scans)
            ranges[s:e], inten[s:e] = self._scan_chunk(room, spot, ha[s:e], idx[s:e])
        return ranges, inten

    def _scan_chunk(self, room, spot, ha, idx):
        p = self.params
        K, N, S = ha.shape[0], p.steps, len(self._offsets)
        o, d = self._sub_rays_world(spot, ha)
        if o.ndim > 1:  # per-scan / per-step origins: one per ray
            o = np.broadcast_to(o.reshape(K, -1, 1, 3) if o.ndim == 3 else o.reshape(K, 1, 1, 3),
                                (K, N, S, 3)).reshape(-1, 3)
        hits = room.cast(o, d.reshape(-1, 3), with_albedo=False)
        t = hits.t.reshape(K, N, S)
        valid = np.isfinite(t)
        eff = (hits.ir_reflectance * hits.cos_incidence).reshape(K, N, S)
        prof = self._profile
        # received power per sub-ray: profile x reflectance x cos / r^2 (misses: 0)
        tt = np.where(valid, t, 1.0)
        w = np.where(valid, prof * eff / np.maximum(tt, 0.5) ** 2, 0.0)
        any_valid = valid.any(axis=2)
        t_lo = np.where(valid, t, np.inf).min(axis=2)
        t_hi = np.where(valid, t, -np.inf).max(axis=2)
        t_lo = np.where(any_valid, t_lo, 0.0)     # no return at all: keep the arithmetic finite
        t_hi = np.where(any_valid, t_hi, 0.0)
        spread = t_hi - t_lo
        centre = t[:, :, 0]
        wsum = w.sum(axis=2)
        mean = np.where(wsum > 0, (w * tt).sum(axis=2) / np.where(wsum > 0, wsum, 1.0), centre)
        # far-apart echoes: the stronger group (split at the middle of the spread) wins
        mid = (t_lo + t_hi) / 2
        near = valid & (t <= mid[:, :, None])
        w_near = np.where(near, w, 0.0)
        w_far = w - w_near
        sn, sf = w_near.sum(axis=2), w_far.sum(axis=2)
        use = np.where((sn >= sf)[:, :, None], w_near, w_far)
        su = use.sum(axis=2)
        grouped = np.where(su > 0, (use * tt).sum(axis=2) / np.where(su > 0, su, 1.0), mean)
        edge = spread > p.mix_threshold_m
        r_true = np.where(edge, np.where(spread > p.echo_separation_m, grouped, mean),
                          np.where(valid[:, :, 0], centre, mean))
        # footprint-weighted effective reflectance (missing sub-rays count as dark)
        e_eff = (prof * np.where(valid, eff, 0.0)).sum(axis=2)

        # per-scan random streams (module docstring)
        noise = np.empty((K, N))
        u = np.empty((K, N))
        inoise = np.empty((K, N))
        for k in range(K):
            g = np.random.default_rng([self.seed, _crc(spot.name), int(idx[k])])
            noise[k] = g.standard_normal(N)
            u[k] = g.random(N)
            inoise[k] = g.standard_normal(N)
        sigma = np.where(r_true > p.sigma_switch_m, p.sigma_far_m, p.sigma_near_m)
        r_safe = np.where(any_valid, r_true, 1.0)
        measured = r_safe + sigma * noise
        mm = np.rint(measured * 1000.0)
        prob = self.detection_probability(e_eff, r_safe)
        detected = u < prob
        out = mm.astype(np.int64)
        out = np.where(out > p.dmax_mm, ERR_OUT_OF_RANGE, out)
        out = np.where(measured < p.min_range_m, ERR_TOO_NEAR, out)
        out = np.where(r_safe < p.min_range_m, ERR_TOO_NEAR, out)
        out = np.where(~detected & (r_safe >= p.min_range_m), ERR_MEASUREMENT, out)
        out = np.where(~any_valid | (r_safe > p.max_range_m), ERR_NO_OBJECT, out)
        ii = self.expected_intensity(e_eff, r_safe) * (1.0 + p.intensity_noise * inoise)
        ii = np.where(any_valid, ii, 0.0)
        ii = np.clip(np.rint(ii), 0, p.intensity_max)
        return out.astype(np.int32), ii.astype(np.int32)
