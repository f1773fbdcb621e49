"""Algorithm 1: project measured camera poses onto the PCC kinematics, segment by segment.

For every frame, segment i (base to tip) is fitted to the one camera that rides on it. The
camera's measured pose ``T_S0_Ci`` is first expressed in segment i's base frame through the
already fitted proximal segments (eq. 5, with inverse transforms)::

    Ψ_i = (T_S0_S1(q̂_1) ... T_S(i-2)_S(i-1)(q̂_{i-1}))⁻¹ T_S0_Ci

and the model pose ``Π(q_i) = T_S(i-1)_Sč(q_i) T_Sč_C`` (eqs. 2, 4) is fitted to it by
Levenberg–Marquardt on the residual vector (docs/method.md, "least-squares reading")::

    r(q_i) = [Π_t − Ψ_t  (3);  λ_R · vec(Π_R − Ψ_R)  (9)]

so LM minimises ``f_t² + λ_R² f_R²``; the reported cost is ``f_t + λ_R f_R`` (eqs. 6, 7) at the
solution. Inextensible segments fit (Δx, Δy) with δL pinned to 0.

A measured pose whose rotation is finite but whose translation is NaN is a *rotation-only*
measurement (a camera orientation from rotation-only visual odometry, where monocular SLAM has
no parallax to triangulate with): its translation residual is dropped, so the fit minimises
``λ_R² f_R²`` alone. For a segment's camera the bending (Δx, Δy) is fixed by the rotation
(θ = ρ|Δ|/d and the bending plane), so an inextensible segment is still fully determined; δL
is not (rotation does not depend on it) and keeps its initial value, 0. ``f_t`` is NaN there
and the cost is ``λ_R f_R``.

Two solvers give the same answer (to < 1e-8 m on the same input):

- ``method="batched"``: LM vectorised over all frames with the analytic Jacobian, per-frame
  damping and convergence, started from a closed-form guess read off the measured pose.
- ``method="scipy"``: ``scipy.optimize.least_squares(method="lm")`` one frame at a time, warm
  started from the previous tracked frame (the first from the straight robot, q = 0); the
  straightforward form, kept as the reference.

Units: metres and radians; all poses are 4x4 ``T_a_b`` (docs/conventions.md).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from softpipe.errors import ArgumentError, ProjectionError
from softpipe.geometry import check_transform, invert_transform
from softpipe.kinematics import Camera, Robot, Segment, _arc_transform, _chain, _pcc_soa, pcc_functions

FloatArray = NDArray[np.float64]
Method = Literal["batched", "scipy"]

__all__ = ["ProjectionResult", "project", "segment_cameras"]

# Gradient (inf-norm, m) below which a frame counts as an exact fit; rounding of r is ~1e-17 m.
_GTOL = 1e-15


@dataclass(frozen=True, eq=False)
class ProjectionResult:
    """What :func:`project` returns; N frames, nS segments, nC cameras.

    - ``q`` (N, nS, 3): fitted ``(Δx, Δy, δL)`` per segment, m; NaN where untracked.
    - ``cost`` (N, nS): ``f_t + λ_R f_R`` at the solution (m + λ_R · dimensionless), with the
      segment's λ_R (``lambda_R``, one per segment).
    - ``f_t`` (N, nS): translation residual norm, m (NaN for rotation-only frames); ``f_R`` (N, nS):
      rotation residual Frobenius norm.
    - ``rotation_only`` (N, nS) bool: the frame's camera had a rotation but no translation.
    - ``converged`` (N, nS) bool: the solver's convergence test passed (False where untracked).
    - ``iterations`` (N, nS) int: LM iterations (batched) or residual evaluations (scipy).
    - ``T_S0_C_projected`` (N, nC, 4, 4): camera poses in S0 from the fitted q; NaN where untracked.
    - ``bend_bounded`` (N, nS) bool: frames the bound acted on: the batched start's loop branch
      fitted better but lay beyond ``max_bend_rad``, or the fit ended beyond it and was fitted again
      within it (:func:`_within_bend`).
    """

    q: FloatArray
    cost: FloatArray
    f_t: FloatArray
    f_R: FloatArray
    rotation_only: NDArray[np.bool_]
    converged: NDArray[np.bool_]
    iterations: NDArray[np.int64]
    T_S0_C_projected: FloatArray
    method: str
    lambda_R: tuple[float, ...]  # per segment, base to tip
    bend_bounded: NDArray[np.bool_]


def segment_cameras(robot: Robot) -> tuple[int, ...]:
    """Index of the one camera on each segment (base to tip).

    Raises ProjectionError naming the segment when a segment carries no camera or several.
    """
    out = []
    for i, seg in enumerate(robot.segments):
        on = [k for k, c in enumerate(robot.cameras) if c.segment == i]
        if not on:
            raise ProjectionError(
                f"robot segment {seg.name!r} (index {i}): no camera rides on it; Algorithm 1 needs exactly "
                "one camera per segment"
            )
        if len(on) > 1:
            names = [robot.cameras[k].name for k in on]
            raise ProjectionError(
                f"robot segment {seg.name!r} (index {i}): found cameras {names}; Algorithm 1 needs exactly "
                "one camera per segment"
            )
        out.append(on[0])
    return tuple(out)


class _SegmentProblem:
    """The straightforward per-segment residual (eqs. 4, 6, 7) for frames ``idx`` of a batch.

    Layout (n, ...) per frame, through :func:`softpipe.kinematics.camera_transform_jacobian`'s
    arithmetic; used by the scipy reference path and to report the final costs.
    """

    def __init__(self, seg: Segment, cam: Camera, target: FloatArray, lambda_R: float) -> None:
        self.L0 = seg.length_m
        self.d = seg.delta_radius_m
        self.fraction = cam.arc_length_m / seg.length_m
        self.mount = np.asarray(cam.T_mount)
        self.n_params = 3 if seg.extensible else 2
        self.lam = lambda_R
        # Rotation-only frames (NaN translation) have weight 0 on the translation residual.
        self.w_t: FloatArray = np.asarray(np.all(np.isfinite(target[..., :3, 3]), axis=-1), dtype=np.float64)
        self.target_t = np.where(self.w_t[..., None] > 0, target[..., :3, 3], 0.0)
        self.target_R = target[..., :3, :3].reshape(*target.shape[:-2], 9)

    def full_q(self, x: FloatArray) -> FloatArray:
        if self.n_params == 3:
            return x
        return np.concatenate([x, np.zeros((*x.shape[:-1], 1))], axis=-1)

    def residual(self, x: FloatArray, idx: NDArray[np.intp], jacobian: bool) -> tuple[FloatArray, FloatArray]:
        """r (n, 12) and, with ``jacobian``, J (n, 12, p) at x (n, p) for the frames ``idx``."""
        T, dT = _arc_transform(self.full_q(x), self.L0, self.d, self.fraction, jacobian)
        P = T @ self.mount
        n = x.shape[0]
        r = np.empty((n, 12))
        w = self.w_t[idx, None]
        r[:, :3] = (P[:, :3, 3] - self.target_t[idx]) * w
        r[:, 3:] = self.lam * (P[:, :3, :3].reshape(n, 9) - self.target_R[idx])
        if not jacobian:
            return r, np.empty(0)
        dP = dT[:, : self.n_params] @ self.mount  # (n, p, 4, 4)
        J = np.empty((n, 12, self.n_params))
        J[:, :3, :] = np.swapaxes(dP[:, :, :3, 3], 1, 2) * w[:, :, None]
        J[:, 3:, :] = self.lam * np.swapaxes(dP[:, :, :3, :3].reshape(n, self.n_params, 9), 1, 2)
        return r, J

    def rotation_residual(self, x: FloatArray, idx: NDArray[np.intp]) -> FloatArray:
        """vec(Π_R − Ψ_R) (n, 9), without the λ_R weight."""
        T = _arc_transform(self.full_q(x), self.L0, self.d, self.fraction, False)[0] @ self.mount
        return T[:, :3, :3].reshape(-1, 9) - self.target_R[idx]


class _BatchProblem:
    """The same residual for the batched solver, frames on the last axis.

    Uses ``‖R_č R_M − Ψ_R‖_F = ‖R_č − Ψ_R R_Mᵀ‖_F`` (R_M the mount rotation): the rotation
    residual becomes an orthogonal transform of the straightforward one, so JᵀJ, Jᵀr, the LM
    steps and the optimum are unchanged while the mount product leaves the inner loop.
    """

    def __init__(self, seg: Segment, cam: Camera, target: FloatArray, lambda_R: float) -> None:
        self.L0 = seg.length_m
        self.scale = (cam.arc_length_m / seg.length_m) / seg.delta_radius_m  # d a / d Δx
        self.fraction = cam.arc_length_m / seg.length_m
        self.n_params = 3 if seg.extensible else 2
        self.lam = lambda_R
        mount = np.asarray(cam.T_mount)
        self.t_mount = mount[:3, 3].copy()
        # 0 for rotation-only frames
        self.w_t: FloatArray = np.asarray(np.all(np.isfinite(target[:, :3, 3]), axis=1), dtype=np.float64)
        self.target_t = np.ascontiguousarray(np.where(self.w_t[:, None] > 0, target[:, :3, 3], 0.0).T)
        self.target_R = np.ascontiguousarray(
            np.moveaxis(target[:, :3, :3] @ mount[:3, :3].T, 0, -1).reshape(9, -1)
        )  # (9, n)

    def evaluate(
        self, x: FloatArray, idx: NDArray[np.intp] | None, jacobian: bool
    ) -> tuple[FloatArray, FloatArray]:
        """r (12, n) and, with ``jacobian``, J (p, 12, n) at x (p, n) for the frames ``idx``."""
        a = x[0] * self.scale
        b = x[1] * self.scale
        L = (
            self.fraction * (self.L0 + x[2])
            if self.n_params == 3
            else np.full_like(a, self.fraction * self.L0)
        )
        R, t, dR, dt = _pcc_soa(a, b, L, jacobian)
        tt = self.target_t if idx is None else self.target_t[:, idx]
        tR = self.target_R if idx is None else self.target_R[:, idx]
        w = self.w_t if idx is None else self.w_t[idx]
        n = a.shape[0]
        tm = self.t_mount
        r = np.empty((12, n))
        r[:3] = (R[:, 0] * tm[0] + R[:, 1] * tm[1] + R[:, 2] * tm[2] + t - tt) * w
        r[3:] = self.lam * (R.reshape(9, n) - tR)
        if not jacobian:
            return r, np.empty(0)
        J = np.zeros((self.n_params, 12, n))
        for j in range(2):
            J[j, :3] = (dR[j, :, 0] * tm[0] + dR[j, :, 1] * tm[1] + dR[j, :, 2] * tm[2] + dt[j]) * (
                self.scale * w
            )
            J[j, 3:] = (self.lam * self.scale) * dR[j].reshape(9, n)
        if self.n_params == 3:
            J[2, :3] = dt[2] * (self.fraction * w)
        return r, J


def _initial_guess(
    prob: _SegmentProblem, target: FloatArray, max_bend_rad: float | None = None, flip: bool = True
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Closed-form q (n, p) read off the measured poses (n, 4, 4); exact for a noise-free PCC pose.

    The centerline frame ``Sč = Ψ T_mount⁻¹`` has its z axis tilted by θ_č toward the bending
    direction and its origin at distance ``L_č sqrt(2 f1(θ_č²))`` from the base. Rotation alone
    gives θ_č only up to θ ↔ 2π − θ (direction flipped), so both are scored and the better kept;
    the flipped one only where the segment's bend θ_č / ρ stays within ``max_bend_rad`` (None: no
    bound), and not at all with ``flip=False``. Returns the guess and the frames (n,) where the
    flipped branch fitted better but lay beyond the bound.
    """
    S = target @ invert_transform(prob.mount)
    n = S.shape[0]
    z = S[:, :3, 2]
    zxy = np.hypot(z[:, 0], z[:, 1])
    th0 = np.arctan2(zxy, z[:, 2])  # [0, π]
    safe = zxy > 0.0
    ux = np.where(safe, z[:, 0] / np.where(safe, zxy, 1.0), 1.0)
    uy = np.where(safe, z[:, 1] / np.where(safe, zxy, 1.0), 0.0)
    dist = np.linalg.norm(S[:, :3, 3], axis=1)
    best_x = np.zeros((n, prob.n_params))
    best_c = np.full(n, np.inf)
    excluded = np.zeros(n, dtype=bool)
    all_idx = np.arange(n)
    branches = [(th0, 1.0), (2.0 * math.pi - th0, -1.0)] if flip else [(th0, 1.0)]
    for branch, (th, sign) in enumerate(branches):
        x = np.zeros((n, prob.n_params))
        # θ_č = ρ Δ / d for the frame at fraction ρ of the arc.
        x[:, 0] = sign * ux * th * prob.d / prob.fraction
        x[:, 1] = sign * uy * th * prob.d / prob.fraction
        if prob.n_params == 3:
            f1 = pcc_functions(th * th)[0]
            L_c = dist / np.sqrt(np.maximum(2.0 * f1, 1e-12))
            # Keep the guess inside the model's domain (arc length > 0).
            x[:, 2] = np.maximum(L_c / prob.fraction - prob.L0, -0.9 * prob.L0)
            x[~np.isfinite(dist), 2] = 0.0  # rotation only: nothing measures δL
        r = prob.residual(x, all_idx, False)[0]
        c = np.einsum("ij,ij->i", r, r)
        # Ties (a rotation-only frame: both branches give the same rotation) keep θ_č <= π.
        better = c < best_c - 1e-12 * (1.0 + np.where(np.isfinite(best_c), best_c, 0.0))
        if branch and max_bend_rad is not None:
            within = th / prob.fraction <= max_bend_rad
            excluded = better & ~within
            better &= within
        best_x[better] = x[better]
        best_c[better] = c[better]
    return best_x, excluded


