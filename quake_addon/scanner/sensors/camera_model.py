"""Sensor model of the scanner's wide-angle RGB camera (Asahi NCM13-K class; thesis 3.2.1-3.2.2).

What the camera of thesis Table 3.1 would output in a virtual room: 1280 x 1024 RGB,
fisheye 135° x 107°, portrait mount, with the artefacts the thesis' panorama stitching
(3.2.2) has to remove — auto exposure and auto white balance, which cause "bands of
different color and brightness" that Eq. (3.3) cancels, and vignetting, removed there
with the "naive cos⁴ model".

Pipeline of :meth:`WideAngleCamera.capture` (per frame)
------------------------------------------------------
1. **Rays**: one ray per pixel centre from the camera centre (``calibration.pixel_rays``
   rotated by ``ScannerCalibration.camera_pose_world``) through ``room.cast``.
2. **Radiance** (linear RGB, W·m⁻²·sr⁻¹ up to one common scale): Lambertian surfaces
   give ``albedo · E / π`` with the irradiance ``E = E_ambient + Σ_lights E_l · V_l``;
   ``E_l`` is inverse-square with the cosine at the surface (and for "panel"/"circular"
   lights, facing down, the emitter's cosine: a Lambertian emitter of flux P has the
   radiant intensity P/π · cos θ_l; a "point" light P/4π).  ``V_l`` is a hard shadow
   test (a ray towards the light centre).  ``E_ambient`` stands in for the
   inter-reflections a single-bounce renderer lacks: a room constant (RGB),
   ``ambient_fraction · Σ P_l colour_l / (4π d_ref²)`` (same in every frame, so the same surface
   point has the same radiance in every image — required for Eq. 3.3 to be solvable).
   Emissive surfaces are bright: light fixtures have the radiance of a Lambertian
   emitter, ``P · colour / (π · area)``; other emissive surfaces (windows) have
   ``window_radiance · albedo``; misses are black.
   *Reduced-resolution shadows*: shadow rays are cast from every ``shadow_scale``-th
   pixel in both directions; a full-resolution pixel takes its shadow value from those
   samples where its 2 x 2 neighbours agree (same visibility, same object), and casts
   its own shadow ray where they do not (shadow edges, object silhouettes).  Albedo,
   geometry and the unshadowed irradiance stay at full resolution, so the result
   equals the full-resolution render except where a shadow detail falls entirely
   between samples.  Default ``shadow_scale = 4`` (1/16 of the shadow rays plus the
   refinement, ~1/4 of a full-resolution shadow pass in the office preset); measured
   with :func:`shadow_error` against ``shadow_scale = 1``: mean luminance error < 1e-5
   of the mean, < 1e-4 of the pixels off by more than 1 % (office, stand-in room).
3. **Vignetting**: ``cos⁴ θ`` with θ the pixel ray's angle from the optical axis (the
   thesis' naive model; for a fisheye θ is the true ray angle, not atan of the pixel
   radius).  ``vignetting_exponent`` changes the 4.
4. **Auto exposure**: metering on the vignetted radiance (what the sensor sees):
   ``M = exp(Σ w log max(Y, floor))`` over a ``ae_subsample`` grid, Y the Rec. 709
   luminance, centre-weighted ``w ∝ cos⁴ θ`` (``ae_centre_weighted``; a flat mean would be
   dragged down by the fisheye's nearly black corners and overexpose the centre),
   floor = ``ae_floor_fraction`` · (99th percentile of Y) so that black misses do not
   drive the log-mean to -inf while the meter stays scale-invariant.  Exposure
   ``e = clip(ae_target / M, ae_min, ae_max)``: a scene 4x brighter gets a 4x smaller
   exposure, and a view containing a bright light or window is metered brighter and
   comes out darker.  Optional lag: ``ae_lag`` blends log e with the previous frame's
   (only when that frame was the previous index at the same spot; default 0 = settled,
   because the scanner stands still while the frame is grabbed).
   The sensor signal (fraction of full scale) is ``S = e · vignetting · radiance``;
   ``Frame.exposure`` is that e, so radiance = S / (e · vignetting).
5. **Sensor noise**: electrons ``S · full_well_e``, shot noise (Gaussian approximation of
   Poisson, variance = electrons) plus read noise ``read_noise_e``, clipped to [0, 1] of
   full scale (saturation), seeded per frame from (seed, spot name, frame index).
6. **Auto white balance**: gray world on the noise-free exposed signal, pixels below
   ``awb_saturation`` only: ``g_c = mean(G) / mean(c)``, normalised to g_G = 1, clamped to
   [awb_gain_min, awb_gain_max]; applied after saturation (as on a real sensor:
   raw → gains → clip).  ``Frame.wb_gains`` = (g_R, g_G, g_B).
7. **Tone curve**: sRGB transfer function to 8 bits (rounded): uint8 (1024, 1280, 3)
   RGB, row = image y.

So a pixel value decodes as ``srgb_decode(I)_c = clip(g_c · clip(e · v · L_c + n))`` (v = cos⁴ θ,
n the noise): the stitching recovers radiance as ``srgb_decode(I) / (g_c · e · v)``.

:meth:`true_albedo_image` and :meth:`true_radiance_image` give the ground truth without
any of 3-7, :meth:`true_exposure` the AE/AWB decision for a view.
"""
from __future__ import annotations

