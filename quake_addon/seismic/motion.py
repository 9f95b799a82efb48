"""From an earthquake record to the room motion a simulation applies (thesis 3.5.1).

The thesis treats the room as an inertial frame accelerated with the ground
acceleration: EW, NS, UD map to X, Y, Z, the record is resampled to the
simulation's frame rate with a low-pass against aliasing, and objects feel the
inertial force ``-m a_room(t)``, i.e. effective gravity ``g - a_room(t)``.

Steps, each with its named parameter (:class:`MotionParameters`):

1. ``window_s``: choose the window of that length holding the most shaking
   energy (Arias intensity of the vector sum, ``sum |a|^2 dt``), as the thesis'
   two-minute sessions were cut around the clearest peaks (4.2.1); shorter
   records are used whole.
2. ``taper_s``: raised-cosine ramps at both ends so the room starts and ends at rest.
3. ``intensity``: scale to a requested JMA intensity (a number like 6.6 or a
   class like "6-", aiming at the class middle).  The JMA filters are linear, so
   scaling by ``s`` moves the intensity by ``2 log10(s)`` exactly:
   ``s = 10 ** ((I_target - I_window) / 2)``.
4. ``azimuth_deg``: map EW/NS/UD to X/Y/Z; the room's +Y axis points at this
   compass bearing (0 = north, 90 = east), X is 90 degrees clockwise of it.
5. ``rate_hz``: resample (polyphase, with its Kaiser-window FIR low-pass
   against aliasing when downsampling) to the simulation rate, 60-480 Hz.
6. Baseline correction so velocity and displacement stay bounded (the Blender
   side moves the camera with the room displacement): a zero-phase Butterworth
   high-pass (``baseline_highpass_hz``, ``baseline_highpass_order``) on zero
   padding, trapezoidal integration, then the least-squares polynomial
   ``p(t) = sum_{k=2..K} c_k t^k`` (``baseline_poly_degree`` = K) fitted to the
   displacement under the constraints ``p(T) = d(T)``, ``p'(T) = v(T)``;
   subtracting ``p, p', p''`` from displacement, velocity and acceleration keeps
   the three consistent and makes the room start and end at rest at the origin.
7. A final linear rescale makes the achieved intensity of the simulation-rate
   acceleration equal the target (the filters above move it by ~0.01).

The room's storey (``building``, ``storey``; :mod:`.building`): after step 4 the ground
acceleration goes through a shear building and the room moves with the absolute acceleration of
the floor it stands on.  The target intensity and the scale factor remain the *ground's* (a user
chooses how strong the earthquake is; the floor's intensity follows from the building), so step 7
rescales by the ground's achieved intensity; ``info`` reports both intensities.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np
from scipy import signal

from ..atomic import atomic_path, write_json_atomic
from ..errors import QuakeError, UsageError
from .building import BuildingModel, check_storey, floor_acceleration
from .jma_intensity import class_target, compute_intensity_array, normalise_class, round_jma, intensity_class
from .record import GAL, QuakeRecord

MOTION_FORMAT = "quake-motion"
MOTION_VERSION = 1
MIN_RATE_HZ = 60.0
MAX_RATE_HZ = 480.0


@dataclass
class MotionParameters:
    """Named parameters of the record-to-motion chain (see module docstring)."""

    intensity: float | str | None = None   # None: keep the record's own amplitude
    window_s: float | None = 120.0          # None: the whole record
    taper_s: float = 2.0
    rate_hz: float = 120.0
    azimuth_deg: float = 0.0
    baseline_highpass_hz: float = 0.05
    baseline_highpass_order: int = 2        # applied forward and backward: effective order 4
    baseline_poly_degree: int = 6
    building: BuildingModel | None = None   # None: the room is on the ground
    storey: int = 1                         # the room's storey in ``building`` (1 = ground floor)

    def validate(self) -> None:
        if not (MIN_RATE_HZ <= float(self.rate_hz) <= MAX_RATE_HZ):
            raise UsageError(f"--rate must be between {MIN_RATE_HZ:g} and {MAX_RATE_HZ:g} Hz, got {self.rate_hz:g}")
        if self.window_s is not None and not (self.window_s > 1.0):
            raise UsageError(f"--window must be longer than 1 s, got {self.window_s:g}")
        if self.taper_s < 0:
            raise UsageError(f"--taper must not be negative, got {self.taper_s:g}")
        if not (0 < self.baseline_highpass_hz < 1.0):
            raise UsageError(f"baseline high-pass must lie in (0, 1) Hz, got {self.baseline_highpass_hz:g}")
        if not (2 <= int(self.baseline_poly_degree) <= 10):
            raise UsageError("baseline polynomial degree must be 2..10")
        if not math.isfinite(float(self.azimuth_deg)):
            raise UsageError("--azimuth must be a finite number of degrees")
        if self.building is not None:
            check_storey(self.building, self.storey)
        elif self.storey != 1:
            raise UsageError("--storey needs the building: give --storeys N (and --building rc|steel|wood)")


def parse_intensity(value) -> tuple[float, str]:
    """A target intensity from a number ('6.6') or a class ('6-', '6弱'): (value, description)."""
    if value is None:
        raise UsageError("no target intensity given")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        v = float(value)
        if not math.isfinite(v):
            raise UsageError("target intensity must be finite")
        return v, f"{v:g}"
    text = str(value).strip()
    # A bare digit like "4" or "7" is both a number and a class; as a class it
    # means the middle of the class interval, which is what people mean by "intensity 4".
    try:
        cls = normalise_class(text)
        return class_target(cls), f"class {cls} (aiming at its middle)"
    except UsageError:
        pass
    try:
        v = float(text)
    except ValueError:
        raise UsageError(f"--intensity {text!r} is neither a number (e.g. 6.6) nor a JMA class "
                         "(0..7, 5-, 5+, 6-, 6+, 5弱, 5強, 6弱, 6強)") from None
    if not math.isfinite(v) or not (-3.0 <= v <= 8.0):
        raise UsageError(f"--intensity {text!r} is outside the JMA scale (-3 .. 8)")
    return v, f"{v:g}"


@dataclass
class PreparedWindow:
    """The windowed, tapered, scaled record at its own sampling rate, in room axes."""

    acc_xyz: np.ndarray        # (N, 3) m/s^2, X/Y/Z of the room: the floor's absolute acceleration
    dt: float
    start_s: float             # window start, seconds from the record start
    scale_factor: float
    window_intensity_raw: float  # before scaling
    target_intensity: float | None
    target_description: str | None
    record: QuakeRecord
    params: MotionParameters
    ground_acc_xyz: np.ndarray | None = None   # (N, 3) the ground's, when the room is up in a building
    floor_amplification: float = 0.0          # the floor's JMA intensity minus the ground's


def strongest_window(acc: np.ndarray, dt: float, window_s: float | None) -> tuple[int, int]:
    """Start and end sample of the window of ``window_s`` with the most energy."""
    n = acc.shape[0]
    if window_s is None:
        return 0, n
    w = int(round(window_s / dt))
    if w >= n:
        return 0, n
    energy = np.concatenate([[0.0], np.cumsum(np.einsum("ij,ij->i", acc, acc))])
    sums = energy[w:] - energy[:-w]
    start = int(np.argmax(sums))
    return start, start + w


def cosine_taper(n: int, ramp: int) -> np.ndarray:
    taper = np.ones(n)
    ramp = min(ramp, n // 2)
    if ramp > 0:
        r = 0.5 * (1.0 - np.cos(np.pi * (np.arange(ramp) + 0.5) / ramp))
        taper[:ramp] = r
        taper[n - ramp:] = r[::-1]
    return taper


def enu_to_room(ew: np.ndarray, ns: np.ndarray, ud: np.ndarray, azimuth_deg: float) -> np.ndarray:
    """Rotate east/north/up into room X/Y/Z; the room's +Y points at ``azimuth_deg``."""
    th = math.radians(azimuth_deg)
    c, s = math.cos(th), math.sin(th)
    x = ew * c - ns * s
    y = ew * s + ns * c
    return np.column_stack([x, y, ud])