def _fold_rotation_only(x: FloatArray, prob: _SegmentProblem, idx: NDArray[np.intp]) -> None:
    """Report rotation-only fits (frames ``idx`` of x (N, p), in place) with the camera's θ_č <= π.

    A rotation cannot tell θ_č from 2π − θ_č with the bending direction flipped (both are the same
    rotation), and a warm-started solver may land on either; the smaller bend is the one kept.
    """
    if idx.size == 0:
        return
    delta = x[idx, :2]
    theta_c = prob.fraction * np.hypot(delta[:, 0], delta[:, 1]) / prob.d
    fold = theta_c > math.pi
    if np.any(fold):
        factor = -(2.0 * math.pi - theta_c[fold]) / theta_c[fold]
        x[idx[fold], :2] = delta[fold] * factor[:, None]


def _bend(x: FloatArray, prob: _SegmentProblem) -> FloatArray:
    """The segment's bending angle θ = |Δ| / d (rad) of fits x (n, p)."""
    return np.asarray(np.hypot(x[:, 0], x[:, 1]) / prob.d)


def _within_bend(
    x: FloatArray,
    converged: NDArray[np.bool_],
    prob: _SegmentProblem,
    idx: NDArray[np.intp],
    max_bend_rad: float,
    refit: Callable[[NDArray[np.intp]], tuple[FloatArray, NDArray[np.bool_]]],
) -> NDArray[np.intp]:
    """Bring fits of frames ``idx`` that bend their segment beyond ``max_bend_rad`` back (in place).

    A tip rotation is also reached by bending the other way round by 2π − θ; a translation
    measured poorly (a monocular map's drift) can make that loop the cheaper fit, although no
    segment of the robot bends so far. ``refit(frames)`` fits such frames again from the
    closed-form guess of the smaller bend; where that fit too goes beyond the bound, its Δ is
    scaled back onto it (not a minimum of the cost: reported not converged). Returns the frames
    fitted again.
    """
    over = idx[_bend(x[idx], prob) > max_bend_rad]
    if over.size == 0:
        return over
    x_new, conv = refit(over)
    theta = _bend(x_new, prob)
    beyond = theta > max_bend_rad
    if np.any(beyond):
        x_new[beyond, :2] *= (max_bend_rad / theta[beyond])[:, None]
        conv = conv & ~beyond
    x[over], converged[over] = x_new, conv
    return over