import dataclasses
import inspect
import math
import zlib
from typing import Any

import numpy as np

from quake_addon.scanner.calibration import ScannerCalibration, pixel_rays, ray_angles

LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)   # Rec. 709, linear RGB

OBJECT_LIGHT = -2
OBJECT_MISS = -3


@dataclasses.dataclass(frozen=True)
class CameraModelParams:
    """Named parameters of :class:`WideAngleCamera` (module docstring: the pipeline)."""
    # -- rendering (step 2)
    ambient_fraction: float = 0.3           # ambient irradiance / (Σ P / 4π d_ref²): inter-reflections
    ambient_reference_distance_m: float = 2.0
    ambient_irradiance: float | None = None  # absolute ambient irradiance (overrides the fraction)
    window_radiance: float = 8.0            # radiance of emissive non-light surfaces (daylit windows) per unit albedo: ~5x a lit wall
    default_light_area_m2: float = 0.36     # emitter area when a light's size is unknown (0.6 m panel)
    shadows: bool = True
    shadow_scale: int = 4                   # shadow rays every shadow_scale pixels (1 = every pixel)
    shadow_bias_m: float = 2e-3             # shadow-ray origin lift along the normal (no self-shadowing)
    # -- optics (step 3)
    vignetting: bool = True
    vignetting_exponent: float = 4.0        # cos^n θ, thesis: "naive cos^4 model"
    # -- auto exposure (step 4)
    auto_exposure: bool = True
    ae_target: float = 0.18                 # metered log-mean luminance -> 18 % of full scale
    ae_min: float = 1e-3                    # exposure clamps (about 1/10000 s .. 1/8 s with gain)
    ae_max: float = 30.0
    ae_floor_fraction: float = 1e-3         # log-meter floor relative to the 99th percentile
    ae_centre_weighted: bool = True         # meter weights ∝ cos^n θ (else a flat log-mean)
    ae_subsample: int = 8                   # meter on every 8th pixel (speed; a real AE meters zones)
    ae_lag: float = 0.0                     # 0 = settled; else log-blend weight of the previous frame
    fixed_exposure: float = 1.0             # exposure when auto_exposure is off
    # -- auto white balance (step 6)
    auto_white_balance: bool = True
    awb_gain_min: float = 0.25
    awb_gain_max: float = 4.0
    awb_saturation: float = 0.95            # pixels with a channel above this are not averaged
    fixed_wb_gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    # -- sensor (step 5): a 1/4" 1.3 MP CMOS, about 2.8 µm pixels
    noise: bool = True
    full_well_e: float = 4500.0
    read_noise_e: float = 4.0
    # -- frame timing (Frame.timestamp_s when no time is given)
    frame_interval_s: float = 0.5


@dataclasses.dataclass
class Frame:
    """One rendered camera frame and what the camera decided for it."""
    image: np.ndarray                       # uint8 (H, W, 3) sRGB, RGB order, row = image y
    exposure: float                         # relative multiplier e: signal = e · vignetting · radiance
    wb_gains: tuple[float, float, float]    # (g_R, g_G, g_B) applied after exposure
    head_angle_rad: float
    frame_index: int
    spot_name: str
    timestamp_s: float
    linear: np.ndarray | None = None        # float32 (H, W, 3) pre-quantisation linear output (if asked)


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """sRGB transfer function (IEC 61966-2-1) of linear values in [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def srgb_decode(v: np.ndarray) -> np.ndarray:
    """Inverse sRGB transfer: 8-bit values (or [0, 1] floats if ``v`` is float) to linear."""
    v = np.asarray(v)
    x = v.astype(np.float64) / 255.0 if v.dtype == np.uint8 else v.astype(np.float64)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def srgb_slope(x: np.ndarray) -> np.ndarray:
    """d srgb_encode / dx at linear x (for noise propagation)."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92, 1.055 / 2.4 * np.power(np.maximum(x, 1e-12), 1.0 / 2.4 - 1.0))