def prepare_window(record: QuakeRecord, params: MotionParameters) -> PreparedWindow:
    """Steps 1-4: window, taper, scale, map axes (at the record's own rate)."""
    params.validate()
    nsew = record.stacked()
    nsew = nsew - nsew.mean(axis=0)
    i0, i1 = strongest_window(nsew, record.dt, params.window_s)
    win = nsew[i0:i1] * cosine_taper(i1 - i0, int(round(params.taper_s / record.dt)))[:, None]
    own = compute_intensity_array(win / GAL, record.dt)
    if params.intensity is None:
        scale, target, desc = 1.0, None, None
    else:
        target, desc = parse_intensity(params.intensity)
        if not math.isfinite(own.intensity_raw):
            raise QuakeError("the selected window has no shaking to scale (all samples equal)",
                             record.source_files[0] if record.source_files else None)
        scale = 10.0 ** ((target - own.intensity_raw) / 2.0)
    win = win * scale
    acc_xyz = enu_to_room(win[:, 1], win[:, 0], win[:, 2], params.azimuth_deg)
    ground, amplification = None, 0.0
    if params.building is not None:
        ground = acc_xyz
        acc_xyz = floor_acceleration(params.building, params.storey, ground, record.dt)
        # the JMA filters are linear: the scaled ground's raw intensity is own + 2 log10(scale)
        ground_raw = own.intensity_raw + 2.0 * math.log10(scale)
        amplification = compute_intensity_array(acc_xyz / GAL, record.dt).intensity_raw - ground_raw
    return PreparedWindow(acc_xyz=acc_xyz, dt=record.dt, start_s=i0 * record.dt, scale_factor=scale,
                          window_intensity_raw=own.intensity_raw, target_intensity=target,
                          target_description=desc, record=record, params=params, ground_acc_xyz=ground,
                          floor_amplification=amplification)