def _refit(
    seg: Segment,
    cam: Camera,
    target: FloatArray,
    lam: float,
    method: Method,
    max_bend_rad: float,
    max_iterations: int,
    xtol: float,
    frames: NDArray[np.intp],
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Frames ``frames`` of ``target`` (N, 4, 4) fitted from the closed-form guess of the smaller
    bend, by the solver ``method``: (x (n, p), converged (n,))."""
    sub = _SegmentProblem(seg, cam, target[frames], lam)
    x0, _ = _initial_guess(sub, target[frames], max_bend_rad, flip=False)
    if method == "batched":
        x, conv, _ = _lm_batched(_BatchProblem(seg, cam, target[frames], lam), x0, max_iterations, xtol)
        return x, conv
    fits = [_scipy_frame(sub, j, x0[j], xtol, max_iterations) for j in range(frames.size)]
    return np.array([f[0] for f in fits]), np.array([f[1] for f in fits], dtype=bool)


def _solve_spd(A: FloatArray, g: FloatArray) -> FloatArray:
    """Solve A h = g for symmetric positive-definite 2x2 or 3x3 systems, A (p, p, n), g (p, n).

    Written out (Cholesky) because numpy's batched LAPACK solve costs several times more per
    small matrix, and these systems are solved once per LM iteration for every frame.
    """
    p = A.shape[0]
    l00 = np.sqrt(A[0, 0])
    l10 = A[1, 0] / l00
    l11 = np.sqrt(A[1, 1] - l10 * l10)
    y0 = g[0] / l00
    y1 = (g[1] - l10 * y0) / l11
    h = np.empty_like(g)
    if p == 2:
        h[1] = y1 / l11
        h[0] = (y0 - l10 * h[1]) / l00
        return h
    l20 = A[2, 0] / l00
    l21 = (A[2, 1] - l20 * l10) / l11
    l22 = np.sqrt(A[2, 2] - l20 * l20 - l21 * l21)
    y2 = (g[2] - l20 * y0 - l21 * y1) / l22
    h[2] = y2 / l22
    h[1] = (y1 - l21 * h[2]) / l11
    h[0] = (y0 - l10 * h[1] - l20 * h[2]) / l00
    return h


def _normal_equations(J: FloatArray, r: FloatArray) -> tuple[FloatArray, FloatArray]:
    """JᵀJ (p, p, n) and Jᵀr (p, n) from J (p, 12, n), r (12, n)."""
    p = J.shape[0]
    A = np.empty((p, p, J.shape[2]))
    for j in range(p):
        for k in range(j + 1):
            A[j, k] = np.einsum("en,en->n", J[j], J[k])
            A[k, j] = A[j, k]
    g = np.einsum("jen,en->jn", J, r)
    return A, g


def _lm_batched(
    prob: _BatchProblem, x0: FloatArray, max_iterations: int, xtol: float
) -> tuple[FloatArray, NDArray[np.bool_], NDArray[np.int64]]:
    """Levenberg–Marquardt over a batch, x0 (n, p); each frame has its own damping and stop test.

    The damped normal equations are ``(JᵀJ + μ diag(JᵀJ)) h = −Jᵀr``; μ follows Nielsen's rule
    (Madsen, Nielsen & Tingleff, "Methods for non-linear least squares problems", 2004,
    alg. 3.16): μ₀ = 1e-3; on an accepted step
    μ ← μ max(1/3, 1 − (2ϱ − 1)³), on a rejected one μ ← μ ν, ν ← 2ν. A frame stops when its
    step is below ``xtol (‖x‖ + xtol)`` (MINPACK's relative-step test) or its gradient vanishes
    to rounding, and leaves the batch so later iterations cost only what is still running.
    """
    n, p = x0.shape
    x = np.ascontiguousarray(x0.T)  # (p, n)
    converged = np.zeros(n, dtype=bool)
    iterations = np.zeros(n, dtype=np.int64)
    active = np.arange(n)
    xa = x.copy()
    r, J = prob.evaluate(xa, None, True)
    F = 0.5 * np.einsum("en,en->n", r, r)
    A, g = _normal_equations(J, r)
    mu = np.full(n, 1e-3)
    nu = np.full(n, 2.0)
    diag = np.arange(p)
    for _ in range(max_iterations):
        if active.size == 0:
            break
        # An exact fit has a gradient at rounding level: nothing left to do.
        done = np.abs(g).max(axis=0) <= _GTOL
        # Marquardt's scaling: damp each parameter relative to its own curvature, since the
        # Δ columns of J are ~30x the δL column (1/d against 1).
        # A parameter without curvature (δL of a rotation-only frame: rotation does not depend on
        # it, so its column of J and its gradient are 0) gets a unit damping: its step is then 0.
        D = mu * A[diag, diag] + (A[diag, diag] == 0.0)
        A_damped = A.copy()
        A_damped[diag, diag] += D
        h = _solve_spd(A_damped, -g)
        step_small = np.sqrt(np.einsum("jn,jn->n", h, h)) <= xtol * (
            np.sqrt(np.einsum("jn,jn->n", xa, xa)) + xtol
        )
        x_new = xa + h
        r_new, J_new = prob.evaluate(x_new, active, True)
        F_new = 0.5 * np.einsum("en,en->n", r_new, r_new)
        predicted = 0.5 * np.einsum("jn,jn->n", h, D * h - g)
        with np.errstate(divide="ignore", invalid="ignore"):
            gain = (F - F_new) / predicted
        accept = (gain > 0) & np.isfinite(F_new) & ~done
        iterations[active] += 1
        # Most steps are accepted: keep the new arrays and copy back only the rejected frames.
        rejected = np.flatnonzero(~accept)
        if rejected.size:
            x_new[:, rejected] = xa[:, rejected]
            F_new[rejected] = F[rejected]
            r_new[:, rejected] = r[:, rejected]
            J_new[:, :, rejected] = J[:, :, rejected]
        xa, F, r, J = x_new, F_new, r_new, J_new
        A, g = _normal_equations(J, r)
        factor = np.maximum(1.0 / 3.0, 1.0 - (2.0 * np.where(accept, gain, 0.5) - 1.0) ** 3)
        mu = np.where(accept, mu * factor, mu * nu)
        nu = np.where(accept, 2.0, 2.0 * nu)
        finished = done | step_small
        if np.any(finished):
            x[:, active[finished]] = xa[:, finished]
            converged[active[finished]] = True
            keep = ~finished
            active, F, mu, nu = active[keep], F[keep], mu[keep], nu[keep]
            xa, r, J, A, g = xa[:, keep], r[:, keep], J[:, :, keep], A[:, :, keep], g[:, keep]
    x[:, active] = xa
    return x.T.copy(), converged, iterations


def _scipy_frame(
    prob: _SegmentProblem, k: int, start: FloatArray, xtol: float, max_iterations: int
) -> tuple[FloatArray, bool, int]:
    """MINPACK LM on frame ``k`` from ``start``: (x, converged, residual evaluations)."""
    idx = np.array([k])
    eps = float(np.finfo(float).eps)

    def fun(v: FloatArray) -> FloatArray:
        return prob.residual(v[None, :], idx, False)[0][0]

    def jac(v: FloatArray) -> FloatArray:
        return prob.residual(v[None, :], idx, True)[1][0]

    start = start.copy()
    if prob.n_params == 3 and prob.w_t[k] == 0.0:
        start[2] = 0.0  # rotation only: δL is not measured and stays at its nominal 0
    if np.abs(start).max() < 1e-12:
        # MINPACK's first trust region is 100 ‖x0‖ (100 only when x0 = 0): a start at
        # rounding level (a straight frame's fit) would stop it at once on the step test.
        start[:] = 0.0
    # xtol is the same relative-step test as the batched path's; ftol and gtol at machine
    # epsilon leave it in charge.
    sol = least_squares(
        fun, start, jac=jac, method="lm", xtol=xtol, ftol=eps, gtol=eps, max_nfev=max_iterations * 10
    )
    return sol.x, bool(sol.status > 0), int(sol.nfev)


def _fit_scipy(
    prob: _SegmentProblem, valid: NDArray[np.bool_], xtol: float, max_iterations: int
) -> tuple[FloatArray, NDArray[np.bool_], NDArray[np.int64]]:
    """One frame at a time with MINPACK LM, warm started from the previous tracked frame."""
    n = valid.shape[0]
    x = np.full((n, prob.n_params), np.nan)
    converged = np.zeros(n, dtype=bool)
    nfev = np.zeros(n, dtype=np.int64)
    x_prev = np.zeros(prob.n_params)  # the trial starts with the robot straight (DESIGN.md 4)
    for k in np.flatnonzero(valid):
        x[k], converged[k], nfev[k] = _scipy_frame(prob, int(k), x_prev, xtol, max_iterations)
        x_prev = x[k]
    return x, converged, nfev


def _check_inputs(
    T_S0_C: ArrayLike, robot: Robot, lambda_R: float | Sequence[float], method: str
) -> tuple[FloatArray, tuple[float, ...]]:
    if not isinstance(robot, Robot):
        raise ArgumentError(f"robot: expected a softpipe.kinematics.Robot, found {type(robot).__name__}")
    T = np.asarray(T_S0_C, dtype=np.float64)
    if T.ndim != 4 or T.shape[1:] != (robot.n_cameras, 4, 4):
        raise ArgumentError(
            f"T_S0_C: expected shape (N, {robot.n_cameras}, 4, 4) (frames, cameras of the robot), "
            f"found {T.shape}"
        )
    if np.any(np.isinf(T)):
        raise ArgumentError("T_S0_C: found inf values; expected finite poses, or NaN for untracked frames")
    values: list[object] = (
        list(lambda_R)
        if isinstance(lambda_R, Sequence) and not isinstance(lambda_R, str)
        else [lambda_R] * robot.n_segments
    )
    if len(values) != robot.n_segments:
        raise ArgumentError(
            f"lambda_R: expected one number or one per segment ({robot.n_segments}), found {len(values)}"
        )
    lams = []
    for value in values:
        try:
            lam = float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError) as err:
            raise ArgumentError(f"lambda_R: expected a number >= 0, found {value!r}") from err
        if not math.isfinite(lam) or lam < 0:
            raise ArgumentError(f"lambda_R: expected a finite number >= 0, found {value!r}")
        lams.append(lam)
    if method not in ("batched", "scipy"):
        raise ArgumentError(f"method: found {method!r}, expected 'batched' or 'scipy'")
    return T, tuple(lams)


def project(
    T_S0_C: ArrayLike,
    robot: Robot,
    lambda_R: float | Sequence[float] = 0.4,
    method: Method = "batched",
    *,
    max_iterations: int = 100,
    xtol: float = 1e-10,
    max_bend_rad: float | None = math.pi,
) -> ProjectionResult:
    """Fit the PCC configuration to measured camera poses, frame by frame (Algorithm 1).

    ``T_S0_C`` (N, nC, 4, 4): measured poses of the robot's cameras (in ``robot.cameras`` order)
    in S0, m. A pose holding NaN in its rotation marks an untracked frame: that segment and every
    segment distal to it get NaN q and ``converged=False`` for that frame. A pose with a finite
    rotation and NaN translation is fitted on its rotation alone (module doc). ``lambda_R``
    weighs the rotation residual (eq. 6): one number for every segment, or one per segment
    (base to tip). ``xtol`` is the relative step tolerance of both
    solvers: a frame stops when its LM step is below ``xtol (‖q‖ + xtol)`` (MINPACK's test).
    ``max_iterations`` bounds the LM iterations per frame (scipy: 10x as many residual
    evaluations). ``max_bend_rad`` bounds each segment's bending angle θ = |Δ| / d (None: no
    bound; see :func:`_within_bend`).

    Raises ProjectionError when a segment has no camera or several; ArgumentError on a wrong
    shape, inf values, poses that are not rigid transforms, or bad options.
    """
    T, lams = _check_inputs(T_S0_C, robot, lambda_R, method)
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) or max_iterations < 1:
        raise ArgumentError(f"max_iterations: expected an int >= 1, found {max_iterations!r}")
    if not (isinstance(xtol, int | float) and float(np.finfo(float).eps) <= xtol < 1):
        # MINPACK refuses tolerances below machine epsilon.
        raise ArgumentError(f"xtol: expected a number in [2.2e-16, 1), found {xtol!r}")
    if max_bend_rad is not None and not (
        isinstance(max_bend_rad, int | float) and 0 < max_bend_rad <= 2 * math.pi
    ):
        raise ArgumentError(f"max_bend_rad: expected a number in (0, 2π] or None, found {max_bend_rad!r}")
    cams = segment_cameras(robot)
    N, nS = T.shape[0], robot.n_segments
    # A camera counts as measured when its rotation (and last row) is finite; a NaN translation
    # makes it a rotation-only measurement.
    tracked: NDArray[np.bool_] = np.all(np.isfinite(T[:, :, :3, :3]), axis=(2, 3)) & np.all(
        np.isfinite(T[:, :, 3, :]), axis=2
    )
    has_t: NDArray[np.bool_] = tracked & np.all(np.isfinite(T[:, :, :3, 3]), axis=2)  # (N, nC)
    if np.any(tracked):
        checked = T[tracked].copy()
        checked[..., :3, 3] = np.nan_to_num(checked[..., :3, 3])
        check_transform("T_S0_C (tracked frames)", checked)

    q = np.full((N, nS, 3), np.nan)
    converged = np.zeros((N, nS), dtype=bool)
    iterations = np.zeros((N, nS), dtype=np.int64)
    bend_bounded = np.zeros((N, nS), dtype=bool)
    f_t = np.full((N, nS), np.nan)
    f_R = np.full((N, nS), np.nan)
    valid = np.ones(N, dtype=bool)
    T_S0_base = np.broadcast_to(np.eye(4), (N, 4, 4)).copy()  # T_S0_S(i-1) from the fitted q̂
    for i, seg in enumerate(robot.segments):
        cam = robot.cameras[cams[i]]
        lam = lams[i]
        valid = valid & tracked[:, cams[i]]
        target = np.full((N, 4, 4), np.nan)
        # eq. (5) with inverse transforms: the measured camera pose in segment i's base frame.
        target[valid] = invert_transform(T_S0_base[valid]) @ T[valid, cams[i]]
        prob = _SegmentProblem(seg, cam, target, lam)
        idx = np.flatnonzero(valid)
        x = np.full((N, prob.n_params), np.nan)
        if method == "batched":
            if idx.size:
                x0, bend_bounded[idx, i] = _initial_guess(
                    _SegmentProblem(seg, cam, target[idx], lam), target[idx], max_bend_rad
                )
                batch = _BatchProblem(seg, cam, target[idx], lam)
                x[idx], converged[idx, i], iterations[idx, i] = _lm_batched(batch, x0, max_iterations, xtol)
        else:
            x, converged[:, i], iterations[:, i] = _fit_scipy(prob, valid, xtol, max_iterations)
        if max_bend_rad is not None and idx.size:
            refit = functools.partial(
                _refit, seg, cam, target, lam, method, max_bend_rad, max_iterations, xtol
            )
            bend_bounded[_within_bend(x, converged[:, i], prob, idx, max_bend_rad, refit), i] = True
        _fold_rotation_only(x, prob, np.flatnonzero(valid & ~has_t[:, cams[i]]))
        q[:, i, : prob.n_params] = x
        q[valid, i, prob.n_params :] = 0.0
        if idx.size:
            r = prob.residual(x[idx], idx, False)[0]
            f_t[idx, i] = np.where(has_t[idx, cams[i]], np.linalg.norm(r[:, :3], axis=1), np.nan)
            # Not r[3:] / λ, which fails for λ_R = 0.
            f_R[idx, i] = np.linalg.norm(prob.rotation_residual(x[idx], idx), axis=1)
            T_S0_base[idx] = (
                T_S0_base[idx] @ _arc_transform(q[idx, i], seg.length_m, seg.delta_radius_m, 1.0, False)[0]
            )
    rotation_only = np.isfinite(f_R) & ~np.isfinite(f_t)
    cost = np.where(rotation_only, 0.0, f_t) + np.asarray(lams) * f_R
    return ProjectionResult(
        q=q,
        cost=cost,
        f_t=f_t,
        f_R=f_R,
        rotation_only=rotation_only,
        converged=converged,
        iterations=iterations,
        T_S0_C_projected=_projected_poses(q, robot),
        method=method,
        lambda_R=lams,
        bend_bounded=bend_bounded,
    )


def _projected_poses(q: FloatArray, robot: Robot) -> FloatArray:
    """``T_S0_C`` (N, nC, 4, 4) from fitted q (N, nS, 3); NaN for frames whose chain is NaN."""
    N = q.shape[0]
    out = np.full((N, robot.n_cameras, 4, 4), np.nan)
    ok = np.all(np.isfinite(q), axis=2)  # (N, nS); untracked segments propagate distally
    qz = np.where(np.isfinite(q), q, 0.0)
    tips = _chain(qz, robot)
    for k, cam in enumerate(robot.cameras):
        seg = robot.segments[cam.segment]
        base = np.eye(4) if cam.segment == 0 else tips[:, cam.segment - 1]
        T = _arc_transform(
            qz[:, cam.segment], seg.length_m, seg.delta_radius_m, cam.arc_length_m / seg.length_m, False
        )[0]
        pose = base @ T @ cam.T_mount
        rows = np.all(ok[:, : cam.segment + 1], axis=1)
        out[rows, k] = pose[rows]
    return out
