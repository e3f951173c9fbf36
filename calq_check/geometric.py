"""The row model of method section 11: a drift of the right camera read from row offsets.

Matches ``(x_l, y_l) <-> (x_r, y_r)`` of a pair rectified with the stored calibration, with
``f, c_x, c_y`` of ``P1`` and the baseline ``B``, give ``u = (x_r - c_x) / f``,
``v = (y_l - c_y) / f``, ``delta = (x_l - x_r) / f`` and the row offset ``r = (y_r - y_l) / f``.
For a small drift ``(omega, tau)`` of the right camera, in the rectified right frame
(``omega~ = R2 omega``, ``tau~ = R2 tau``, ``tau = (I - dR) T + t``, method sections 3 and 9),

    r = -alpha~ (1 + v^2) + beta~ u v + gamma~ u + (delta / B) (tau~_y - v tau~_z)

Five parameters, linear, fitted by Huber IRLS over all matches of one or many frames
(:func:`fit_rows`), with their covariance ``s^2 (A^T W A)^-1`` (``s`` the weighted residual
scale). :func:`drift_of` turns them into the drift ``d = (x, y, z, alpha, beta, gamma)`` of
section 3 (``omega = R2^T omega~``; ``t_x`` is not seen by the rows and is taken as 0).

A rig's static row field (residual lens distortion differences, which shape the rows like a yaw)
is recorded as a :class:`RowField`: a smooth fit (a degree-4 polynomial in ``u, v`` plus
``delta``-weighted terms) over reference frames, subtracted from every new match before the
five-parameter fit. Pure computation on arrays.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import rotation_xyz
from calq_datagen.geometry.epipolar import RowMatches
from calq_datagen.geometry.transforms import Rectification

F64 = NDArray[np.float64]
PARAMETERS = ("alpha", "beta", "gamma", "t_y", "t_z")
HUBER_K = 1.345
FIELD_DEGREE = 4


@dataclass(frozen=True, eq=False)
class RowRig:
    """The stored rectified rig the rows are read against.

    Attributes:
        rect: the stored calibration's rectification (``R1, R2, P1, P2``).
        R, T: (3, 3), (3,) the stored extrinsics, left -> right.
        f, cx, cy: focal length and principal point of ``P1`` (shared by ``P2``), pixels.
        baseline_m: ``B = -P2[0, 3] / f``, metres (positive).
    """

    rect: Rectification
    R: F64
    T: F64
    f: float
    cx: float
    cy: float
    baseline_m: float

    @classmethod
    def of(cls, calib: StereoCalibration, rect: Rectification) -> RowRig:
        f = float(rect.P1[0, 0])
        return cls(
            rect=rect,
            R=np.asarray(calib.R_right_left, np.float64),
            T=np.asarray(calib.T_right_left, np.float64).reshape(3),
            f=f,
            cx=float(rect.P1[0, 2]),
            cy=float(rect.P1[1, 2]),
            baseline_m=-float(rect.P2[0, 3]) / f,
        )

    def scaled(self, sx: float, sy: float) -> RowRig:
        """The same rig for images resized by ``(sx, sy)`` (pixel centres kept): used when
        the matches come from images smaller than the full rectified size."""
        P1, P2 = self.rect.P1.copy(), self.rect.P2.copy()
        for P in (P1, P2):
            P[0] *= sx
            P[1] *= sy
            P[0, 2] += 0.5 * sx - 0.5
            P[1, 2] += 0.5 * sy - 0.5
        size = (round(self.rect.image_size[0] * sx), round(self.rect.image_size[1] * sy))
        rect = Rectification(self.rect.R1, self.rect.R2, P1, P2, self.rect.Q, size, self.rect.alpha)
        return RowRig(
            rect, self.R, self.T, float(P1[0, 0]), float(P1[0, 2]), float(P1[1, 2]), self.baseline_m
        )


def identity_rectification(calib: StereoCalibration) -> Rectification:
    """The rectification of a rig whose images are already rectified (KITTI odometry, a rectified
    dataset): ``R1 = R2 = I``, ``P1 = [K_left | 0]``, ``P2 = [K_left | (f T_x, 0, 0)]``.

    Raises:
        ValueError: the calibration is not a rectified one (distortion, a rotation, a baseline
            off the x axis).
    """
    T = np.asarray(calib.T_right_left, np.float64).reshape(3)
    if (
        np.any(np.asarray(calib.D_left) != 0)
        or np.any(np.asarray(calib.D_right) != 0)
        or not np.allclose(calib.R_right_left, np.eye(3), atol=1e-9)
        or abs(T[1]) + abs(T[2]) > 1e-9 * abs(T[0])
        or T[0] >= 0
    ):
        raise ValueError(
            "--rectified: expected a rectified rig (no distortion, R = I, T = (-B, 0, 0))"
        )
    K = np.asarray(calib.K_left, np.float64)
    P1 = np.hstack([K, np.zeros((3, 1))])
    P2 = P1.copy()
    P2[0, 3] = K[0, 0] * T[0]
    Q = np.eye(4)
    return Rectification(np.eye(3), np.eye(3), P1, P2, Q, calib.image_size, 0.0)


# -- measurements -------------------------------------------------------------------------------


CELLS = (16, 8)  # columns, rows of the cells whose matches count as one cluster


@dataclass(frozen=True, eq=False)
class RowData:
    """Matches in the normalised terms of the row model (module docstring), each (n,).

    ``cell`` numbers the image cell (``CELLS`` per frame, unique across concatenated frames) of
    each match: matching errors of neighbouring matches are correlated (shared texture, a depth
    edge under the window), so the covariance treats a cell, not a match, as independent.
    """

    u: F64
    v: F64
    delta: F64
    r: F64
    cell: NDArray[np.int64]

    @classmethod
    def of(cls, matches: RowMatches, rig: RowRig) -> RowData:
        xl, yl = matches.left[:, 0], matches.left[:, 1]
        xr, yr = matches.right[:, 0], matches.right[:, 1]
        f = rig.f
        w, h = rig.rect.image_size
        cx = np.clip((xl * CELLS[0] // max(w, 1)).astype(np.int64), 0, CELLS[0] - 1)
        cy = np.clip((yl * CELLS[1] // max(h, 1)).astype(np.int64), 0, CELLS[1] - 1)
        cell = cy * CELLS[0] + cx
        return cls((xr - rig.cx) / f, (yl - rig.cy) / f, (xl - xr) / f, (yr - yl) / f, cell)

    @classmethod
    def concat(cls, parts: Sequence[RowData]) -> RowData:
        if not parts:
            z = np.zeros(0)
            return cls(z, z, z, z, np.zeros(0, np.int64))
        u, v, delta, r = (
            np.concatenate([getattr(p, k) for p in parts]) for k in ("u", "v", "delta", "r")
        )
        n = CELLS[0] * CELLS[1]
        cells = np.concatenate([p.cell + i * n for i, p in enumerate(parts)])
        return cls(u, v, delta, r, cells)

    def __len__(self) -> int:
        return len(self.r)

    def minus(self, field: RowField | None) -> RowData:
        """The row offsets left after the static field (none: unchanged)."""
        if field is None:
            return self
        r = self.r - field.evaluate(self.u, self.v, self.delta)
        return RowData(self.u, self.v, self.delta, r, self.cell)


def row_design(d: RowData, baseline_m: float) -> F64:
    """(n, 5) the model's columns for ``(alpha~, beta~, gamma~, tau~_y, tau~_z)``."""
    s = d.delta / baseline_m
    return np.column_stack([-(1.0 + d.v**2), d.u * d.v, d.u, s, -d.v * s])


