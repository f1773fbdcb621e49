"""Camera-to-motion-capture clock offset from rotation rates.

The camera and the motion-capture system run on different clocks. Both see the same motion: the
camera's rotation rate (from image motion, :mod:`softpipe.visual_rate`) and its rigid body's
rotation rate (from mocap poses, :func:`rotation_rate_from_poses`) are the same signal shifted in
time. Convention (docs/conventions.md): ``t_mocap = t_camera + offset_s``, so
``rate_cam(t) ≈ rate_ref(t + offset_s)``.

:func:`estimate_offset` resamples both magnitudes onto one fine grid, smooths the reference over
one camera frame interval (the camera's rate is a per-frame average), computes the normalised
(Pearson) cross-correlation at every lag with enough overlap (masked FFT correlation, so gaps in
either signal are left out rather than zero-filled), takes the highest peak and refines it
continuously between grid points. Its confidence compares the peak with the next-highest local
maximum outside the peak's lobe. A signal with too little rotation, or a peak too low or too
ambiguous, is refused with :class:`~softpipe.errors.SyncError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from scipy import signal
from scipy.optimize import minimize_scalar

from softpipe.errors import ArgumentError, SyncError
from softpipe.geometry import FloatArray, rotation_angle
from softpipe.interpolate import IntArray, as_time_ns

_WHAT_TO_DO = "set sync.offset_s in trial.yaml, or record a motion with more rotation"


@dataclass(frozen=True)
class SyncResult:
    """An estimated clock offset ``t_mocap = t_camera + offset_s`` and how sure it is.

    ``lags_s`` / ``correlation`` are the cross-correlation curve over the searched lags (candidate
    offsets, s, and Pearson r); ``confidence`` in [0, 1] is ``peak - max(second peak, 0)``.
    """

    offset_s: float
    confidence: float
    lags_s: FloatArray = field(repr=False)
    correlation: FloatArray = field(repr=False)
    peak_correlation: float = 0.0
    second_peak_correlation: float = 0.0
    second_peak_offset_s: float | None = None
    overlap_s: float = 0.0


def rotation_rate_from_poses(t_ns: ArrayLike, R: ArrayLike, step: int = 1) -> tuple[IntArray, FloatArray]:
    """Rotation-rate magnitude between orientations ``step`` samples apart.

    Args:
        t_ns: (N,) int64 sample times, ns, strictly increasing.
        R: (N, 3, 3) rotation matrices (any fixed reference frame); NaN rows mark invalid samples.
        step: samples between the two ends of each interval (>= 1). A longer interval averages the
            rate over more time, and divides the orientation noise by a longer time: use the same
            span as the camera's rate (see :func:`softpipe.visual_rate.rotation_rate_from_frames`).

    Returns:
        ``(t_mid_ns (N-step,), rate_rad_s (N-step,))``: the angle of ``R_i^T R_{i+step}`` over the
        interval's duration, at the interval's midpoint; NaN where either end is invalid.
    """
    t = as_time_ns("t_ns", t_ns)
    Rm = np.asarray(R, dtype=np.float64)
    if Rm.shape != (t.size, 3, 3):
        raise ArgumentError(f"R: expected shape ({t.size}, 3, 3) to match t_ns, found {Rm.shape}")
    if not isinstance(step, int | np.integer) or step < 1:
        raise ArgumentError(f"step: expected an integer >= 1, found {step!r}")
    if np.any(np.diff(t) <= 0):
        raise ArgumentError("t_ns: expected strictly increasing times")
    if t.size <= step:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    dt = t[step:] - t[:-step]
    rel = np.einsum("nji,njk->nik", Rm[:-step], Rm[step:])
    rate = rotation_angle(rel) / (dt * 1e-9)
    return t[:-step] + dt // 2, rate


def _to_grid(t_ns: IntArray, x: FloatArray, t0_ns: int, n: int, dt_s: float, max_gap_s: float) -> FloatArray:
    """Linear resampling of (t, x) at t0 + k dt, NaN outside the samples or across gaps > max_gap."""
    ok = np.isfinite(x)
    ts, xs = (t_ns[ok] - t0_ns) * 1e-9, x[ok]
    g = np.arange(n) * dt_s
    out = np.full(n, np.nan)
    if ts.size < 2:
        return out
    inside = (g >= ts[0]) & (g <= ts[-1])
    out[inside] = np.interp(g[inside], ts, xs)
    j = np.clip(np.searchsorted(ts, g, side="right"), 1, ts.size - 1)
    out[(ts[j] - ts[j - 1]) > max_gap_s] = np.nan
    return out


def _box_smooth(x: FloatArray, width: int) -> FloatArray:
    """NaN-aware centred moving average over ``width`` samples (odd)."""
    if width <= 1:
        return x
    m = np.isfinite(x)
    k = np.ones(width)
    num = np.convolve(np.where(m, x, 0.0), k, mode="same")
    den = np.convolve(m.astype(np.float64), k, mode="same")
    out = np.full_like(x, np.nan)
    full = den >= 0.5 * width
    out[full] = num[full] / den[full]
    out[~m] = np.nan
    return out


def _masked_ncc(x: FloatArray, y: FloatArray) -> tuple[IntArray, FloatArray, FloatArray]:
    """Pearson correlation of x[k] with y[k + s] for every integer shift s, over samples finite in both.

    Returns ``(shifts, r, overlap_count)``. Computed with FFT correlations of the masked sums
    (count, sums, sums of squares, cross sum), which is the standard masked normalised
    cross-correlation; a per-lag loop would be O(n^2).
    """
    mx, my = np.isfinite(x), np.isfinite(y)
    xz, yz = np.where(mx, x, 0.0), np.where(my, y, 0.0)
    fx, fy = mx.astype(np.float64), my.astype(np.float64)

    def corr(a: FloatArray, b: FloatArray) -> FloatArray:
        return np.asarray(signal.correlate(a, b, mode="full", method="fft"))

    n = corr(fy, fx)
    sx, sy = corr(fy, xz), corr(yz, fx)
    sxx, syy = corr(fy, xz * xz), corr(yz * yz, fx)
    sxy = corr(yz, xz)
    shifts = signal.correlation_lags(y.size, x.size, mode="full").astype(np.int64)
    n_safe = np.maximum(np.round(n), 1.0)
    cov = sxy - sx * sy / n_safe
    vx = sxx - sx * sx / n_safe
    vy = syy - sy * sy / n_safe
    den = np.sqrt(np.clip(vx, 0, None) * np.clip(vy, 0, None))
    r = np.where(den > 1e-12 * n_safe, cov / np.where(den > 0, den, 1.0), np.nan)
    return shifts, np.clip(r, -1.0, 1.0), np.round(n)


def _pearson(a: FloatArray, b: FloatArray) -> float:
    m = np.isfinite(a) & np.isfinite(b)
    if m.sum() < 3:
        return -1.0
    a, b = a[m] - a[m].mean(), b[m] - b[m].mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else -1.0


def estimate_offset(
    t_cam_ns: ArrayLike,
    rate_cam: ArrayLike,
    t_ref_ns: ArrayLike,
    rate_ref: ArrayLike,
    max_offset_s: float | None = None,
    *,
    center_s: float = 0.0,
    grid_s: float = 0.002,
    ref_window_s: float | None = None,
    min_overlap: float = 0.5,
    min_rate_std_rad_s: float = 0.05,
    min_peak_correlation: float = 0.5,
    min_confidence: float = 0.1,
) -> SyncResult:
    """Clock offset ``t_mocap = t_camera + offset_s`` that best aligns two rotation-rate signals.

    Args:
        t_cam_ns, rate_cam: (N,) camera-clock times (int64 ns) and rotation-rate magnitudes (rad/s),
            e.g. from :func:`softpipe.visual_rate.rotation_rate_from_frames`; NaN rates are gaps.
        t_ref_ns, rate_ref: (M,) motion-capture-clock times and rates of the camera's rigid body.
        max_offset_s: search offsets within ``center_s ± max_offset_s``; None searches every offset
            at which the signals overlap enough.
        center_s: centre of the search window, s.
        grid_s: step of the common resampling grid, s (the peak is refined between steps).
        ref_window_s: the time span each reference rate already averages over, s (None: one reference
            sample interval). The reference is box-averaged over the rest of a camera frame interval.
        min_overlap: least overlap at a candidate offset, as a fraction of the shorter signal's
            valid duration; short overlaps give spurious high correlations.
        min_rate_std_rad_s: refuse when either signal varies less than this (too little rotation).
        min_peak_correlation, min_confidence: refuse a peak lower / less distinct than these.

    Raises:
        SyncError: too little rotation, no overlap, or a weak or ambiguous peak; the message says
            what to do.
    """
    tc, tr = as_time_ns("t_cam_ns", t_cam_ns), as_time_ns("t_ref_ns", t_ref_ns)
    xc, xr = np.asarray(rate_cam, dtype=np.float64), np.asarray(rate_ref, dtype=np.float64)
    if xc.shape != tc.shape or xr.shape != tr.shape:
        raise ArgumentError(
            f"rate_cam / rate_ref: expected shapes {tc.shape} / {tr.shape} to match their times, "
            f"found {xc.shape} / {xr.shape}"
        )
    for name, t in (("t_cam_ns", tc), ("t_ref_ns", tr)):
        if t.size < 3 or np.any(np.diff(t) <= 0):
            raise ArgumentError(f"{name}: expected at least 3 strictly increasing times, found {t.size}")
    if not (np.isfinite(grid_s) and grid_s > 0):
        raise ArgumentError(f"grid_s: expected a positive step in seconds, found {grid_s}")
    if max_offset_s is not None and not (np.isfinite(max_offset_s) and max_offset_s >= 0):
        raise ArgumentError(
            f"max_offset_s: expected a non-negative number of seconds or None, found {max_offset_s}"
        )

    for name, x in (("camera", xc), ("motion-capture", xr)):
        finite = x[np.isfinite(x)]
        spread = float(np.std(finite)) if finite.size > 2 else 0.0
        if spread < min_rate_std_rad_s:
            raise SyncError(
                f"sync: the {name} rotation rate varies by {spread:.3g} rad/s (std), expected at least "
                f"{min_rate_std_rad_s:g} rad/s to find the clock offset; {_WHAT_TO_DO}"
            )

    dt_cam = float(np.median(np.diff(tc))) * 1e-9
    dt_ref = float(np.median(np.diff(tr))) * 1e-9
    # Keep the FFT a manageable size on hour-long recordings.
    span_s = max(tc[-1] - tc[0], tr[-1] - tr[0]) * 1e-9
    grid = max(grid_s, span_s / 2**21)
    nc = int((tc[-1] - tc[0]) * 1e-9 / grid) + 1
    nr = int((tr[-1] - tr[0]) * 1e-9 / grid) + 1
    # Bridge single dropped samples, not real gaps.
    gc = _to_grid(tc, xc, int(tc[0]), nc, grid, 2.5 * dt_cam)
    gr = _to_grid(tr, xr, int(tr[0]), nr, grid, 2.5 * dt_ref)
    # The camera's rate averages over one frame interval; average the reference over the same span.
    ref_span = dt_ref if ref_window_s is None else ref_window_s
    width = round(max(dt_cam - ref_span, 0.0) / grid) | 1
    gr = _box_smooth(gr, width)

    shifts, r, count = _masked_ncc(gc, gr)
    # Shift s pairs camera grid k (time tc0 + k g) with reference grid k + s (time tr0 + (k + s) g).
    lags = shifts * grid + (tr[0] - tc[0]) * 1e-9
    need = min_overlap * min(np.isfinite(gc).sum(), np.isfinite(gr).sum())
    keep = (count >= max(need, 3)) & np.isfinite(r)
    if max_offset_s is not None:
        keep &= np.abs(lags - center_s) <= max_offset_s + 0.5 * grid
    if not np.any(keep):
        window = "any offset" if max_offset_s is None else f"offsets {center_s:g} ± {max_offset_s:g} s"
        raise SyncError(
            f"sync: the camera and motion-capture recordings do not overlap by {min_overlap:.0%} at {window} "
            f"(camera {tc[0] * 1e-9:.3f}..{tc[-1] * 1e-9:.3f} s, mocap {tr[0] * 1e-9:.3f}.."
            f"{tr[-1] * 1e-9:.3f} s); {_WHAT_TO_DO}"
        )
    lags_k, r_k, count_k = lags[keep], r[keep], count[keep]
    i = int(np.argmax(r_k))
    peak = float(r_k[i])

    # Continuous refinement on the camera's own samples (not its grid copy): the reference, smooth on
    # its fine grid, is read at t_cam + lag. Correlating two resampled grids instead would favour lags
    # on grid points (interpolation changes the noise at fractional shifts).
    t_grid_r = tr[0] * 1e-9 + np.arange(nr) * grid
    ok_r = np.isfinite(gr)
    ok_c = np.isfinite(xc)
    t_c_s = (tc[ok_c] - tc[0]) * 1e-9  # relative seconds keep precision on epoch clocks
    x_c = xc[ok_c]
    t_r_rel = t_grid_r[ok_r] - tc[0] * 1e-9
    g_r = gr[ok_r]

    def neg_corr(lag: float) -> float:
        y = np.interp(t_c_s + lag, t_r_rel, g_r, left=np.nan, right=np.nan)
        return -_pearson(x_c, y)

    lo, hi = lags_k[max(i - 2, 0)], lags_k[min(i + 2, lags_k.size - 1)]
    offset, peak_ref = float(lags_k[i]), -neg_corr(float(lags_k[i]))
    if hi > lo:
        res = minimize_scalar(neg_corr, bounds=(lo, hi), method="bounded", options={"xatol": 1e-5})
        if -float(res.fun) >= peak_ref:
            offset, peak_ref = float(res.x), -float(res.fun)

    # Second peak: the highest local maximum outside the main lobe (where r stays above half the peak).
    left = i
    while left > 0 and r_k[left - 1] > 0.5 * peak:
        left -= 1
    right = i
    while right < r_k.size - 1 and r_k[right + 1] > 0.5 * peak:
        right += 1
    is_max = np.zeros(r_k.size, dtype=bool)
    if r_k.size >= 3:
        is_max[1:-1] = (r_k[1:-1] >= r_k[:-2]) & (r_k[1:-1] >= r_k[2:])
    is_max[left : right + 1] = False
    if np.any(is_max):
        j = int(np.flatnonzero(is_max)[np.argmax(r_k[is_max])])
        second, second_lag = float(r_k[j]), float(lags_k[j])
    else:
        second, second_lag = 0.0, None
    confidence = float(np.clip(peak_ref - max(second, 0.0), 0.0, 1.0))
    result = SyncResult(
        offset_s=offset,
        confidence=confidence,
        lags_s=lags_k,
        correlation=r_k,
        peak_correlation=peak_ref,
        second_peak_correlation=second,
        second_peak_offset_s=second_lag,
        overlap_s=float(count_k[i]) * grid,
    )
    if peak_ref < min_peak_correlation:
        raise SyncError(
            f"sync: best rotation-rate correlation is {peak_ref:.2f} at offset {offset:.4f} s, expected at "
            f"least {min_peak_correlation:g}; {_WHAT_TO_DO}"
        )
    if confidence < min_confidence:
        at = f" at {second_lag:.4f} s" if second_lag is not None else ""
        raise SyncError(
            f"sync: ambiguous offset: peak r = {peak_ref:.2f} at {offset:.4f} s and r = {second:.2f}{at} "
            f"(confidence {confidence:.2f} < {min_confidence:g}); narrow the search "
            f"(ingest.sync_max_offset_s), {_WHAT_TO_DO}"
        )
    return result


__all__ = ["SyncResult", "estimate_offset", "rotation_rate_from_poses"]
