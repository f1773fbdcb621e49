"""Rotation-only visual odometry (softpipe.slam.rotation) against known rotations."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError
from softpipe.geometry import rotation_angle
from softpipe.slam.rotation import (
    bridge_rotations,
    fill_short_gaps,
    fuse_rotations,
    kabsch_rotation,
    refine_on_baselines,
    relative_rotations,
)

W, H = 320, 240
K = np.array([[260.0, 0.0, 160.0], [0.0, 260.0, 120.0], [0.0, 0.0, 1.0]])


def texture(seed: int = 0) -> np.ndarray:
    """A wide, corner-rich image: blurred noise plus random rectangles, 3x the view in each direction."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 255, (3 * H, 3 * W)).astype(np.uint8), (0, 0), 2.0)
    for _ in range(300):
        x, y = int(rng.integers(0, 3 * W - 20)), int(rng.integers(0, 3 * H - 20))
        w, h = (int(v) for v in rng.integers(5, 40, 2))
        cv2.rectangle(img, (x, y), (x + w, y + h), int(rng.integers(0, 255)), -1)
    return np.asarray(img)


def view(tex: np.ndarray, R_C_ref: np.ndarray) -> np.ndarray:
    """The image of a camera turned by R_C_ref from a reference camera that sees ``tex`` (a plane at
    infinity: pure rotation, exactly the homography K R K^-1)."""
    K_tex = K.copy()
    K_tex[0, 2] += W
    K_tex[1, 2] += H  # the reference view is the centre of the texture
    Hmat = K @ R_C_ref @ np.linalg.inv(K_tex)
    return np.asarray(cv2.warpPerspective(tex, Hmat, (W, H), flags=cv2.INTER_LINEAR))


def turning_sequence(n: int, seed: int = 1) -> np.ndarray:
    """(n, 3, 3) R_C_ref of a camera turning smoothly, up to ~0.3 rad, about all three axes."""
    t = np.linspace(0.0, 1.0, n)
    rotvec = np.stack([0.25 * np.sin(2 * np.pi * t), 0.2 * np.sin(np.pi * t), 0.15 * t], axis=1)
    return np.asarray(Rotation.from_rotvec(rotvec).as_matrix())


def test_kabsch_recovers_a_rotation() -> None:
    rng = np.random.default_rng(0)
    R = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix()
    a = rng.normal(size=(50, 3))
    b = a @ R.T
    np.testing.assert_allclose(kabsch_rotation(a, b), R, atol=1e-12)
    # A reflection is never returned, even for points that would prefer one.
    assert np.linalg.det(kabsch_rotation(a, -b)) == pytest.approx(1.0)


@pytest.mark.parametrize("pair_model", ["rotation", "essential"])
def test_relative_rotations_match_the_warps(pair_model: str) -> None:
    tex = texture()
    R_seq = turning_sequence(12)
    frames = [view(tex, R) for R in R_seq]
    rel = relative_rotations(frames, K, np.zeros(5), pair_model=pair_model)
    assert np.isnan(rel.R[0]).all() and rel.inliers[0] == 0
    assert rel.measured[1:].all() and (rel.inliers[1:] >= 50).all()
    truth = np.einsum("nij,nkj->nik", R_seq[1:], R_seq[:-1])  # R_{C_k C_{k-1}} = R_k R_{k-1}^T
    err = rotation_angle(np.einsum("nji,njk->nik", rel.R[1:], truth))
    # Sub-pixel tracking at f = 260 px: well below a milliradian per pair. Without translation the
    # essential matrix is degenerate and its rotation noisier (still within 3 mrad).
    assert np.median(err) < 1e-3
    assert err.max() < (1e-3 if pair_model == "rotation" else 3e-3)
    assert np.nanmax(rel.residual_rad[1:]) < (2e-3 if pair_model == "rotation" else 3e-3)