@dataclass(frozen=True, eq=False)
class RobustFit:
    """A Huber IRLS fit ``y ~ A c``.

    Attributes:
        coef: (p,) the coefficients.
        cov: (p, p) their covariance ``s^2 (A^T W A)^-1``.
        scale: the robust residual scale ``s`` (units of ``y``).
        weights: (n,) the final Huber weights.
    """

    coef: F64
    cov: F64
    scale: float
    weights: F64


def huber_fit(
    A: F64,
    y: F64,
    k: float = HUBER_K,
    iterations: int = 30,
    clusters: NDArray[np.int64] | None = None,
) -> RobustFit:
    """Huber M-estimate of ``y ~ A c`` by iteratively reweighted least squares.

    The scale is the MAD of the residuals (times 1.4826), re-estimated each iteration; weights
    are ``min(1, k s / |r|)``. Needs ``n > p`` rows. With ``clusters`` (n,) the covariance is
    the cluster-robust sandwich ``N^-1 (sum_c g_c g_c^T) N^-1`` (``N = A^T W A``, ``g_c`` the
    weighted score of cluster ``c``, scaled by ``C / (C - 1)``) when its trace exceeds that of
    the plain ``s^2 N^-1``.
    """
    n, p = A.shape
    if n <= p:
        raise ValueError(f"huber_fit: expected more than {p} rows, got {n}")
    w = np.ones(n)
    coef = np.linalg.lstsq(A, y, rcond=None)[0]
    s = 0.0
    for _ in range(iterations):
        res = y - A @ coef
        s = max(1.4826 * float(np.median(np.abs(res - np.median(res)))), 1e-12)
        w = np.minimum(1.0, k * s / np.maximum(np.abs(res), 1e-300))
        Aw = A * w[:, None]
        try:
            new = np.linalg.solve(Aw.T @ A, Aw.T @ y)
        except np.linalg.LinAlgError:
            new = np.linalg.lstsq(Aw.T @ A, Aw.T @ y, rcond=None)[0]
        done = np.allclose(new, coef, rtol=1e-10, atol=1e-14)
        coef = new
        if done:
            break
    res = y - A @ coef
    sigma2 = float(np.sum(w * res**2) / max(np.sum(w) - p, 1.0))
    N_inv = np.linalg.pinv((A * w[:, None]).T @ A)
    cov = sigma2 * N_inv
    if clusters is not None:
        ids, inverse = np.unique(clusters, return_inverse=True)
        if len(ids) > p:
            g = np.zeros((len(ids), p))
            np.add.at(g, inverse, A * (w * res)[:, None])
            sandwich = len(ids) / (len(ids) - 1) * (N_inv @ (g.T @ g) @ N_inv)
            if np.trace(sandwich) > np.trace(cov):
                cov = sandwich
    return RobustFit(np.asarray(coef, np.float64), cov, float(np.sqrt(sigma2)), w)