def _rng(seed: int, spot_name: str, frame_index: int) -> np.random.Generator:
    # zlib.crc32 is stable across runs (unlike hash()), so frames are reproducible.
    return np.random.default_rng(np.random.SeedSequence(
        [int(seed) & 0xFFFFFFFF, zlib.crc32(str(spot_name).encode("utf-8")), int(frame_index) & 0xFFFFFFFF]))


def _light_area(light, default: float) -> float:
    size = getattr(light, "size", None)
    if size is None:
        return default
    s = np.atleast_1d(np.asarray(size, dtype=float)).ravel()
    if s.size == 0 or not np.all(np.isfinite(s)) or np.any(s <= 0):
        return default
    kind = getattr(light, "type", "panel")
    if kind == "circular":
        return math.pi * (s[0] / 2.0) ** 2      # size = diameter
    if s.size == 1:
        return float(s[0] * s[0])               # square panel of side `size`
    return float(s[0] * s[1])


def _light_normal(light) -> np.ndarray:
    n = getattr(light, "normal", None)
    if n is None:
        return np.array([0.0, 0.0, -1.0])       # ceiling fixtures face down
    n = np.asarray(n, dtype=float)
    return n / np.linalg.norm(n)


def _cast_geometry(room, origins, directions):
    """``room.cast`` without texture evaluation where the room supports it (shadow rays)."""
    kind = type(room)
    flag = _NO_ALBEDO.get(kind)
    if flag is None:
        try:
            flag = "with_albedo" in inspect.signature(room.cast).parameters
        except (TypeError, ValueError):
            flag = False
        _NO_ALBEDO[kind] = flag
    return room.cast(origins, directions, with_albedo=False) if flag else room.cast(origins, directions)


_NO_ALBEDO: dict[type, bool] = {}


