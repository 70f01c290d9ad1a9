"""Least-squares polynomial fits of time (or distance), the paper's analytical model.

Paper, § Polynomial Based Analytical Techniques: x(t) = a1 t^3 + a2 t^2 + a3 t + a4 with
a = (T^T T)^-1 T^T x. Forming T^T T squares the condition number of T, and raw Unix times
(~1.7e9 s) make it singular in float64, so every fit here works in a normalised variable
u = (t - t0_s) / scale_s and is solved by an orthogonal (QR) factorisation, batched for
windowed fits. The estimate is the same least-squares optimum.

``through_origin`` drops the constant column, as the paper's T does (rows t^3, t^2, t): the
fitted curve then passes through 0 at t0_s, i.e. a trajectory relative to the current point.

Shapes: values (N,) fit one column, (N, D) fit D columns (e.g. x and y) sharing one design
matrix; results keep the column axis last.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numpy.polynomial import polynomial as npp

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class Poly:
    """p(t) = sum_k coef[k] u^k with u = (t - t0_s) / scale_s; coef (degree+1,) or (degree+1, D)."""

    coef: FloatArray
    t0_s: float
    scale_s: float

    def __post_init__(self) -> None:
        coef = np.array(self.coef, dtype=np.float64)
        if coef.ndim not in (1, 2) or coef.shape[0] < 1:
            raise ValueError("Poly.coef must be (degree+1,) or (degree+1, D)")
        if not (math.isfinite(self.scale_s) and self.scale_s > 0 and math.isfinite(self.t0_s)):
            raise ValueError(
                f"Poly needs finite t0_s and scale_s > 0, got {self.t0_s}, {self.scale_s}"
            )
        coef.setflags(write=False)
        object.__setattr__(self, "coef", coef)

    @property
    def degree(self) -> int:
        return int(self.coef.shape[0]) - 1

    def __call__(self, t_s: npt.ArrayLike, derivative: int = 0) -> FloatArray:
        """Value (or d^k/dt^k) at t_s; shape t_s.shape (+ (D,) for multi-column fits)."""
        if derivative < 0:
            raise ValueError("derivative must be >= 0")
        u = (np.asarray(t_s, dtype=np.float64) - self.t0_s) / self.scale_s
        coef = self.coef
        if derivative > 0:
            # Chain rule: d/dt = (1/scale) d/du.
            coef = np.asarray(npp.polyder(coef, m=derivative, axis=0), dtype=np.float64)
            coef = coef / self.scale_s**derivative
        out = npp.polyval(u, coef, tensor=True)
        # polyval puts the column axis first; callers want it last.
        return np.asarray(np.moveaxis(out, 0, -1) if coef.ndim == 2 else out, dtype=np.float64)


def fit_poly(
    t_s: npt.ArrayLike,
    values: npt.ArrayLike,
    degree: int,
    *,
    weights: npt.ArrayLike | None = None,
    through_origin: bool = False,
    t0_s: float | None = None,
    scale_s: float | None = None,
) -> Poly:
    """Weighted least-squares polynomial of t_s (N,) to values (N,) or (N, D).

    weights: per-sample weights (inverse variances), default 1. t0_s/scale_s default to the
    centre and half-range of t_s; with through_origin, t0_s is where the fit is pinned to 0
    (default t_s[0]) and the constant coefficient is 0.
    """
    t = np.asarray(t_s, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    _check_fit_inputs(t, v, degree)
    w = np.ones_like(t) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != t.shape or np.any(~(w >= 0)):
        raise ValueError("weights must be (N,) and >= 0")
    if t0_s is None:
        t0_s = float(t[0]) if through_origin else 0.5 * float(t.min() + t.max())
    if scale_s is None:
        scale_s = float(np.max(np.abs(t - t0_s)))
        scale_s = scale_s if scale_s > 0 else 1.0
    first = 1 if through_origin else 0
    u = (t - t0_s) / scale_s
    design = np.vander(u, degree + 1, increasing=True)[:, first:]
    sqrt_w = np.sqrt(w)
    rhs = v * (sqrt_w if v.ndim == 1 else sqrt_w[:, None])
    # QR, not lstsq's SVD: as stable for a full-rank design and much faster with the
    # thousands of right-hand sides a batch of future trajectories brings.
    a = design * sqrt_w[:, None]
    if a.shape[0] < a.shape[1]:
        raise ValueError(f"degree {degree} fit is rank deficient ({a.shape[0]} samples)")
    q, r = np.linalg.qr(a)
    diag = np.abs(np.diagonal(r))
    if not np.all(diag > 1e-10 * max(float(diag.max(initial=0.0)), 1e-300)):
        raise ValueError(f"degree {degree} fit is rank deficient (too few distinct samples)")
    sol = np.linalg.solve(r, q.T @ rhs)
    if through_origin:
        sol = np.concatenate((np.zeros((1, *sol.shape[1:])), sol), axis=0)
    return Poly(coef=np.asarray(sol, dtype=np.float64), t0_s=float(t0_s), scale_s=float(scale_s))


def _check_fit_inputs(t: FloatArray, v: FloatArray, degree: int) -> None:
    if degree < 0:
        raise ValueError("degree must be >= 0")
    if t.ndim != 1 or v.ndim not in (1, 2) or v.shape[0] != t.shape[0]:
        raise ValueError("t_s must be (N,) and values (N,) or (N, D)")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
        raise ValueError("t_s and values must be finite")


@dataclass(frozen=True, eq=False)
class LocalFit:
    """Windowed fits evaluated at their query times.

    derivs: (Q, n_derivatives + 1, D): value, d/dt, d2/dt2, ... at each query time.
    ok: (Q,) False where the window held too few samples for the degree (derivs NaN there).
    """

    derivs: FloatArray
    ok: BoolArray


def local_poly_fit(
    t_s: npt.ArrayLike,
    values: npt.ArrayLike,
    t_query_s: npt.ArrayLike,
    *,
    half_window_s: float,
    degree: int,
    weights: npt.ArrayLike | None = None,
    rate_t_s: npt.ArrayLike | None = None,
    rates: npt.ArrayLike | None = None,
    rate_weights: npt.ArrayLike | None = None,
    n_derivatives: int = 2,
) -> LocalFit:
    """Local polynomial regression: one weighted fit per query over |t - t_q| <= half_window_s.

    t_s (N,) sorted, values (N, D); weights (N,) inverse variances. Optional first-derivative
    observations (e.g. Doppler velocity): rate_t_s (M,) sorted, rates (M, D), rate_weights
    (M,) -- they enter the same least squares as rows of the differentiated design matrix.
    Samples are also weighted by a tricube kernel of their distance to the query, so each
    fit is smooth in t_q (a moving box would make the result jump as samples enter/leave).
    """
    t = np.asarray(t_s, dtype=np.float64)
    v = np.atleast_2d(np.asarray(values, dtype=np.float64).T).T
    tq = np.asarray(t_query_s, dtype=np.float64).ravel()
    if not (half_window_s > 0 and degree >= 0 and n_derivatives >= 0):
        raise ValueError("half_window_s must be > 0, degree and n_derivatives >= 0")
    _check_fit_inputs(t, v, degree)
    w = np.ones_like(t) if weights is None else np.asarray(weights, dtype=np.float64)
    rows_a, rows_b, n_eff = _value_rows(t, v, w, tq, half_window_s, degree)
    if rates is not None and rate_t_s is not None:
        rt = np.asarray(rate_t_s, dtype=np.float64)
        rv = np.atleast_2d(np.asarray(rates, dtype=np.float64).T).T
        rw = (
            np.ones_like(rt) if rate_weights is None else np.asarray(rate_weights, dtype=np.float64)
        )
        ra, rb, n_rate = _value_rows(rt, rv, rw, tq, half_window_s, degree, derivative=True)
        rows_a = np.concatenate((rows_a, ra), axis=1)
        rows_b = np.concatenate((rows_b, rb), axis=1)
        # A rate row is an equation too; QR's rank test still refuses a fit that has only
        # rates (its constant term is then undetermined).
        n_eff = n_eff + n_rate
    coef, ok = _batched_lstsq(rows_a, rows_b, n_eff >= degree + 1)
    # At u = 0 the k-th derivative is k! c_k / h^k.
    n_out = n_derivatives + 1
    derivs = np.zeros((tq.shape[0], n_out, v.shape[1]))
    for k in range(min(n_out, degree + 1)):
        derivs[:, k] = coef[:, k] * math.factorial(k) / half_window_s**k
    derivs[~ok] = np.nan
    return LocalFit(derivs=derivs, ok=ok)


def _value_rows(
    t: FloatArray,
    v: FloatArray,
    w: FloatArray,
    tq: FloatArray,
    half_window_s: float,
    degree: int,
    derivative: bool = False,
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int64]]:
    """Weighted design rows (Q, M, degree+1) and targets (Q, M, D) of each query's window.

    Windows are padded to the longest one with zero-weight rows, which leave a least-squares
    solution unchanged; n_eff (Q,) counts the samples with positive weight.
    """
    lo = np.searchsorted(t, tq - half_window_s, side="left")
    hi = np.searchsorted(t, tq + half_window_s, side="right")
    width = int(np.max(hi - lo, initial=0))
    # At least degree+1 rows so every batch entry's QR has a square R.
    idx = lo[:, None] + np.arange(max(width, degree + 1))[None, :]
    inside = idx < hi[:, None]
    idx = np.minimum(idx, max(t.shape[0] - 1, 0))
    u = (t[idx] - tq[:, None]) / half_window_s if t.shape[0] else np.zeros(idx.shape)
    kernel = np.clip(1.0 - np.abs(u) ** 3, 0.0, None) ** 3
    weight = np.where(inside, kernel * (w[idx] if t.shape[0] else 0.0), 0.0)
    powers = np.arange(degree + 1, dtype=np.float64)
    basis: FloatArray
    if derivative:
        # d/dt of u^k is k u^(k-1) / h.
        basis = powers * np.where(powers > 0, u[..., None] ** np.maximum(powers - 1, 0), 0.0)
        basis = basis / half_window_s
    else:
        basis = u[..., None] ** powers
    sqrt_w = np.sqrt(weight)[..., None]
    targets = v[idx] if t.shape[0] else np.zeros((*idx.shape, v.shape[1]))
    n_eff = np.sum(weight > 0, axis=1).astype(np.int64)
    return basis * sqrt_w, np.asarray(targets * sqrt_w, dtype=np.float64), n_eff


def _batched_lstsq(a: FloatArray, b: FloatArray, enough: BoolArray) -> tuple[FloatArray, BoolArray]:
    """Solve min |a c - b| per batch entry by QR; (Q, M, P), (Q, M, D) -> (Q, P, D), ok (Q,)."""
    q, r = np.linalg.qr(a)
    diag = np.abs(np.diagonal(r, axis1=1, axis2=2))
    scale = np.max(diag, axis=1, initial=0.0)
    ok = enough & np.all(diag > 1e-10 * np.maximum(scale, 1e-300)[:, None], axis=1)
    # Rank-deficient entries get an identity R so the batched solve cannot fail; they are
    # reported through ok and overwritten with NaN by the caller.
    eye = np.eye(r.shape[-1])
    r = np.where(ok[:, None, None], r, eye)
    rhs = np.einsum("qmp,qmd->qpd", q, b)
    return np.linalg.solve(r, rhs), ok