def resample(acc: np.ndarray, rate_in: float, rate_out: float) -> np.ndarray:
    """Polyphase resampling along axis 0; scipy's FIR (Kaiser) is the anti-alias low-pass."""
    ratio = Fraction(rate_out / rate_in).limit_denominator(1000)
    if ratio == 1:
        return acc.copy()
    if abs(float(ratio) - rate_out / rate_in) > 1e-9 * rate_out / rate_in:
        raise UsageError(f"cannot resample {rate_in:g} Hz to {rate_out:g} Hz by a ratio of small integers")
    return signal.resample_poly(acc, ratio.numerator, ratio.denominator, axis=0)


def baseline_correct(acc: np.ndarray, dt: float, highpass_hz: float, order: int,
                     poly_degree: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 6: bounded, consistent acceleration, velocity and displacement (see module docstring)."""
    n = acc.shape[0]
    pad = int(math.ceil(3.0 / highpass_hz / dt))  # a few corner periods of zeros: no edge transient
    sos = signal.butter(order, highpass_hz, btype="highpass", fs=1.0 / dt, output="sos")
    padded = np.concatenate([np.zeros((pad, 3)), acc, np.zeros((pad, 3))])
    a = signal.sosfiltfilt(sos, padded, axis=0, padtype=None)[pad:pad + n]
    v = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (a[1:] + a[:-1]) * dt, axis=0)])
    d = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (v[1:] + v[:-1]) * dt, axis=0)])
    T = (n - 1) * dt
    tau = np.arange(n) * dt / T                                   # scaled time for conditioning
    powers = np.arange(2, poly_degree + 1)
    basis = tau[:, None] ** powers[None, :]                      # p(0) = p'(0) = 0 by construction
    # Equality constraints at the end: p(T) = d(T), p'(T) = v(T) (in scaled time p' carries 1/T).
    c_mat = np.vstack([np.ones_like(powers, dtype=float), powers / T])
    kkt = np.block([[2 * basis.T @ basis, c_mat.T], [c_mat, np.zeros((2, 2))]])
    a_out, v_out, d_out = a.copy(), v.copy(), d.copy()
    for k in range(3):
        rhs = np.concatenate([2 * basis.T @ d[:, k], [d[-1, k], v[-1, k]]])
        coef = np.linalg.solve(kkt, rhs)[:len(powers)]
        p = basis @ coef
        dp = (tau[:, None] ** (powers - 1)[None, :]) @ (coef * powers) / T
        ddp = (tau[:, None] ** np.maximum(powers - 2, 0)[None, :]) @ (coef * powers * (powers - 1)) / T ** 2
        d_out[:, k] -= p
        v_out[:, k] -= dp
        a_out[:, k] -= ddp
    return a_out, v_out, d_out


@dataclass
class Motion:
    """Room motion sampled at the simulation rate, room axes X/Y/Z (m, s)."""

    time_s: np.ndarray
    acceleration: np.ndarray   # (N, 3) m/s^2
    velocity: np.ndarray       # (N, 3) m/s
    displacement: np.ndarray   # (N, 3) m
    rate_hz: float
    info: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return len(self.time_s) / self.rate_hz


def make_motion(record: QuakeRecord, params: MotionParameters) -> Motion:
    """The whole chain of the module docstring; ``info`` carries its provenance and figures."""
    prep = prepare_window(record, params)
    rate = float(params.rate_hz)
    dt = 1.0 / rate

    def simulation_rate(acc_record_rate):
        acc = resample(acc_record_rate, record.rate, rate)
        return baseline_correct(acc, dt, params.baseline_highpass_hz, int(params.baseline_highpass_order),
                                int(params.baseline_poly_degree))

    acc, vel, disp = simulation_rate(prep.acc_xyz)
    ground_acc = acc if prep.ground_acc_xyz is None else simulation_rate(prep.ground_acc_xyz)[0]
    achieved = compute_intensity_array(ground_acc / GAL, dt)
    scale = prep.scale_factor
    if prep.target_intensity is not None and math.isfinite(achieved.intensity_raw):
        fix = 10.0 ** ((prep.target_intensity - achieved.intensity_raw) / 2.0)
        acc, vel, disp, ground_acc = acc * fix, vel * fix, disp * fix, ground_acc * fix
        scale *= fix
        achieved = compute_intensity_array(ground_acc / GAL, dt)
    floor = compute_intensity_array(acc / GAL, dt) if params.building is not None else achieved
    n = acc.shape[0]
    info = {
        "format": MOTION_FORMAT,
        "version": MOTION_VERSION,
        "record": record.describe(),
        "parameters": {k: v for k, v in asdict(params).items() if k != "building"},
        "building": params.building.describe() if params.building is not None else None,
        "storey": int(params.storey),
        "ground_intensity": achieved.intensity,
        "ground_class": achieved.jma_class,
        "floor_intensity": floor.intensity,
        "floor_intensity_raw": floor.intensity_raw,
        "floor_class": floor.jma_class,
        "axes": {"X": f"east rotated by azimuth {params.azimuth_deg:g} deg", "Y": "room +Y at the azimuth bearing",
                 "Z": "up"},
        "target_intensity": prep.target_intensity,
        "target_description": prep.target_description,
        "record_window_intensity_raw": prep.window_intensity_raw,
        "scale_factor": scale,
        "achieved_intensity": achieved.intensity,
        "achieved_intensity_raw": achieved.intensity_raw,
        "achieved_class": achieved.jma_class,
        "window_start_s": prep.start_s,
        "window_end_s": prep.start_s + prep.acc_xyz.shape[0] * record.dt,
        "window_start_time": (record.start_time.timestamp() + prep.start_s) if record.start_time else None,
        "duration_s": n * dt,
        "n_frames": n,
        "rate_hz": rate,
        "pga_m_s2": float(np.max(np.linalg.norm(acc, axis=1))),
        "pgv_m_s": float(np.max(np.linalg.norm(vel, axis=1))),
        "pgd_m": float(np.max(np.linalg.norm(disp, axis=1))),
        "end_displacement_m": float(np.linalg.norm(disp[-1])),
        "end_velocity_m_s": float(np.linalg.norm(vel[-1])),
    }
    if record.start_time is not None:
        import datetime as _dt
        info["window_start_time"] = (record.start_time + _dt.timedelta(seconds=prep.start_s)).isoformat()
    return Motion(time_s=np.arange(n) * dt, acceleration=acc, velocity=vel, displacement=disp,
                  rate_hz=rate, info=info)


def save_motion(motion: Motion, npz_path) -> tuple[Path, Path]:
    """Write ``motion.npz`` and its JSON sidecar ``motion.json`` (both atomically)."""
    npz_path = Path(npz_path)
    if npz_path.suffix != ".npz":
        raise UsageError(f"{npz_path}: the motion file must end in .npz")
    with atomic_path(npz_path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, time_s=motion.time_s, acceleration_m_s2=motion.acceleration,
                     velocity_m_s=motion.velocity, displacement_m=motion.displacement,
                     rate_hz=np.float64(motion.rate_hz),
                     info_json=np.array(json.dumps(motion.info, ensure_ascii=False)))
    sidecar = npz_path.with_suffix(".json")
    write_json_atomic(sidecar, motion.info)
    return npz_path, sidecar


def load_motion(npz_path) -> Motion:
    """Read a motion written by :func:`save_motion`, with clear errors."""
    npz_path = Path(npz_path)
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            keys = set(z.files)
            need = {"time_s", "acceleration_m_s2", "velocity_m_s", "displacement_m", "rate_hz", "info_json"}
            if not need <= keys:
                raise QuakeError(f"not a motion file: missing {', '.join(sorted(need - keys))}", npz_path)
            info = json.loads(str(z["info_json"]))
            m = Motion(time_s=z["time_s"], acceleration=z["acceleration_m_s2"], velocity=z["velocity_m_s"],
                       displacement=z["displacement_m"], rate_hz=float(z["rate_hz"]), info=info)
    except QuakeError:
        raise
    except FileNotFoundError:
        raise QuakeError("motion file not found", npz_path) from None
    except Exception as exc:  # zip/np errors: one clear line
        raise QuakeError(f"cannot read motion file ({exc.__class__.__name__}: {exc})", npz_path) from None
    if info.get("format") != MOTION_FORMAT:
        raise QuakeError(f"not a {MOTION_FORMAT} file", npz_path)
    if int(info.get("version", 0)) > MOTION_VERSION:
        raise QuakeError(f"motion version {info.get('version')} is newer than this program reads "
                         f"({MOTION_VERSION}); upgrade", npz_path)
    n = len(m.time_s)
    for name in ("acceleration", "velocity", "displacement"):
        arr = getattr(m, name)
        if arr.shape != (n, 3) or not np.all(np.isfinite(arr)):
            raise QuakeError(f"{name} must be a finite ({n}, 3) array, got {arr.shape}", npz_path)
    return m


__all__ = ["MotionParameters", "Motion", "make_motion", "save_motion", "load_motion", "prepare_window",
           "parse_intensity", "enu_to_room", "strongest_window", "baseline_correct", "resample",
           "round_jma", "intensity_class"]