class WideAngleCamera:
    """The NCM13-K-like wide-angle camera: renders, exposes, white-balances, adds noise.

    ``calibration`` gives intrinsics (fisheye K, D), mount and offset; ``params`` the
    sensor behaviour; ``seed`` with (spot name, frame index) makes every frame's noise
    reproducible.
    """

    def __init__(self, calibration: ScannerCalibration, params: CameraModelParams = CameraModelParams(),
                 seed: int = 0):
        self.calibration = calibration
        self.params = params
        self.seed = int(seed)
        cam = calibration.camera
        self.width, self.height = int(cam.width), int(cam.height)
        self._rays = pixel_rays(calibration)                       # (H, W, 3) float32, cached
        theta = ray_angles(calibration)
        self._vignetting = np.power(np.clip(np.cos(theta), 0.0, 1.0),
                                    params.vignetting_exponent).astype(np.float32)
        self._last_ae: tuple[str, int, float] | None = None      # (spot, frame index, exposure) for ae_lag
        # Centre-weighted metering (weights ∝ cos^n θ on the metering grid, sum 1): with the
        # fisheye's deep corner falloff a flat log-mean would be dragged down by the corners
        # and overexpose the centre; real AE meters the centre zones most.
        k = max(int(params.ae_subsample), 1)
        wts = self._vignetting[k // 2::k, k // 2::k].reshape(-1).astype(np.float64)
        if params.ae_centre_weighted and wts.sum() > 0:
            self._ae_weights = wts / wts.sum()
        else:
            self._ae_weights = np.full(wts.size, 1.0 / wts.size)

    # ----------------------------------------------------------------- public API
    @property
    def vignetting(self) -> np.ndarray:
        """(H, W) float32 vignetting factor (cos^n θ, or ones when vignetting is off)."""
        if not self.params.vignetting:
            return np.ones_like(self._vignetting)
        return self._vignetting

    def capture(self, room, spot, head_angle_rad: float, frame_index: int,
                timestamp_s: float | None = None, keep_linear: bool = False) -> Frame:
        """Render the frame the camera takes at ``spot`` with the head at ``head_angle_rad``."""
        p = self.params
        radiance = self._render(room, spot, head_angle_rad)["radiance"]
        exposure, gains = self._decide(radiance, spot, frame_index)
        # In place (a frame is 15 MB of float32 per temporary): signal = e · vignetting · L.
        sig = radiance
        sig *= (self.vignetting * np.float32(exposure))[..., None]
        if p.noise:
            rng = _rng(self.seed, getattr(spot, "name", str(spot)), frame_index)
            n = rng.standard_normal(sig.shape, dtype=np.float32)
            fw = np.float32(p.full_well_e)
            # electrons + sqrt(electrons + read²) · N(0, 1), back in fractions of full well
            tmp = sig * fw
            tmp += np.float32(p.read_noise_e) ** 2
            np.sqrt(tmp, out=tmp)
            tmp *= n
            tmp /= fw
            sig += tmp
        np.clip(sig, 0.0, 1.0, out=sig)                                   # saturation in the raw signal
        sig *= np.asarray(gains, dtype=np.float32)
        np.clip(sig, 0.0, 1.0, out=sig)
        image = self._to_uint8(sig)
        ts = float(timestamp_s) if timestamp_s is not None else frame_index * p.frame_interval_s
        return Frame(image=image, exposure=float(exposure), wb_gains=tuple(float(g) for g in gains),
                     head_angle_rad=float(head_angle_rad), frame_index=int(frame_index),
                     spot_name=str(getattr(spot, "name", spot)), timestamp_s=ts,
                     linear=sig if keep_linear else None)

    def true_albedo_image(self, room, spot, head_angle_rad: float) -> np.ndarray:
        """(H, W, 3) float32 linear albedo of what each pixel sees (0 for misses).

        Ground truth for colour metrics: no lighting, AE, AWB, vignetting or noise.
        Emissive surfaces report their albedo (their colour).
        """
        hits, _ = self._cast_view(room, spot, head_angle_rad)
        alb = np.asarray(hits.albedo, dtype=np.float32).reshape(self.height, self.width, 3).copy()
        alb[~np.isfinite(np.asarray(hits.t)).reshape(self.height, self.width)] = 0.0
        return alb

    def true_radiance_image(self, room, spot, head_angle_rad: float) -> np.ndarray:
        """(H, W, 3) float32 linear radiance (step 2 only): the scene before the camera."""
        return self._render(room, spot, head_angle_rad)["radiance"]

    def true_exposure(self, room, spot, head_angle_rad: float,
                      frame_index: int | None = None) -> tuple[float, tuple[float, float, float]]:
        """(exposure, wb_gains) the AE/AWB choose for this view (what ``capture`` records).

        Without ``frame_index`` the lag state is ignored (the settled decision).
        """
        radiance = self._render(room, spot, head_angle_rad)["radiance"]
        saved = self._last_ae
        e, g = self._decide(radiance, spot, -10 if frame_index is None else frame_index, remember=False)
        self._last_ae = saved
        return float(e), tuple(float(x) for x in g)

    def noise_sigma(self, signal: np.ndarray | float) -> np.ndarray:
        """Std of the raw signal (fraction of full scale) at a noise-free signal level."""
        p = self.params
        s = np.asarray(signal, dtype=np.float64)
        return np.sqrt(np.maximum(s, 0.0) * p.full_well_e + p.read_noise_e ** 2) / p.full_well_e

    def ambient_irradiance(self, room) -> np.ndarray:
        """The room's ambient irradiance E_ambient (RGB; the same for every frame of the room).

        ``ambient_fraction · Σ P_l · colour_l / (4π d_ref²)``: inter-reflected light keeps
        the colour of the lights (a warm lamp gives a warm ambient), or the absolute
        ``ambient_irradiance`` (white) when set.
        """
        p = self.params
        if p.ambient_irradiance is not None:
            return np.full(3, float(p.ambient_irradiance), dtype=np.float32)
        total = np.zeros(3)
        for l in getattr(room, "lights", []):
            total += float(getattr(l, "power", 0.0)) * np.asarray(getattr(l, "colour", (1, 1, 1)), dtype=float)
        return (p.ambient_fraction * total / (4.0 * math.pi * p.ambient_reference_distance_m ** 2)).astype(np.float32)

    # ----------------------------------------------------------------- internals
    def _cast_view(self, room, spot, head_angle_rad):
        r, c = self.calibration.camera_pose_world(spot, head_angle_rad)
        # Unit rays stay unit under a rotation (float32: |d| = 1 ± 1e-7; the world renormalises).
        dirs = self._rays.reshape(-1, 3) @ r.T.astype(np.float32)
        # One shared origin: the world's cast takes a (3,) origin (and is faster with it).
        return room.cast(np.asarray(c, dtype=np.float64).reshape(3), dirs), dirs

    def _render(self, room, spot, head_angle_rad) -> dict[str, Any]:
        """Step 2: the linear radiance image and the geometry used for it."""
        p = self.params
        h, w = self.height, self.width
        hits, _ = self._cast_view(room, spot, head_angle_rad)
        t = np.asarray(hits.t, dtype=np.float32)
        hit = np.isfinite(t)
        emissive = np.asarray(hits.emissive, dtype=bool) & hit
        surf = hit & ~emissive
        albedo = np.asarray(hits.albedo, dtype=np.float32)
        # Misses may carry NaN/inf points: zero them so the light maths stays finite.
        points = np.where(surf[:, None], np.asarray(hits.point, dtype=np.float32), np.float32(0.0))
        normals = np.where(surf[:, None], np.asarray(hits.normal, dtype=np.float32), np.float32(0.0))
        obj = np.asarray(hits.object_index).astype(np.int32)

        lights = list(getattr(room, "lights", []))
        irr = np.zeros((h * w, 3), dtype=np.float32)
        irr += self.ambient_irradiance(room)[None, :] * surf[:, None]
        # Structure-of-arrays copies: per-component 1-D maths is ~5x faster than (N, 3) einsums.
        soa_p, soa_n = np.ascontiguousarray(points.T), np.ascontiguousarray(normals.T)
        # Scalar irradiance summed per light colour (rooms usually have one), then one RGB pass.
        by_colour: dict[tuple, np.ndarray] = {}
        for light in lights:
            e = self._light_irradiance(light, soa_p, soa_n)
            e *= surf
            if p.shadows:
                e *= self._visibility(room, points, normals, np.asarray(light.position, np.float32), e, obj)
            key = tuple(float(c) for c in np.ravel(getattr(light, "colour", (1.0, 1.0, 1.0))))
            if key in by_colour:
                by_colour[key] += e
            else:
                by_colour[key] = e
        for colour, e in by_colour.items():
            irr += e[:, None] * np.asarray(colour, dtype=np.float32)[None, :]
        radiance = albedo * irr
        radiance *= np.float32(1.0 / math.pi)
        if emissive.any():
            idx = np.nonzero(emissive)[0]
            radiance[idx] = self._emitted(room, lights, obj[idx], albedo[idx],
                                          np.asarray(hits.point, dtype=np.float32)[idx])
        radiance[~hit] = 0.0
        return {"radiance": radiance.reshape(h, w, 3), "hits": hits}

    @staticmethod
    def _light_irradiance(light, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Unshadowed irradiance (per point, W/m² per unit colour) from one light.

        ``p``, ``n``: (3, N) points and unit normals.  Point light: P/4π · cos θ_s / d²;
        panel/circular (Lambertian emitter facing ``normal``, default down):
        P/π · cos θ_l · cos θ_s / d².
        """
        lp = np.asarray(light.position, dtype=np.float32)
        vx, vy, vz = lp[0] - p[0], lp[1] - p[1], lp[2] - p[2]
        d2 = vx * vx + vy * vy + vz * vz
        # A finite emitter does not blow up at its own surface: floor d² at (10 cm)².
        np.maximum(d2, np.float32(0.01), out=d2)
        cos_s_d = n[0] * vx + n[1] * vy + n[2] * vz            # cos θ_s · d
        np.maximum(cos_s_d, np.float32(0.0), out=cos_s_d)
        power = float(getattr(light, "power", 0.0))
        if getattr(light, "type", "point") in ("panel", "circular"):
            nl = _light_normal(light).astype(np.float32)
            cos_l_d = -(nl[0] * vx + nl[1] * vy + nl[2] * vz)   # cos θ_l · d
            np.maximum(cos_l_d, np.float32(0.0), out=cos_l_d)
            e = cos_s_d * cos_l_d
            e /= d2 * d2
            e *= np.float32(power / math.pi)
        else:
            e = cos_s_d / (d2 * np.sqrt(d2))
            e *= np.float32(power / (4.0 * math.pi))
        return e

    def _shadow_cast(self, room, ps: np.ndarray, ns: np.ndarray, lp: np.ndarray) -> np.ndarray:
        """True where the segment from each surface point (N, 3) to the light centre is free."""
        p = self.params
        v = lp[None, :] - ps
        dist = np.sqrt(np.einsum("ij,ij->i", v, v))
        omega = (v / np.maximum(dist, np.float32(1e-9))[:, None]).astype(np.float32)
        origins = (ps + ns * np.float32(p.shadow_bias_m)).astype(np.float32)
        hits = _cast_geometry(room, origins, omega)
        t = np.asarray(hits.t, dtype=np.float32)
        # Emissive geometry (the fixture itself, windows) does not block its own light.
        blocked = (t < dist - np.float32(p.shadow_bias_m) - np.float32(1e-3) * dist) \
            & ~np.asarray(hits.emissive, dtype=bool)
        return ~blocked

    def _cells(self, s: int):
        """Cached reduced-resolution grid: sample pixel indices and each pixel's cell."""
        key = (self.height, self.width, s)
        if getattr(self, "_cells_key", None) != key:
            h, w = self.height, self.width
            rows, cols = np.arange(0, h, s), np.arange(0, w, s)
            grid = (rows[:, None] * w + cols[None, :]).ravel()
            cy = np.minimum(np.arange(h) // s, rows.size - 1)
            cx = np.minimum(np.arange(w) // s, cols.size - 1)
            cell_of = (cy[:, None] * cols.size + cx[None, :]).ravel().astype(np.int32)
            self._cells_key, self._cells_val = key, (grid, cell_of, (rows.size, cols.size))
        return self._cells_val

    def _visibility(self, room, ps, ns, lp, e, obj) -> np.ndarray:
        """Shadow factor (float32, per pixel) of one light; reduced resolution + refinement.

        Shadow rays go out from every ``shadow_scale``-th pixel of both axes.  A cell of
        2 x 2 samples whose four values agree, are all lit surfaces and lie on one object
        hands its value to the full-resolution pixels in it that are on that object; every
        other lit pixel (shadow edges, silhouettes, grazing light) casts its own ray.
        """
        s = max(int(self.params.shadow_scale), 1)
        lit = np.nonzero(e > 0)[0]
        v = np.ones(e.shape, dtype=np.float32)
        if s == 1 or lit.size == 0:
            if lit.size:
                v[lit] = self._shadow_cast(room, ps[lit], ns[lit], lp)
            return v
        grid, cell_of, (nh, nw) = self._cells(s)
        samp = grid[e[grid] > 0]
        vs = np.full(e.shape, -1, dtype=np.int8)          # 1 free, 0 blocked, -1 not a lit surface
        if samp.size:
            vs[samp] = self._shadow_cast(room, ps[samp], ns[samp], lp)
        low = np.pad(vs[grid].reshape(nh, nw), ((0, 1), (0, 1)), mode="edge")
        olow = np.pad(obj[grid].reshape(nh, nw), ((0, 1), (0, 1)), mode="edge")
        c = low[:-1, :-1]
        oc = olow[:-1, :-1]
        ok = (c >= 0)
        for a, b in ((0, 1), (1, 0), (1, 1)):
            ok &= (low[a:a + nh, b:b + nw] == c) & (olow[a:a + nh, b:b + nw] == oc)
        ok, c, oc = ok.ravel(), c.ravel(), oc.ravel()
        agree = ok[cell_of] & (obj == oc[cell_of])
        v = np.clip(c, 0, 1).astype(np.float32)[cell_of]
        refine = np.nonzero(~agree & (e > 0))[0]
        if refine.size:
            v[refine] = self._shadow_cast(room, ps[refine], ns[refine], lp)
        return v

    def _emitted(self, room, lights, obj, albedo, points) -> np.ndarray:
        """Radiance of emissive hits: fixtures P·colour/(π·area), other emitters window_radiance·albedo."""
        p = self.params
        rad = albedo * np.float32(p.window_radiance)
        is_light = obj == OBJECT_LIGHT
        if is_light.any() and lights:
            pos = np.array([np.asarray(l.position, dtype=np.float32) for l in lights])
            lp = points[is_light]
            nearest = np.argmin(((lp[:, None, :] - pos[None, :, :]) ** 2).sum(-1), axis=1)
            lum = np.array([float(getattr(l, "power", 0.0)) / (math.pi * _light_area(l, p.default_light_area_m2))
                            * np.asarray(getattr(l, "colour", (1, 1, 1)), dtype=float) for l in lights],
                           dtype=np.float32)
            rad[is_light] = lum[nearest]
        return rad

    def _decide(self, radiance: np.ndarray, spot, frame_index: int,
                remember: bool = True) -> tuple[float, np.ndarray]:
        """Steps 4 and 6: exposure from the log-mean luminance, gray-world WB gains.

        Both meter the vignetted radiance (what reaches the sensor) on the subsampling grid.
        """
        p = self.params
        k = max(int(p.ae_subsample), 1)
        sub = (radiance[k // 2::k, k // 2::k] * self.vignetting[k // 2::k, k // 2::k, None]).reshape(-1, 3)
        sub = sub.astype(np.float64)
        if p.auto_exposure:
            y = sub @ LUMA.astype(np.float64)
            top = float(np.percentile(y, 99)) if y.size else 0.0
            if top > 0:
                floor = top * p.ae_floor_fraction
                metered = float(np.exp(np.sum(self._ae_weights * np.log(np.maximum(y, floor)))))
                e = p.ae_target / metered
            else:
                e = p.ae_max                              # all dark: open up fully
            e = float(np.clip(e, p.ae_min, p.ae_max))
            spot_name = str(getattr(spot, "name", spot))
            if p.ae_lag > 0 and self._last_ae is not None and self._last_ae[0] == spot_name \
                    and self._last_ae[1] == frame_index - 1:
                e = float(np.exp((1 - p.ae_lag) * math.log(e) + p.ae_lag * math.log(self._last_ae[2])))
            if remember:
                self._last_ae = (spot_name, int(frame_index), e)
        else:
            e = float(p.fixed_exposure)
        if p.auto_white_balance:
            s = sub * e
            ok = np.all(s < p.awb_saturation, axis=1) & (s.sum(axis=1) > 0)
            if np.count_nonzero(ok) >= 16:
                means = s[ok].mean(axis=0)
                if np.all(means > 0):
                    g = means[1] / means
                    gains = np.clip(g, p.awb_gain_min, p.awb_gain_max)
                else:
                    gains = np.ones(3)
            else:
                gains = np.ones(3)
        else:
            gains = np.asarray(p.fixed_wb_gains, dtype=float)
        return e, gains

    @staticmethod
    def _to_uint8(lin: np.ndarray) -> np.ndarray:
        # The exact sRGB curve (a power per value) costs ~0.3 s per frame in numpy; a lookup
        # table on the 16-bit quantised signal, evaluated at each bin's centre, is within
        # 0.05 LSB of it everywhere (steepest near black: 12.92 · 255 / 65535 LSB per bin).
        return _SRGB_LUT[np.minimum((lin * _LUT_N).astype(np.int32), _LUT_N)]


_LUT_N = 65535
_SRGB_LUT = np.rint(srgb_encode((np.arange(_LUT_N + 1) + 0.5) / _LUT_N) * 255.0).clip(0, 255).astype(np.uint8)
_SRGB_LUT[-1] = 255


def shadow_error(camera: WideAngleCamera, room, spot, head_angle_rad: float, return_images: bool = False):
    """Colour error of reduced-resolution shadows against full-resolution shadow rays.

    Returns the mean absolute luminance difference relative to the mean luminance, the
    largest per-pixel relative difference and the fraction of pixels that differ by more
    than 1 % (and, with ``return_images``, the two radiance images).
    """
    full = WideAngleCamera(camera.calibration, dataclasses.replace(camera.params, shadow_scale=1), camera.seed)
    a = camera.true_radiance_image(room, spot, head_angle_rad)
    b = full.true_radiance_image(room, spot, head_angle_rad)
    ya, yb = a @ LUMA, b @ LUMA
    ref = max(float(np.mean(yb)), 1e-12)
    d = np.abs(ya - yb)
    rel = d / np.maximum(yb, 1e-3 * ref)
    err = {"mean_abs_rel": float(np.mean(d) / ref), "max_rel": float(rel.max()),
           "fraction_over_1pct": float(np.mean(rel > 0.01))}
    return (err, a, b) if return_images else err