def two_plane_view(tex: np.ndarray, R_C_ref: np.ndarray, c_ref: np.ndarray, near_m: float) -> np.ndarray:
    """A camera at ``c_ref`` (reference frame, m) turned by R_C_ref: the left half of the image sees
    the texture as a wall ``near_m`` in front of the reference camera, the right half at infinity."""
    K_tex = K.copy()
    K_tex[0, 2] += W
    K_tex[1, 2] += H
    t = -R_C_ref @ c_ref
    n = np.array([0.0, 0.0, 1.0])
    near = K @ (R_C_ref + np.outer(t, n) / near_m) @ np.linalg.inv(K_tex)
    far = K @ R_C_ref @ np.linalg.inv(K_tex)
    img = np.asarray(cv2.warpPerspective(tex, far, (W, H), flags=cv2.INTER_LINEAR))
    img[:, : W // 2] = cv2.warpPerspective(texture(7), near, (W, H), flags=cv2.INTER_LINEAR)[:, : W // 2]
    return img


def test_the_essential_model_separates_translation_from_rotation() -> None:
    # 1.5 cm a frame sideways past a wall 1 m away while turning: the rotation-only fit reads the
    # wall's parallax (~15 mrad) as rotation; the essential matrix's rotation does not.
    tex = texture()
    n = 10
    R_seq = Rotation.from_rotvec(0.3 * Rotation.from_matrix(turning_sequence(n)).as_rotvec()).as_matrix()
    c = np.stack([np.arange(n) * 0.015, np.zeros(n), np.zeros(n)], axis=1)
    frames = [two_plane_view(tex, R, ci, 1.0) for R, ci in zip(R_seq, c, strict=True)]
    truth = np.einsum("nij,nkj->nik", R_seq[1:], R_seq[:-1])
    errors = {}
    for pair_model in ("rotation", "essential"):
        rel = relative_rotations(frames, K, np.zeros(5), pair_model=pair_model)
        assert rel.measured[1:].all()
        errors[pair_model] = rotation_angle(np.einsum("nji,njk->nik", rel.R[1:], truth))
        assert rel.essential is not None
        assert rel.essential[1:].all() if pair_model == "essential" else not rel.essential.any()
    assert np.median(errors["rotation"]) > 3e-3
    assert np.median(errors["essential"]) < 0.25 * np.median(errors["rotation"])
    assert errors["essential"].max() < 2e-3


def test_a_turn_faster_than_the_pyramid_reaches_is_tracked_from_the_last_rotation() -> None:
    # Speeding up from 0.05 to 0.36 rad a frame (13 to 94 px of image motion at f = 260 px):
    # KLT started from zero motion loses the fast pairs; started where the last measured rotation
    # carries the corners, it measures them.
    rates = [0.05, 0.12, 0.2, 0.28, 0.36]
    axis = np.array([0.0, 1.0, 0.2]) / np.linalg.norm([0.0, 1.0, 0.2])
    R_seq = Rotation.from_rotvec(np.outer(np.r_[0.0, np.cumsum(rates)], axis)).as_matrix()
    rel = relative_rotations([view(texture(), R) for R in R_seq], K, np.zeros(5))
    assert rel.measured[1:].all()
    assert rel.predicted is not None and rel.predicted[1:].tolist() == [False, False, True, True, True]
    truth = np.einsum("nij,nkj->nik", R_seq[1:], R_seq[:-1])
    assert rotation_angle(np.einsum("nji,njk->nik", rel.R[1:], truth)).max() < 2e-3


def test_short_runs_of_unmeasured_pairs_are_filled_from_their_neighbours() -> None:
    # Turning about one axis with a steadily growing rate: the geodesic interpolation of the pairs
    # around a gap is the true rotation of the pairs inside it.
    axis = np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81])
    truth = Rotation.from_rotvec(np.outer(0.01 + 0.002 * np.arange(12), axis)).as_matrix()
    rel = truth.copy()
    rel[0] = np.nan  # no pair before the first frame
    rel[[3, 6, 7, 9, 10, 11]] = np.nan  # gaps of 1 and 2 pairs, and 3 at the end
    filled_R, filled = fill_short_gaps(rel)
    assert np.flatnonzero(filled).tolist() == [3, 6, 7]
    np.testing.assert_allclose(filled_R[[3, 6, 7]], truth[[3, 6, 7]], atol=1e-12)
    assert np.isnan(filled_R[[0, 9, 10, 11]]).all()
    assert not fill_short_gaps(rel, max_gap=1)[1][[6, 7]].any()  # a gap longer than allowed stays