# -- the static row field -----------------------------------------------------------------------


def _field_design(u: F64, v: F64, delta: F64) -> F64:
    cols = [u**i * v**j for i in range(FIELD_DEGREE + 1) for j in range(FIELD_DEGREE + 1 - i)]
    cols += [delta, delta * u, delta * v, delta * u * v]
    return np.column_stack(cols)


@dataclass(frozen=True, eq=False)
class RowField:
    """A smooth row field ``r(u, v, delta)`` (normalised units, module docstring).

    Attributes:
        coef: (19,) coefficients of the monomials ``u^i v^j`` (``i + j <= 4``) and of
            ``delta (1, u, v, u v)``.
        cov: (19, 19) their covariance.
        matches: how many matches it was fitted on.
        scale: the residual scale of that fit (normalised units).
        sigma_scale: the factor that makes the drift's sigmas honest on this rig, measured on
            the reference frames themselves (:func:`reference_field`); None: not measured.
    """

    coef: F64
    cov: F64
    matches: int
    scale: float
    sigma_scale: float | None = None

    @classmethod
    def fit(cls, data: RowData) -> RowField:
        A = _field_design(data.u, data.v, data.delta)
        result = huber_fit(A, data.r, clusters=data.cell)
        return cls(result.coef, result.cov, len(data), result.scale)

    def evaluate(self, u: F64, v: F64, delta: F64) -> F64:
        return _field_design(u, v, delta) @ self.coef

    def design(self, u: F64, v: F64, delta: F64) -> F64:
        return _field_design(u, v, delta)

    def to_dict(self) -> dict[str, Any]:
        return {
            "degree": FIELD_DEGREE,
            "coef": self.coef.tolist(),
            "cov": self.cov.tolist(),
            "matches": self.matches,
            "scale": self.scale,
            "sigma_scale": self.sigma_scale,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RowField:
        if int(d["degree"]) != FIELD_DEGREE:
            raise ValueError(f"field degree: expected {FIELD_DEGREE}, got {d['degree']!r}")
        coef = np.asarray(d["coef"], np.float64)
        cov = np.asarray(d["cov"], np.float64)
        n = _field_design(np.zeros(1), np.zeros(1), np.zeros(1)).shape[1]
        if coef.shape != (n,) or cov.shape != (n, n) or not np.all(np.isfinite(coef)):
            raise ValueError(f"field: expected {n} finite coefficients and an {n}x{n} covariance")
        sigma_scale = d.get("sigma_scale")
        if sigma_scale is not None and not float(sigma_scale) > 0:
            raise ValueError(f"field: sigma_scale must be positive, got {sigma_scale!r}")
        scale = None if sigma_scale is None else float(sigma_scale)
        return cls(coef, cov, int(d["matches"]), float(d["scale"]), scale)


# -- the drift ----------------------------------------------------------------------------------


def _with_reference(fit: RobustFit, A: F64, data: RowData, reference: RowField | None) -> RobustFit:
    """``fit`` (design ``A``) with the reference's own uncertainty added to its covariance:
    ``G cov_ref G^T``, ``G = (A^T W A)^-1 A^T W F`` (``F`` the reference's design)."""
    if reference is None:
        return fit
    F = reference.design(data.u, data.v, data.delta)
    Aw = A * fit.weights[:, None]
    G = np.linalg.pinv(Aw.T @ A) @ (Aw.T @ F)
    return RobustFit(fit.coef, fit.cov + G @ reference.cov @ G.T, fit.scale, fit.weights)


def fit_rows(data: RowData, rig: RowRig, reference: RowField | None = None) -> RobustFit:
    """The five parameters ``(alpha~, beta~, gamma~, tau~_y, tau~_z)`` of the first-order row
    model, fitted to the rows left after ``reference`` (if any)."""
    A = row_design(data, rig.baseline_m)
    fit = huber_fit(A, data.minus(reference).r, clusters=data.cell)
    return _with_reference(fit, A, data, reference)


def predicted_rows(data: RowData, rig: RowRig, p: F64) -> F64:
    """(n,) the normalised row offsets ``(y_r - y_l) / f`` that the stored rig drifted by
    ``p = (alpha, beta, gamma, t_y, t_z)`` (section 3, ``t_x = 0``) shows at the matches, exactly:
    each match's inverse depth is the one that puts it at its measured ``x_r``, and the point is
    carried through section 10's chain (``X = Z P1'^-1 h``, left, the true extrinsics, ``P2' R2``).
    """
    f = rig.f
    x_r = data.u * f + rig.cx
    y_l = data.v * f + rig.cy
    x_l = x_r + data.delta * f
    rect = rig.rect
    R_true = rotation_xyz(float(p[0]), float(p[1]), float(p[2])) @ rig.R
    T_true = rig.T + np.array([0.0, float(p[3]), float(p[4])])
    A = rect.P2[:, :3] @ rect.R2 @ R_true @ rect.R1.T @ np.linalg.inv(rect.P1[:, :3])
    b = rect.P2[:, :3] @ (rect.R2 @ T_true)
    ah = np.column_stack([x_l, y_l, np.ones_like(x_l)]) @ A.T  # p = ah / w + b, w = 1 / Z
    w = (x_r * ah[:, 2] - ah[:, 0]) / (b[0] - x_r * b[2])
    y_r = (ah[:, 1] + w * b[1]) / (ah[:, 2] + w * b[2])
    out: F64 = (y_r - y_l) / f
    return out


_STEPS = np.array([1e-6, 1e-6, 1e-6, 1e-5, 1e-5])  # central-difference steps: rad, rad, rad, m, m


def fit_drift(
    data: RowData, rig: RowRig, reference: RowField | None = None, iterations: int = 4
) -> RobustFit:
    """The drift ``(alpha, beta, gamma, t_y, t_z)`` (section 3's convention, radians and metres)
    of the rows left after ``reference``: the first-order fit (:func:`fit_rows`) converted by
    :func:`drift_vector`, then Gauss-Newton steps on the exact model (:func:`predicted_rows`),
    each a Huber fit of the linearised problem. The covariance is that of the last step (with
    the reference's uncertainty). The exact steps remove the first order's couplings (1.5
    ``d_thr`` of ``t_z`` read as about one ``d_thr`` of yaw)."""
    y = data.minus(reference).r
    p = drift_vector(fit_rows(data, rig).coef, rig)[[3, 4, 5, 1, 2]]
    fit = None
    for _ in range(iterations):
        base = predicted_rows(data, rig, p)
        J = np.column_stack(
            [
                (predicted_rows(data, rig, p + e) - predicted_rows(data, rig, p - e)) / (2 * h)
                for e, h in zip(np.diag(_STEPS), _STEPS, strict=True)
            ]
        )
        fit = huber_fit(J, y - base + J @ p, clusters=data.cell)
        done = np.all(np.abs(fit.coef - p) < 1e-3 * _STEPS)
        p = fit.coef
        if done:
            break
    assert fit is not None
    return _with_reference(fit, J, data, reference)


def _euler_zyx(R: F64) -> F64:
    """``(alpha, beta, gamma)`` of ``R = Rz(gamma) Ry(beta) Rx(alpha)``."""
    beta = -np.arcsin(np.clip(R[2, 0], -1.0, 1.0))
    return np.array([np.arctan2(R[2, 1], R[2, 2]), beta, np.arctan2(R[1, 0], R[0, 0])])


def drift_vector(theta: F64, rig: RowRig) -> F64:
    """The drift ``d = (0, t_y, t_z, alpha, beta, gamma)`` (metres, radians; section 3) of the
    row model's parameters ``theta`` (5,), with ``t_x = 0`` (the rows do not see it)."""
    R2 = rig.rect.R2
    omega = R2.T @ np.asarray(theta[:3], np.float64)
    dR = np.asarray(cv2.Rodrigues(omega.reshape(3, 1))[0], np.float64)
    angles = _euler_zyx(dR)
    # tau~ = R2 ((I - dR) T + t), t = (0, t_y, t_z): solve rows y, z for (t_y, t_z)
    rhs = np.asarray(theta[3:5], np.float64) - (R2 @ ((np.eye(3) - dR) @ rig.T))[1:3]
    t_yz = np.linalg.solve(R2[1:3, 1:3], rhs)
    return np.array([0.0, t_yz[0], t_yz[1], *angles])


LEAVE_ONE_OUT_MIN = 4  # reference frames needed to measure a rig's sigma scale


def reference_field(frames: Sequence[RowData], rig: RowRig) -> RowField:
    """The static row field of reference frames (declared undrifted), with the rig's sigma
    scale measured on them: each frame's drift is fitted against the field of the others
    (leave one out); their drift is zero, so ``|estimate| / sigma`` of the five parameters
    shows how much the fit's sigmas understate the frame-to-frame scatter (errors correlated
    across a whole frame: the scene, the interpolation phase). The scale is their median
    divided by a normal's 0.6745, and never below 1. Fewer than ``LEAVE_ONE_OUT_MIN`` frames:
    not measured (None)."""
    field = RowField.fit(RowData.concat(list(frames)))
    if len(frames) < LEAVE_ONE_OUT_MIN:
        return field
    z: list[float] = []
    for i, rows in enumerate(frames):
        others = RowField.fit(RowData.concat([f for j, f in enumerate(frames) if j != i]))
        fit = fit_drift(rows, rig, others)
        z.extend(np.abs(fit.coef) / np.sqrt(np.diag(fit.cov)))
    scale = max(1.0, float(np.median(z)) / 0.6745)
    return dataclasses.replace(field, sigma_scale=scale)


def as_drift(p: F64) -> F64:
    """The drift ``d = (0, t_y, t_z, alpha, beta, gamma)`` of section 3 of :func:`fit_drift`'s
    ``(alpha, beta, gamma, t_y, t_z)``."""
    return np.array([0.0, p[3], p[4], p[0], p[1], p[2]], np.float64)


def corrected_extrinsics(calib: StereoCalibration, d: F64) -> tuple[F64, F64]:
    """``R' = dR R``, ``T' = T + t`` for the estimated drift ``d`` (section 3)."""
    dR = rotation_xyz(float(d[3]), float(d[4]), float(d[5]))
    R = dR @ np.asarray(calib.R_right_left, np.float64)
    T = np.asarray(calib.T_right_left, np.float64).reshape(3) + np.asarray(d[:3], np.float64)
    return R, T
