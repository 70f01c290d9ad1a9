"""GPS smoothing: one cleaned segment of fixes -> position, velocity, acceleration at any time.

Two smoothers, both returning a `SmoothTrack` (quintic Hermite between knots, so position,
velocity and acceleration are continuous): `rts_smooth`, a Rauch-Tung-Striebel smoother with a
constant-acceleration motion model, Gauss-Markov GPS bias states and Doppler velocity, and
`poly_smooth`, the paper's local polynomial fits. bench/annotate_gps.py measures the two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from ml.clean import Fixes, NoiseConfig
from ml.poly import local_poly_fit

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def _require(ok: bool, what: str) -> None:
    if not ok:
        raise ValueError(what)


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