def test_unmatched_pair_is_left_unmeasured() -> None:
    tex = texture()
    frames = [view(tex, np.eye(3)), np.zeros((H, W), np.uint8), view(tex, np.eye(3))]
    rel = relative_rotations(frames, K, np.zeros(5))
    assert not rel.measured[1] and not rel.measured[2] and rel.inliers[1] == 0


def test_relative_rotations_bad_input() -> None:
    with pytest.raises(ArgumentError, match="pair_model: expected 'rotation' or 'essential', found 'affine'"):
        relative_rotations([], K, np.zeros(5), pair_model="affine")
    with pytest.raises(ArgumentError, match="3x3 camera matrix"):
        relative_rotations([], np.eye(2), np.zeros(5))
    with pytest.raises(ArgumentError, match="grayscale"):
        relative_rotations([np.zeros((4, 4, 3), np.uint8)], K, np.zeros(5))


def chain(R_S0: np.ndarray) -> np.ndarray:
    """Exact relative rotations R[k] = R_{C_k C_{k-1}} of orientations R_S0_C (n, 3, 3)."""
    rel = np.full_like(R_S0, np.nan)
    rel[1:] = np.einsum("nji,njk->nik", R_S0[1:], R_S0[:-1])
    return rel


def test_bridge_fills_gaps_exactly_from_exact_steps() -> None:
    R_true = turning_sequence(40)
    anchors = np.full_like(R_true, np.nan)
    known = np.zeros(40, bool)
    known[[0, 1, 2, 20, 21, 39]] = True
    anchors[known] = R_true[known]
    R, bridged = bridge_rotations(anchors, chain(R_true))
    np.testing.assert_array_equal(bridged, ~known)
    np.testing.assert_allclose(R, R_true, atol=1e-12)
    np.testing.assert_array_equal(R[known], anchors[known])  # anchors untouched


def test_bridge_spreads_drift_between_anchors_and_stops_at_broken_steps() -> None:
    R_true = turning_sequence(30)
    rel = chain(R_true)
    # Every measured step is off by 2 mrad about x: the chain drifts 2 mrad a frame.
    bias = Rotation.from_rotvec([2e-3, 0.0, 0.0]).as_matrix()
    rel[1:] = bias @ rel[1:]
    anchors = np.full_like(R_true, np.nan)
    anchors[[0, 29]] = R_true[[0, 29]]
    R, bridged = bridge_rotations(anchors, rel)
    err = rotation_angle(np.einsum("nji,njk->nik", R, R_true))
    one_sided = 2e-3 * np.minimum(np.arange(30), 29 - np.arange(30))  # the better single chain
    assert bridged[1:29].all() and err.max() < 0.5 * 2e-3 * 29
    assert np.all(err[1:29] <= one_sided[1:29] + 1e-9)
    # A step that could not be measured cuts the chain: frames reachable from neither side stay NaN.
    rel[10] = np.nan
    anchors = np.full_like(R_true, np.nan)
    anchors[0] = R_true[0]
    R, bridged = bridge_rotations(anchors, rel)
    assert bridged[1:10].all() and not bridged[10:].any() and np.isnan(R[10:]).all()


def test_bridge_bad_shapes() -> None:
    with pytest.raises(ArgumentError, match=r"two \(N, 3, 3\) arrays"):
        bridge_rotations(np.zeros((3, 3, 3)), np.zeros((4, 3, 3)))


