"""Per-frame labels from a drive's GPS track: cleaning, smoothing, pose and 7 x 1 s future.

Pipeline (issue 5, items 1, 2, 5), all in the track's :class:`~ml.geo.LocalFrame`:

1. :func:`clean_fixes` drops invalid, duplicate, out-of-order, low-accuracy and
   impossible-jump fixes (each counted by reason) and splits the rest into segments at gaps
   longer than ``CleanConfig.max_gap_s``. Nothing is ever interpolated across a gap.
2. Each segment is smoothed (:func:`rts_smooth` or :func:`poly_smooth`) into a
   :class:`SmoothTrack`: position, velocity and acceleration at any time inside the segment.
3. :func:`annotate_track` samples the smooth tracks at the caller's frame times (GPS
   clock) and derives the labels; frames outside every segment get NaN and a False mask.

The single definition of per-second speed and steering (DESIGN.md, domain notes) lives in
:mod:`ml.trajectory`; the labels here use it, as do baselines and metrics.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from ml.geo import LocalFrame, bearing_deg_to_heading_rad, world_to_ego, wrap_angle_rad
from ml.track import Track
from ml.poly import fit_poly, local_poly_fit
from ml.trajectory import TRAJ_STEP_S, TRAJ_STEPS, traj_to_speed_steering

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

Smoother = Literal["rts", "poly"]
SMOOTHERS: tuple[Smoother, ...] = ("rts", "poly")
DROP_REASONS = (
    "invalid",
    "duplicate",
    "out_of_order",
    "low_accuracy",
    "speed_jump",
    "accel_jump",
    "short_segment",
)


# --------------------------------------------------------------------------- configs


def _require(ok: bool, what: str) -> None:
    if not ok:
        raise ValueError(what)


@dataclass(frozen=True)
class CleanConfig:
    """Which fixes to drop and where to cut the track."""

    max_accuracy_m: float = 50.0  # worse reported accuracy: the fix is noise
    max_speed_mps: float = 70.0  # 250 km/h
    max_accel_mps2: float = 12.0  # > 1.2 g: no car does that
    # A fix may wander this much (plus jump_sigmas x its sigma) without implying motion.
    jump_tolerance_m: float = 3.0
    jump_sigmas: float = 2.0
    max_gap_s: float = 5.0  # longer: a tunnel or dropout, never bridged
    min_segment_s: float = 8.0  # shorter pieces cannot carry a 7 s future
    min_segment_fixes: int = 4

    def __post_init__(self) -> None:
        _require(self.max_accuracy_m > 0 and self.max_speed_mps > 0, "CleanConfig bounds > 0")
        _require(self.max_accel_mps2 > 0 and self.max_gap_s > 0, "CleanConfig bounds > 0")
        _require(self.jump_tolerance_m >= 0 and self.jump_sigmas >= 0, "jump tolerances >= 0")
        _require(self.min_segment_s >= 0 and self.min_segment_fixes >= 2, "min segment sizes")


@dataclass(frozen=True)
class NoiseConfig:
    """How much to trust each GPS field; shared by both smoothers."""

    default_accuracy_m: float = 5.0  # when a fix reports none
    # Android's accuracy is the 68 % radius of a 2-D Gaussian, ~1.5 x the per-axis sigma.
    accuracy_to_sigma: float = 1.0 / 1.5
    min_sigma_m: float = 0.5
    use_doppler: bool = True  # speed/bearing are Doppler-derived: far better than positions
    speed_sigma_mps: float = 0.5
    bearing_sigma_deg: float = 5.0
    # Below this speed a reported bearing is noise; the fix then says "about stopped".
    min_doppler_speed_mps: float = 2.0

    def __post_init__(self) -> None:
        _require(self.default_accuracy_m > 0 and self.accuracy_to_sigma > 0, "noise > 0")
        _require(self.min_sigma_m > 0 and self.speed_sigma_mps > 0, "noise > 0")
        _require(self.bearing_sigma_deg > 0 and self.min_doppler_speed_mps >= 0, "noise > 0")


@dataclass(frozen=True)
class RtsConfig:
    """Rauch-Tung-Striebel smoother, constant-acceleration (white jerk) motion model.

    GNSS position error is not white: it wanders with a correlation time of tens of seconds
    (multipath, ionosphere, the receiver's own filter). It is modelled as a first-order
    Gauss-Markov bias state per axis carrying bias_fraction of each fix's variance; the rest
    is white. bias_fraction 0 turns the bias states off.
    """

    jerk_psd: float = 0.5  # m^2/s^5, white-jerk spectral density
    bias_fraction: float = 0.9
    bias_tau_s: float = 30.0
    gate_chi2: float = 16.0  # reject a fix whose innovation is this unlikely (2 dof)
    max_reject_s: float = 10.0  # then accept again: the filter, not the GPS, is lost

    def __post_init__(self) -> None:
        _require(self.jerk_psd > 0 and self.bias_tau_s > 0, "RtsConfig jerk_psd, bias_tau_s > 0")
        _require(0 <= self.bias_fraction < 1, "RtsConfig bias_fraction in [0, 1)")
        _require(self.gate_chi2 > 0 and self.max_reject_s >= 0, "RtsConfig gate > 0")


@dataclass(frozen=True)
class PolySmoothConfig:
    """The paper's local polynomial fits of x(t), y(t), one per grid time."""

    half_window_s: float = 5.0
    degree: int = 3
    # Sparse fixes (0.5 Hz phones) widen the window to hold this many fixes.
    min_window_fixes: int = 8
    grid_hz: float = 10.0
    robust_sigmas: float = 3.0  # one refit without fixes this far off the first fit

    def __post_init__(self) -> None:
        _require(self.half_window_s > 0 and self.degree >= 1, "PolySmoothConfig window/degree")
        _require(self.grid_hz > 0 and self.robust_sigmas > 0, "PolySmoothConfig grid/robust")
        _require(self.min_window_fixes > self.degree, "min_window_fixes > degree")


@dataclass(frozen=True)
class AnnotateConfig:
    """Everything that decides a drive's labels; saved with them."""

    smoother: Smoother = "rts"  # the better of the two, measured: bench/annotate_gps.py
    clean: CleanConfig = field(default_factory=CleanConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    rts: RtsConfig = field(default_factory=RtsConfig)
    poly: PolySmoothConfig = field(default_factory=PolySmoothConfig)
    future_fit_hz: float = 10.0  # smoothed samples per second fed to the future cubic
    future_degree: int = 3  # paper: 3rd-order x(t), y(t)
    # Below this speed velocity direction is noise: heading is interpolated between moving instants.
    min_heading_speed_mps: float = 2.0

    def __post_init__(self) -> None:
        _require(self.smoother in SMOOTHERS, f"unknown smoother {self.smoother!r}")
        _require(self.future_fit_hz > 0 and 1 <= self.future_degree <= 5, "future fit")
        _require(self.min_heading_speed_mps > 0, "min_heading_speed_mps > 0")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# --------------------------------------------------------------------------- fixes + cleaning


@dataclass(frozen=True, eq=False)
class Fixes:
    """GPS fixes in the local frame; all (N,), t_s increasing. NaN where a field is absent."""

    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    sigma_m: FloatArray  # per-axis 1-sigma position noise
    speed_mps: FloatArray
    heading_rad: FloatArray  # from the Doppler bearing

    def take(self, index: npt.ArrayLike) -> Fixes:
        i = np.asarray(index)
        return Fixes(*(np.asarray(getattr(self, f)[i]) for f in _FIX_FIELDS))

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


_FIX_FIELDS = ("t_s", "x_m", "y_m", "sigma_m", "speed_mps", "heading_rad")


def fixes_from_track(track: Track, frame: LocalFrame, noise: NoiseConfig) -> Fixes:
    """Project a track into the frame; bearings become headings here, once."""
    lat, lon = np.asarray(track.lat_deg), np.asarray(track.lon_deg)
    finite = np.isfinite(lat) & np.isfinite(lon)
    x, y = frame.to_local(np.where(finite, lat, frame.origin_lat_deg), np.where(finite, lon, 0.0))
    acc = np.where(np.isfinite(track.accuracy_m), track.accuracy_m, noise.default_accuracy_m)
    sigma = np.maximum(acc * noise.accuracy_to_sigma, noise.min_sigma_m)
    return Fixes(
        t_s=np.asarray(track.t_s, dtype=np.float64),
        x_m=np.where(finite, x, np.nan),
        y_m=np.where(finite, y, np.nan),
        sigma_m=sigma,
        speed_mps=np.asarray(track.speed_mps, dtype=np.float64),
        heading_rad=bearing_deg_to_heading_rad(track.bearing_deg),
    )


@dataclass(frozen=True, eq=False)
class CleanResult:
    """segment_id (N,) over the input fixes: -1 dropped, else the segment index (0, 1, ...)."""

    segment_id: IntArray
    drop_reason: list[str | None]  # per input fix
    n_segments: int

    def dropped(self) -> dict[str, int]:
        counts = dict.fromkeys(DROP_REASONS, 0)
        for reason in self.drop_reason:
            if reason is not None:
                counts[reason] += 1
        return counts


def clean_fixes(
    t_s: npt.ArrayLike,
    lat_deg: npt.ArrayLike,
    lon_deg: npt.ArrayLike,
    x_m: npt.ArrayLike,
    y_m: npt.ArrayLike,
    accuracy_m: npt.ArrayLike,
    sigma_m: npt.ArrayLike,
    config: CleanConfig,
) -> CleanResult:
    """Decide per fix: drop (with a reason) or keep in a segment. Inputs (N,) in file order.

    Order of the tests matters: a fix already dropped is not tested again, so each fix has
    exactly one reason, and the jump tests only compare fixes that survived the cheap ones.
    """
    t = np.asarray(t_s, dtype=np.float64)
    n = t.shape[0]
    reason: list[str | None] = [None] * n

    def drop(mask: BoolArray, why: str) -> None:
        for i in np.flatnonzero(mask):
            if reason[i] is None:
                reason[i] = why

    lat, lon = np.asarray(lat_deg, dtype=np.float64), np.asarray(lon_deg, dtype=np.float64)
    acc = np.asarray(accuracy_m, dtype=np.float64)
    drop(_invalid(t, lat, lon, acc), "invalid")
    _drop_order(t, reason)
    drop(acc > config.max_accuracy_m, "low_accuracy")
    x, y = np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64)
    tol = config.jump_tolerance_m + config.jump_sigmas * np.asarray(sigma_m, dtype=np.float64)
    _drop_jumps(t, x, y, tol, config, reason)
    segment_id = _segments(t, x, y, tol, config, reason)
    return CleanResult(segment_id, reason, int(segment_id.max(initial=-1)) + 1)


def _invalid(t: FloatArray, lat: FloatArray, lon: FloatArray, acc: FloatArray) -> BoolArray:
    bad = ~(np.isfinite(t) & np.isfinite(lat) & np.isfinite(lon))
    bad |= ~((np.abs(lat) <= 90.0) & (np.abs(lon) <= 180.0))
    # (0, 0) is what a phone writes before its first fix ("null island").
    bad |= (lat == 0.0) & (lon == 0.0)
    bad |= acc <= 0.0  # NaN (not reported) is fine; zero or negative is a broken logger
    return np.asarray(bad, dtype=bool)


def _drop_order(t: FloatArray, reason: list[str | None]) -> None:
    """Keep the first fix of each time; a fix earlier than one already kept is out of order."""
    last = -math.inf
    for i in range(t.shape[0]):
        if reason[i] is not None:
            continue
        if t[i] == last:
            reason[i] = "duplicate"
        elif t[i] < last:
            reason[i] = "out_of_order"
        else:
            last = float(t[i])


def _drop_jumps(
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    tol: FloatArray,
    config: CleanConfig,
    reason: list[str | None],
) -> None:
    """Remove isolated spikes: fixes whose neighbours agree with each other but not with them.

    A speed spike is far from both neighbours; an acceleration spike lies off the straight
    line between them by more than a car could curve in the time. Only the worst of adjacent
    suspects goes per round, because one spike also makes its neighbours look odd.
    """
    for _ in range(t.shape[0]):
        kept = np.flatnonzero([r is None for r in reason])
        score, why = _spike_scores(t[kept], x[kept], y[kept], tol[kept], config)
        if not np.any(score > 1.0):
            return
        padded = np.concatenate(([0.0], score, [0.0]))
        worst = (score > 1.0) & (score >= padded[:-2]) & (score >= padded[2:])
        for j in np.flatnonzero(worst):
            reason[int(kept[j])] = str(why[j])


def _spike_scores(
    t: FloatArray, x: FloatArray, y: FloatArray, tol: FloatArray, config: CleanConfig
) -> tuple[FloatArray, npt.NDArray[np.str_]]:
    """Per fix: how far over the limit (score > 1 means impossible) and which limit."""
    n = t.shape[0]
    score = np.zeros(n)
    why = np.full(n, "speed_jump", dtype="<U10")
    if n < 3:
        return score, why
    dt = np.diff(t)
    step = np.hypot(np.diff(x), np.diff(y))
    pair_tol = tol[:-1] + tol[1:]
    # Edges across a long gap say nothing about speed.
    v_edge = np.where(dt <= config.max_gap_s, np.maximum(step - pair_tol, 0) / dt, 0.0)
    over = v_edge / config.max_speed_mps
    # Interior: both edges impossible, the bypass possible.
    t0, t1, t2 = t[:-2], t[1:-1], t[2:]
    bypass = np.hypot(x[2:] - x[:-2], y[2:] - y[:-2])
    v_bypass = np.maximum(bypass - tol[:-2] - tol[2:], 0) / (t2 - t0)
    speed_score = np.where(v_bypass <= config.max_speed_mps, np.minimum(over[:-1], over[1:]), 0.0)
    # Deviation from linear interpolation; constant acceleration a gives a * dt1 * dt2 / 2.
    frac = (t1 - t0) / (t2 - t0)
    ex = x[1:-1] - (x[:-2] + frac * (x[2:] - x[:-2]))
    ey = y[1:-1] - (y[:-2] + frac * (y[2:] - y[:-2]))
    dev = np.maximum(np.hypot(ex, ey) - tol[1:-1], 0.0)
    accel = 2.0 * dev / ((t1 - t0) * (t2 - t1))
    short = (t2 - t0) <= config.max_gap_s
    accel_score = np.where(short, accel / config.max_accel_mps2, 0.0)
    score[1:-1] = np.maximum(speed_score, accel_score)
    # A fix too far to reach is a speed jump even though it also breaks the accel limit.
    why[1:-1] = np.where(speed_score > 1.0, "speed_jump", "accel_jump")
    # Ends: impossible first/last edge while the next one inward is fine.
    score[0] = over[0] if over[1] <= 1.0 else 0.0
    score[-1] = over[-1] if over[-2] <= 1.0 else 0.0
    return score, why


def _segments(
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    tol: FloatArray,
    config: CleanConfig,
    reason: list[str | None],
) -> IntArray:
    """Cut kept fixes at long gaps and at remaining impossible steps; drop short pieces."""
    kept = np.flatnonzero([r is None for r in reason])
    segment_id = np.full(t.shape[0], -1, dtype=np.int64)
    if kept.size == 0:
        return segment_id
    tk, xk, yk = t[kept], x[kept], y[kept]
    dt = np.diff(tk)
    step = np.hypot(np.diff(xk), np.diff(yk)) - tol[kept][:-1] - tol[kept][1:]
    # A step that is still impossible after spike removal is a jump to somewhere else
    # (e.g. a block of multipath fixes); which side is right is unknown, so cut.
    cut = (dt > config.max_gap_s) | (np.maximum(step, 0) / dt > config.max_speed_mps)
    piece = np.concatenate(([0], np.cumsum(cut)))
    next_id = 0
    for p in range(int(piece[-1]) + 1):
        members = kept[piece == p]
        long_enough = t[members[-1]] - t[members[0]] >= config.min_segment_s
        if long_enough and members.size >= config.min_segment_fixes:
            segment_id[members] = next_id
            next_id += 1
        else:
            for i in members:
                reason[int(i)] = "short_segment"
    return segment_id


# --------------------------------------------------------------------------- smooth tracks

# Quintic Hermite basis on s in [0, 1] (rows: p0, h v0, h^2 a0, p1, h v1, h^2 a1; columns:
# coefficients of s^0..s^5). It matches position, velocity and acceleration at both knots.
_HERMITE5 = np.array(
    [
        [1, 0, 0, -10, 15, -6],
        [0, 1, 0, -6, 8, -3],
        [0, 0, 0.5, -1.5, 1.5, -0.5],
        [0, 0, 0, 10, -15, 6],
        [0, 0, 0, -4, 7, -3],
        [0, 0, 0, 0.5, -1, 0.5],
    ],
    dtype=np.float64,
)


@dataclass(frozen=True, eq=False)
class Kinematics:
    """Local-frame kinematics at query times: pos_m, vel_mps, acc_mps2 (Q, 2); NaN outside."""

    pos_m: FloatArray
    vel_mps: FloatArray
    acc_mps2: FloatArray


@dataclass(frozen=True, eq=False)
class SmoothTrack:
    """One segment's smoothed kinematics at knots t_s (G,), with pos/vel/acc (G, 2).

    Between knots the state is the quintic Hermite interpolant of position, velocity and
    acceleration. For the RTS smoother with knots at the fixes this is exact, not an
    approximation: under a white-jerk prior the posterior mean between two knots is the
    minimum-jerk-energy curve through their smoothed states, which is that quintic.
    """

    t_s: FloatArray
    pos_m: FloatArray
    vel_mps: FloatArray
    acc_mps2: FloatArray
    n_rejected: int = 0  # fixes the smoother's innovation gate refused

    _coef: tuple[FloatArray, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        g = self.t_s.shape[0]
        if g < 2 or np.any(np.diff(self.t_s) <= 0):
            raise ValueError("SmoothTrack needs >= 2 knots with increasing t_s")
        for name in ("pos_m", "vel_mps", "acc_mps2"):
            if getattr(self, name).shape != (g, 2):
                raise ValueError(f"SmoothTrack.{name} must be ({g}, 2)")
        # Per-interval polynomials in s = (t - t_k) / h_k of position and of its first two
        # time derivatives, built once so evaluation is a gather plus Horner's rule.
        h = np.diff(self.t_s)[:, None]
        ends = np.stack(
            (
                self.pos_m[:-1],
                h * self.vel_mps[:-1],
                h**2 * self.acc_mps2[:-1],
                self.pos_m[1:],
                h * self.vel_mps[1:],
                h**2 * self.acc_mps2[1:],
            ),
            axis=1,
        )  # (G-1, 6 basis functions, 2)
        c0 = np.einsum("gbd,bc->gcd", ends, _HERMITE5)
        c1 = np.polynomial.polynomial.polyder(c0, axis=1) / h[:, :, None]
        c2 = np.polynomial.polynomial.polyder(c1, axis=1) / h[:, :, None]
        object.__setattr__(self, "_coef", (c0, c1, c2))

    @property
    def t_start_s(self) -> float:
        return float(self.t_s[0])

    @property
    def t_end_s(self) -> float:
        return float(self.t_s[-1])

    def at(self, t_s: npt.ArrayLike) -> Kinematics:
        """Kinematics at any times (Q,); NaN outside [t_start_s, t_end_s]."""
        return Kinematics(*(self._eval(t_s, m) for m in range(3)))

    def position_at(self, t_s: npt.ArrayLike) -> FloatArray:
        """(Q, 2) positions only (the future fit needs no more); NaN outside."""
        return self._eval(t_s, 0)

    def _eval(self, t_s: npt.ArrayLike, m: int) -> FloatArray:
        tq = np.asarray(t_s, dtype=np.float64).ravel()
        k = np.clip(np.searchsorted(self.t_s, tq, side="right") - 1, 0, self.t_s.size - 2)
        h = self.t_s[k + 1] - self.t_s[k]
        s = np.clip((tq - self.t_s[k]) / h, 0.0, 1.0)[:, None]
        coef = self._coef[m][k]  # (Q, powers, 2)
        out = coef[:, -1]
        for c in range(coef.shape[1] - 2, -1, -1):
            out = out * s + coef[:, c]
        out[~((tq >= self.t_s[0]) & (tq <= self.t_s[-1]))] = np.nan
        return np.asarray(out, dtype=np.float64)


def _doppler_velocity(fixes: Fixes, noise: NoiseConfig) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Doppler velocity (N, 2), its 2x2 covariance (N, 2, 2) and where it exists (N,).

    Moving with a bearing: v = s (cos h, sin h), covariance from the speed and bearing
    sigmas. Reported speed below min_doppler_speed_mps: the car is about stopped, v ~ 0
    with sigma covering the reported speed. Speed without bearing is not used.
    """
    n = len(fixes)
    vel = np.zeros((n, 2))
    cov = np.tile(np.eye(2), (n, 1, 1))
    if not noise.use_doppler:
        return vel, cov, np.zeros(n, dtype=bool)
    s = fixes.speed_mps
    h = fixes.heading_rad
    slow = np.isfinite(s) & (s < noise.min_doppler_speed_mps)
    moving = np.isfinite(s) & ~slow & np.isfinite(h)
    c, sn = np.cos(np.where(moving, h, 0.0)), np.sin(np.where(moving, h, 0.0))
    s0 = np.where(np.isfinite(s), s, 0.0)
    vel[moving] = np.stack((s0 * c, s0 * sn), axis=1)[moving]
    sig_h = math.radians(noise.bearing_sigma_deg)
    along = np.stack((c, sn), axis=1)
    across = np.stack((-sn, c), axis=1)
    cov_moving = (
        noise.speed_sigma_mps**2 * along[:, :, None] * along[:, None, :]
        + ((s0 * sig_h) ** 2)[:, None, None] * across[:, :, None] * across[:, None, :]
    )
    cov[moving] = cov_moving[moving]
    slow_var = noise.speed_sigma_mps**2 + np.where(slow, s0, 0.0) ** 2
    cov[slow] = slow_var[slow][:, None, None] * np.eye(2)
    return vel, cov, moving | slow


# --------------------------------------------------------------------------- RTS smoother


def _ca_transition(dt: float, jerk_psd: float) -> tuple[FloatArray, FloatArray]:
    """Per-axis constant-acceleration F (3x3) and white-jerk Q (3x3) for a step dt."""
    f = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    q = jerk_psd * np.array(
        [
            [dt**5 / 20, dt**4 / 8, dt**3 / 6],
            [dt**4 / 8, dt**3 / 3, dt**2 / 2],
            [dt**3 / 6, dt**2 / 2, dt],
        ]
    )
    return f, q


@dataclass(frozen=True)
class _Model:
    """State [x, vx, ax, y, vy, ay (, bx, by)]; bias states when bias_var_m2 > 0."""

    n: int
    bias_var_m2: float
    config: RtsConfig

    def transition(self, dt: float) -> tuple[FloatArray, FloatArray]:
        f3, q3 = _ca_transition(dt, self.config.jerk_psd)
        f = np.eye(self.n)
        q = np.zeros((self.n, self.n))
        f[:6, :6] = np.kron(np.eye(2), f3)
        q[:6, :6] = np.kron(np.eye(2), q3)
        if self.n == 8:
            phi = math.exp(-dt / self.config.bias_tau_s)
            f[6:, 6:] = phi * np.eye(2)
            q[6:, 6:] = self.bias_var_m2 * (1 - phi * phi) * np.eye(2)
        return f, q

    def h_pos(self) -> FloatArray:
        h = np.zeros((2, self.n))
        h[0, 0] = h[1, 3] = 1.0
        if self.n == 8:
            h[0, 6] = h[1, 7] = 1.0
        return h

    def h_vel(self) -> FloatArray:
        h = np.zeros((2, self.n))
        h[0, 1] = h[1, 4] = 1.0
        return h


def _update(
    x: FloatArray, p: FloatArray, z: FloatArray, h: FloatArray, r: FloatArray, gate: float
) -> tuple[FloatArray, FloatArray, bool]:
    """Kalman update (Joseph form, stays symmetric positive); refused if NIS > gate."""
    innov = z - h @ x
    s = h @ p @ h.T + r
    if gate > 0 and float(innov @ np.linalg.solve(s, innov)) > gate:
        return x, p, False
    k = np.linalg.solve(s, h @ p).T
    i_kh = np.eye(x.shape[0]) - k @ h
    return x + k @ innov, i_kh @ p @ i_kh.T + k @ r @ k.T, True


def rts_smooth(fixes: Fixes, config: RtsConfig, noise: NoiseConfig) -> SmoothTrack:
    """Forward Kalman filter + RTS backward pass over one segment; knots at the fixes."""
    n_fix = len(fixes)
    sigma2 = fixes.sigma_m**2
    bias_var = config.bias_fraction * float(np.median(sigma2))
    model = _Model(8 if config.bias_fraction > 0 else 6, bias_var, config)
    # The white part of each fix: its variance beyond the shared bias, never below its
    # own white share (a fix better than the median still has some white noise).
    white_var = np.maximum(sigma2 - bias_var, (1 - config.bias_fraction) * sigma2)
    vel, vel_cov, has_vel = _doppler_velocity(fixes, noise)
    x, p = _initial_state(fixes, model, vel, has_vel)
    h_pos, h_vel = model.h_pos(), model.h_vel()
    xs_f, ps_f, xs_p, ps_p, fs = [], [], [], [], []
    rejected, last_accept = 0, float(fixes.t_s[0])
    # Most steps share a few dt values (1 Hz, 10 Hz): build each F, Q once.
    transitions: dict[float, tuple[FloatArray, FloatArray]] = {}
    for k in range(n_fix):
        if k > 0:
            dt = float(fixes.t_s[k] - fixes.t_s[k - 1])
            if dt not in transitions:
                transitions[dt] = model.transition(dt)
            f, q = transitions[dt]
            x, p = f @ x, f @ p @ f.T + q
            fs.append(f)
        xs_p.append(x)
        ps_p.append(p)
        z = np.array([fixes.x_m[k], fixes.y_m[k]])
        lost = float(fixes.t_s[k]) - last_accept > config.max_reject_s
        gate = 0.0 if (k == 0 or lost) else config.gate_chi2
        x, p, ok = _update(x, p, z, h_pos, white_var[k] * np.eye(2), gate)
        if ok:
            last_accept = float(fixes.t_s[k])
        else:
            rejected += 1
        if has_vel[k]:
            # Not gated: measured, gating Doppler costs more (comma2k19 phone: 3.2 -> 3.6 m)
            # than the rare Doppler outlier does.
            x, p, _ = _update(x, p, vel[k], h_vel, vel_cov[k], 0.0)
        xs_f.append(x)
        ps_f.append(p)
    xs = _rts_backward(xs_f, ps_f, xs_p, ps_p, fs)
    return SmoothTrack(
        t_s=np.array(fixes.t_s, dtype=np.float64),
        pos_m=xs[:, [0, 3]],
        vel_mps=xs[:, [1, 4]],
        acc_mps2=xs[:, [2, 5]],
        n_rejected=rejected,
    )


def _initial_state(
    fixes: Fixes, model: _Model, vel: FloatArray, has_vel: BoolArray
) -> tuple[FloatArray, FloatArray]:
    x = np.zeros(model.n)
    x[0], x[3] = fixes.x_m[0], fixes.y_m[0]
    if has_vel[0]:
        x[1], x[4] = vel[0]
    # Wide priors: the first fixes decide; a car is within 30 m/s, 5 m/s^2 of anything.
    diag = [1e4, 30.0**2, 5.0**2, 1e4, 30.0**2, 5.0**2] + [model.bias_var_m2] * (model.n - 6)
    return x, np.diag(diag)


def _rts_backward(
    xs_f: list[FloatArray],
    ps_f: list[FloatArray],
    xs_p: list[FloatArray],
    ps_p: list[FloatArray],
    fs: list[FloatArray],
) -> FloatArray:
    """RTS: x_s[k] = x_f[k] + C (x_s[k+1] - x_p[k+1]), C = P_f[k] F^T P_p[k+1]^-1."""
    n = len(xs_f)
    out = np.empty((n, xs_f[0].shape[0]))
    out[-1] = xs_f[-1]
    p_s = ps_f[-1]
    for k in range(n - 2, -1, -1):
        f = fs[k]
        gain = np.linalg.solve(ps_p[k + 1], f @ ps_f[k]).T
        out[k] = xs_f[k] + gain @ (out[k + 1] - xs_p[k + 1])
        p_s = ps_f[k] + gain @ (p_s - ps_p[k + 1]) @ gain.T
    return out


# --------------------------------------------------------------------------- poly smoother


def poly_smooth(fixes: Fixes, config: PolySmoothConfig, noise: NoiseConfig) -> SmoothTrack:
    """The paper's local cubic x(t), y(t) fits (plus Doppler velocity rows) on a grid.

    Fixes far off a first fit (robust_sigmas x their sigma) are left out of a second one,
    the polynomial counterpart of the RTS innovation gate.
    """
    t0, t1 = float(fixes.t_s[0]), float(fixes.t_s[-1])
    grid = np.unique(np.concatenate((np.arange(t0, t1, 1.0 / config.grid_hz), [t1])))
    pos = np.stack((fixes.x_m, fixes.y_m), axis=1)
    weight = 1.0 / fixes.sigma_m**2
    vel, vel_cov, has_vel = _doppler_velocity(fixes, noise)
    # Isotropic weight per velocity row: the 2x2 covariance's mean variance.
    vel_weight = np.where(has_vel, 2.0 / np.trace(vel_cov, axis1=1, axis2=2), 0.0)

    median_dt = float(np.median(np.diff(fixes.t_s))) if len(fixes) > 1 else 1.0
    half_window_s = max(config.half_window_s, 0.5 * config.min_window_fixes * median_dt)

    def fit(t_query: FloatArray, w: FloatArray) -> FloatArray:
        res = local_poly_fit(
            fixes.t_s,
            pos,
            t_query,
            half_window_s=half_window_s,
            degree=config.degree,
            weights=w,
            rate_t_s=fixes.t_s,
            rates=vel,
            rate_weights=vel_weight,
            n_derivatives=2,
        )
        return res.derivs

    at_fixes = fit(fixes.t_s, weight)[:, 0]
    resid = np.hypot(*(pos - at_fixes).T)
    outlier = ~(resid <= config.robust_sigmas * fixes.sigma_m * math.sqrt(2.0))
    derivs = fit(grid, np.where(outlier, 0.0, weight))
    derivs = _fill_unfit(derivs)
    return SmoothTrack(
        t_s=grid,
        pos_m=derivs[:, 0],
        vel_mps=derivs[:, 1],
        acc_mps2=derivs[:, 2],
        n_rejected=int(outlier.sum()),
    )


def _fill_unfit(derivs: FloatArray) -> FloatArray:
    """Grid points whose window was too thin take their nearest fitted neighbour's state."""
    ok = np.all(np.isfinite(derivs), axis=(1, 2))
    if ok.all() or not ok.any():
        return derivs
    idx = np.arange(derivs.shape[0])
    good = idx[ok]
    nearest = good[np.clip(np.searchsorted(good, idx), 0, good.size - 1)]
    before = good[np.clip(np.searchsorted(good, idx) - 1, 0, good.size - 1)]
    pick = np.where(np.abs(before - idx) < np.abs(nearest - idx), before, nearest)
    return derivs[pick]


def smooth_fixes(fixes: Fixes, config: AnnotateConfig) -> SmoothTrack:
    """One segment with the configured smoother."""
    if config.smoother == "rts":
        return rts_smooth(fixes, config.rts, config.noise)
    return poly_smooth(fixes, config.poly, config.noise)


# --------------------------------------------------------------------------- labels


@dataclass(frozen=True, eq=False)
class SmoothedDrive:
    """A cleaned, smoothed drive: its frame, segments and what cleaning did."""

    frame: LocalFrame
    segments: list[SmoothTrack]
    fixes: Fixes  # all input fixes, in the frame
    clean: CleanResult


def smooth_track(
    track: Track, config: AnnotateConfig, frame: LocalFrame | None = None
) -> SmoothedDrive:
    """Clean a track and smooth each of its segments (frame default: the track's centroid)."""
    frame = frame or LocalFrame.for_track(track)
    fixes = fixes_from_track(track, frame, config.noise)
    clean = clean_fixes(
        track.t_s,
        track.lat_deg,
        track.lon_deg,
        fixes.x_m,
        fixes.y_m,
        track.accuracy_m,
        fixes.sigma_m,
        config.clean,
    )
    segments = [
        smooth_fixes(fixes.take(np.flatnonzero(clean.segment_id == s)), config)
        for s in range(clean.n_segments)
    ]
    return SmoothedDrive(frame, segments, fixes, clean)


def heading_speed(
    vel_mps: FloatArray, acc_mps2: FloatArray, min_speed_mps: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(Q, 2) velocity/acceleration -> heading_rad, speed_mps, accel_mps2 (along track), yaw_rate.

    Heading is NaN below min_speed_mps (the caller holds it); yaw rate divides by at least
    min_speed_mps^2, because a car that barely moves barely turns.
    """
    vx, vy = vel_mps[:, 0], vel_mps[:, 1]
    ax, ay = acc_mps2[:, 0], acc_mps2[:, 1]
    speed = np.hypot(vx, vy)
    heading = np.where(speed >= min_speed_mps, np.arctan2(vy, vx), np.nan)
    along = (vx * ax + vy * ay) / np.maximum(speed, 1e-9)
    accel = np.where(speed > 1e-6, along, np.hypot(ax, ay))
    yaw_rate = (vx * ay - vy * ax) / np.maximum(speed, min_speed_mps) ** 2
    return heading, speed, accel, yaw_rate


def _hold_heading(
    t_s: FloatArray, heading_rad: FloatArray, seg: SmoothTrack, min_speed: float
) -> FloatArray:
    """Headings of slow instants, interpolated between the segment's moving knots.

    A stopped car keeps the heading it had; interpolating (on the unwrapped angle) between
    the last moving knot before and the first after also covers a slow turn.
    """
    missing = ~np.isfinite(heading_rad) & np.isfinite(t_s)
    if not missing.any():
        return heading_rad
    speed = np.hypot(seg.vel_mps[:, 0], seg.vel_mps[:, 1])
    moving = np.flatnonzero(speed >= min_speed)
    if moving.size == 0:
        return heading_rad  # never moved: no heading to give
    knot_heading = np.unwrap(np.arctan2(seg.vel_mps[moving, 1], seg.vel_mps[moving, 0]))
    out = heading_rad.copy()
    out[missing] = wrap_angle_rad(np.interp(t_s[missing], seg.t_s[moving], knot_heading))
    return out


def future_trajectory(
    seg: SmoothTrack,
    t_s: FloatArray,
    pose_xy_m: FloatArray,
    heading_rad: FloatArray,
    config: AnnotateConfig,
) -> FloatArray:
    """(Q, 7, 2) ego-frame points at t+1..t+7 s from the paper's future cubic fit.

    The smoothed track is sampled over [t, t+7] and x(tau) - x(t), y(tau) - y(t) are fitted
    with T rows (tau^3, tau^2, tau) -- no constant, as in the paper -- so the fit passes
    through p_0 = origin. All frames share T, so one least-squares call fits them all.
    """
    horizon = TRAJ_STEPS * TRAJ_STEP_S
    tau = np.linspace(0.0, horizon, round(horizon * config.future_fit_hz) + 1)
    samples = seg.position_at((t_s[:, None] + tau[None, :]).ravel()).reshape(t_s.size, tau.size, 2)
    rel = samples - pose_xy_m[:, None, :]
    # One (tau, 2Q) right-hand side: columns are (frame, axis) pairs.
    poly = fit_poly(
        tau,
        rel.transpose(1, 0, 2).reshape(tau.size, -1),
        config.future_degree,
        through_origin=True,
        t0_s=0.0,
        scale_s=horizon,
    )
    steps = TRAJ_STEP_S * np.arange(1, TRAJ_STEPS + 1)
    fut = poly(steps).reshape(TRAJ_STEPS, t_s.size, 2).transpose(1, 0, 2)
    fwd, left = world_to_ego(fut[..., 0], fut[..., 1], 0.0, 0.0, heading_rad[:, None])
    return np.stack((fwd, left), axis=-1)


_FUTURE_CHUNK = 2048


def _empty_labels(n: int) -> dict[str, np.ndarray]:
    nan = np.full(n, np.nan)
    names = ("x_m", "y_m", "lat_deg", "lon_deg", "heading_rad", "speed_mps")
    labels: dict[str, np.ndarray] = {name: nan.copy() for name in names}
    labels["accel_mps2"] = nan.copy()
    labels["yaw_rate_radps"] = nan.copy()
    labels["segment"] = np.full(n, -1, dtype=np.int64)
    labels["state_valid"] = np.zeros(n, dtype=bool)
    labels["future_valid"] = np.zeros(n, dtype=bool)
    labels["future_xy_m"] = np.full((n, TRAJ_STEPS, 2), np.nan)
    labels["future_speed_mps"] = np.full((n, TRAJ_STEPS), np.nan)
    labels["future_steering_rad"] = np.full((n, TRAJ_STEPS), np.nan)
    return labels


def label_frames(
    drive: SmoothedDrive, frame_t_s: npt.ArrayLike, config: AnnotateConfig
) -> dict[str, np.ndarray]:
    """Labels for frame times (N,) on the GPS clock.

    Returns named arrays (N = number of frames):
      t_s, x_m, y_m, lat_deg, lon_deg, heading_rad, speed_mps, accel_mps2, yaw_rate_radps (N,)
        -- NaN where state_valid is False;
      segment (N,) int64, -1 outside every segment; state_valid (N,) bool: inside a
        segment that has moved at least once (a heading exists);
      future_xy_m (N, 7, 2) ego frame at t+1..t+7 s; future_speed_mps, future_steering_rad
        (N, 7) by traj_to_speed_steering -- NaN where future_valid (N,) is False, i.e. where
        t+7 s leaves the frame's (cleaned, unbroken) segment.
    """
    t = np.asarray(frame_t_s, dtype=np.float64).ravel()
    labels = _empty_labels(t.size)
    labels["t_s"] = t.copy()
    for s, seg in enumerate(drive.segments):
        rows = np.flatnonzero((t >= seg.t_start_s) & (t <= seg.t_end_s))
        if rows.size:
            _label_segment(labels, rows, s, seg, drive.frame, config)
    return labels


def _label_segment(
    labels: dict[str, np.ndarray],
    rows: IntArray,
    s: int,
    seg: SmoothTrack,
    frame: LocalFrame,
    config: AnnotateConfig,
) -> None:
    t = labels["t_s"][rows]
    kin = seg.at(t)
    heading, speed, accel, yaw_rate = heading_speed(
        kin.vel_mps, kin.acc_mps2, config.min_heading_speed_mps
    )
    heading = _hold_heading(t, heading, seg, config.min_heading_speed_mps)
    lat, lon = frame.to_wgs84(kin.pos_m[:, 0], kin.pos_m[:, 1])
    values = {
        "x_m": kin.pos_m[:, 0],
        "y_m": kin.pos_m[:, 1],
        "lat_deg": lat,
        "lon_deg": lon,
        "heading_rad": heading,
        "speed_mps": speed,
        "accel_mps2": accel,
        "yaw_rate_radps": yaw_rate,
    }
    for name, value in values.items():
        labels[name][rows] = value
    labels["segment"][rows] = s
    labels["state_valid"][rows] = np.isfinite(heading)
    fut = rows[(t + TRAJ_STEPS * TRAJ_STEP_S <= seg.t_end_s) & np.isfinite(heading)]
    if fut.size == 0:
        return
    sel = np.flatnonzero(np.isin(rows, fut))
    # Chunks bound memory: each frame samples its 7 s future at future_fit_hz.
    traj = np.concatenate(
        [
            future_trajectory(seg, t[c], kin.pos_m[c], heading[c], config)
            for c in np.array_split(sel, max(1, sel.size // _FUTURE_CHUNK))
        ]
    )
    speed_k, steering_k = traj_to_speed_steering(traj)
    labels["future_xy_m"][fut] = traj
    labels["future_speed_mps"][fut] = speed_k
    labels["future_steering_rad"][fut] = steering_k
    labels["future_valid"][fut] = True


def annotate_track(
    track: Track,
    frame_t_s: npt.ArrayLike,
    config: AnnotateConfig | None = None,
    frame: LocalFrame | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Clean + smooth the track, label the frames; returns (labels, JSON-safe report).

    labels: see :func:`label_frames`. frame: the area's local frame (default: the track's).
    """
    config = config or AnnotateConfig()
    drive = smooth_track(track, config, frame)
    labels = label_frames(drive, frame_t_s, config)
    return labels, annotation_report(drive, labels, config)


def annotation_report(
    drive: SmoothedDrive, labels: dict[str, np.ndarray], config: AnnotateConfig
) -> dict[str, Any]:
    """Counts by reason, segments and quality figures; only JSON types inside."""
    fixes, clean = drive.fixes, drive.clean
    kept = clean.segment_id >= 0
    resid = _fix_residuals_m(drive)
    segments = [
        {
            "t_start_s": seg.t_start_s,
            "t_end_s": seg.t_end_s,
            "duration_s": seg.t_end_s - seg.t_start_s,
            "n_fixes": int(np.sum(clean.segment_id == s)),
            "n_rejected_by_smoother": int(seg.n_rejected),
        }
        for s, seg in enumerate(drive.segments)
    ]
    n_frames = int(labels["t_s"].size)
    return {
        "n_fixes": len(fixes),
        "n_fixes_kept": int(kept.sum()),
        "dropped": clean.dropped(),
        "segments": segments,
        "smoother": config.smoother,
        "local_frame": drive.frame.to_dict(),
        "n_frames": n_frames,
        "n_frames_state_valid": int(labels["state_valid"].sum()),
        "n_frames_future_valid": int(labels["future_valid"].sum()),
        "figures": {
            "fix_residual_rms_m": _json_float(
                np.sqrt(np.mean(resid**2)) if resid.size else math.nan
            ),
            "fix_residual_p95_m": _json_float(np.percentile(resid, 95) if resid.size else math.nan),
            "median_sigma_m": _json_float(
                np.median(fixes.sigma_m[kept]) if kept.any() else math.nan
            ),
            "covered_s": float(sum(s["duration_s"] for s in segments)),
        },
        "config": config.to_dict(),
    }


def _fix_residuals_m(drive: SmoothedDrive) -> FloatArray:
    """Distance of each kept fix from its smoothed position (how hard the smoother pulled)."""
    out = []
    for s, seg in enumerate(drive.segments):
        idx = np.flatnonzero(drive.clean.segment_id == s)
        pos = seg.at(drive.fixes.t_s[idx]).pos_m
        out.append(np.hypot(pos[:, 0] - drive.fixes.x_m[idx], pos[:, 1] - drive.fixes.y_m[idx]))
    return np.concatenate(out) if out else np.zeros(0)


def _json_float(value: float | np.floating[Any]) -> float | None:
    """NaN is not JSON: report it as null."""
    v = float(value)
    return v if math.isfinite(v) else None