def _two_views(R: np.ndarray, t: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Bearings of 300 points 1-4 m in front of camera 1 (within 30 degrees of its axis) in camera 1
    and in camera 2, ``x2 = R x1 + t``, with 0.3 px of noise at f = 500 px."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(300, 3)) * [0.3, 0.25, 0.0] + [0.0, 0.0, 1.0]
    X = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(1.0, 4.0, (300, 1))
    X2 = X @ R.T + t

    def bearings(P: np.ndarray) -> np.ndarray:
        xy = P[:, :2] / P[:, 2:] + rng.normal(scale=0.3 / 500, size=(len(P), 2))
        b = np.concatenate([xy, np.ones((len(P), 1))], axis=1)
        return b / np.linalg.norm(b, axis=1, keepdims=True)

    return bearings(X), bearings(X2)


def test_refit_on_the_baseline_removes_the_parallax_read_as_rotation() -> None:
    """A tip camera's pair on a short robot: 40 mrad of turn, 3 mm sideways. The rotation-only fit
    reads the parallax as about a milliradian more turn; with the baseline's direction known (its
    length and sign do not matter) its error falls to a fifth (the noise's share along the baseline)."""
    R = Rotation.from_rotvec([0.0, -0.040, 0.002]).as_matrix()
    t = np.array([0.003, 0.0, 0.0002])
    a, b = _two_views(R, t)
    R_rot = kabsch_rotation(a, b)
    err_rot = rotation_angle(R_rot.T @ R)
    assert err_rot > 5e-4
    relative = np.stack([np.full((3, 3), np.nan), R_rot, R_rot, R_rot, R_rot])
    pairs = [None, (a.astype(np.float32), b.astype(np.float32))] + [(a, b)] * 3
    baselines = np.stack([np.full(3, np.nan), t, -5.0 * t, np.full(3, np.nan), 1e-5 * t])
    out, refined = refine_on_baselines(relative, pairs, baselines, 500.0)
    assert refined.tolist() == [False, True, True, False, False]
    for k in (1, 2):
        assert rotation_angle(out[k].T @ R) < 0.3 * err_rot
    np.testing.assert_array_equal(out[3:], relative[3:])  # unknown or too short a baseline: as measured
    assert np.isnan(out[0]).all()
    with pytest.raises(ArgumentError, match="expected \\(N, 3, 3\\), N and \\(N, 3\\)"):
        refine_on_baselines(relative, pairs[:2], baselines, 500.0)


def test_fused_gap_is_weighed_against_every_anchor_not_the_last() -> None:
    """SLAM tracked frames 0-29 with its rotation drifting to 20 mrad off as it lost the map, then
    frames 30-59 are bridged. Chained from the last anchor the gap carries its 20 mrad; weighed
    against all the anchors and the exact straight start, through odometry pairs good to 0.3 mrad,
    it comes to about a third of that (6-7 mrad)."""
    rng = np.random.default_rng(3)
    n = 60
    truth = Rotation.from_rotvec(
        np.stack([np.zeros(n), np.linspace(0.0, 1.2, n), 0.1 * np.linspace(0, 1, n)], 1)
    )
    R_true = truth.as_matrix()
    relative = np.full((n, 3, 3), np.nan)
    for k in range(1, n):
        noise = Rotation.from_rotvec(rng.normal(scale=3e-4, size=3)).as_matrix()
        relative[k] = R_true[k].T @ R_true[k - 1] @ noise
    anchors = np.full((n, 3, 3), np.nan)
    sigma = np.full(n, np.nan)
    for k in range(30):
        drift = Rotation.from_rotvec([0.0, 0.02 * (k / 29) ** 2, 0.0]).as_matrix()  # the loss nearing
        anchors[k] = R_true[k] @ drift
        sigma[k] = 0.01
    anchors[0], sigma[0] = R_true[0], 3e-4  # the straight start
    init, bridged = bridge_rotations(anchors, relative)
    assert bridged[30:].all() and not bridged[:30].any()
    fused = fuse_rotations(init, anchors, sigma, relative)

    def gap_error(R: np.ndarray) -> float:
        return float(np.mean(rotation_angle(np.einsum("nji,njk->nik", R[30:], R_true[30:]))))

    assert gap_error(init) > 0.018
    assert gap_error(fused) < gap_error(init) / 2.5
    # frames without a guess stay NaN; no anchor at all: the guess unchanged
    init_cut = init.copy()
    init_cut[45:] = np.nan
    assert np.isnan(fuse_rotations(init_cut, anchors, sigma, relative)[45:]).all()
    none = np.full(n, np.nan)
    np.testing.assert_array_equal(fuse_rotations(init, np.full_like(anchors, np.nan), none, relative), init)
    with pytest.raises(ArgumentError, match="expected \\(N, 3, 3\\), \\(N, 3, 3\\), \\(N,\\)"):
        fuse_rotations(init, anchors, sigma[:-1], relative)
