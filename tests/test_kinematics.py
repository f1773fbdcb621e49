"""PCC kinematics against independent computations: the backbone ODE, quadrature, finite differences."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation
from scipy.special import roots_legendre

from softpipe.errors import ArgumentError
from softpipe.geometry import skew
from softpipe.kinematics import (
    Camera,
    Robot,
    Segment,
    backbone,
    camera_poses,
    camera_transform,
    camera_transform_jacobian,
    chain_transforms,
    pcc_functions,
    segment_transform,
    segment_transform_jacobian,
)

L0, D = 0.11, 0.021


def ode_pose(q: np.ndarray, length_m: float, delta_radius_m: float, s_end: float | None = None) -> np.ndarray:
    """T(s) of a constant-curvature rod by integrating p' = R e3, R' = R [κ]x from the straight base.

    The body-frame curvature of the Delta parametrisation is κ = (-Δy, Δx, 0) / (d L), constant
    along the arc (a planar bend about the axis perpendicular to the bending direction).
    """
    L = length_m + q[2]
    kappa = np.array([-q[1], q[0], 0.0]) / (delta_radius_m * L)
    K = skew(kappa)

    def rhs(_s: float, y: np.ndarray) -> np.ndarray:
        R = y[3:].reshape(3, 3)
        return np.concatenate([R[:, 2], (R @ K).ravel()])

    y0 = np.concatenate([np.zeros(3), np.eye(3).ravel()])
    sol = solve_ivp(rhs, (0.0, L if s_end is None else s_end), y0, method="DOP853", rtol=1e-13, atol=1e-15)
    T = np.eye(4)
    T[:3, :3] = sol.y[3:, -1].reshape(3, 3)
    T[:3, 3] = sol.y[:3, -1]
    return T


def q_from_polar(theta: float, phi: float, dL: float, d: float = D) -> np.ndarray:
    return np.array([d * theta * math.cos(phi), d * theta * math.sin(phi), dL])


# Straight, near straight, moderate, beyond π and up to a full turn.
ODE_CASES = [
    q_from_polar(0.0, 0.0, 0.0),
    q_from_polar(1e-12, 0.3, 0.0),
    q_from_polar(1e-7, 2.0, 0.01),
    q_from_polar(1e-3, -1.0, -0.01),
    q_from_polar(0.4, 0.7, 0.02),
    q_from_polar(1.4999, 1.0, 0.0),
    q_from_polar(1.5001, 4.0, -0.02),
    q_from_polar(2.5, -2.5, 0.03),
    q_from_polar(math.pi, 0.1, 0.0),
    q_from_polar(4.5, 5.0, 0.01),
    q_from_polar(2 * math.pi, 1.1, 0.0),
]


@pytest.mark.parametrize("q", ODE_CASES, ids=lambda q: f"theta={math.hypot(q[0], q[1]) / D:.3g}")
def test_segment_transform_matches_backbone_ode(q: np.ndarray) -> None:
    T = segment_transform(q, L0, D)
    T_ref = ode_pose(q, L0, D)
    np.testing.assert_allclose(T[:3, :3], T_ref[:3, :3], atol=1e-11)
    np.testing.assert_allclose(T[:3, 3], T_ref[:3, 3], atol=1e-12)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_random_configurations_match_ode() -> None:
    rng = np.random.default_rng(7)
    q = np.column_stack([rng.normal(0, 0.03, 6), rng.normal(0, 0.03, 6), rng.uniform(-0.03, 0.05, 6)])
    T = segment_transform(q, 0.25, 0.015)
    assert T.shape == (6, 4, 4)
    for k in range(6):
        np.testing.assert_allclose(T[k], ode_pose(q[k], 0.25, 0.015), atol=1e-11)


def test_known_planar_bend() -> None:
    # A quarter circle in the x-z plane: radius ρ = L / θ, tip at (ρ, 0, ρ), tip z axis along +x.
    theta = math.pi / 2
    T = segment_transform(q_from_polar(theta, 0.0, 0.0), L0, D)
    rho = L0 / theta
    np.testing.assert_allclose(T[:3, 3], [rho, 0.0, rho], atol=1e-15)
    np.testing.assert_allclose(T[:3, :3], Rotation.from_rotvec([0, theta, 0]).as_matrix(), atol=1e-15)
    # Straight: pure elongation.
    np.testing.assert_allclose(segment_transform([0, 0, 0.02], L0, D)[:3, 3], [0, 0, L0 + 0.02], atol=0)


def integrand_cases() -> np.ndarray:
    return np.concatenate(
        [[0.0, 1e-30, 1e-16, 1e-8, 1e-4], np.linspace(0.01, (2 * math.pi) ** 2, 23), [2.25]]
    )


@pytest.mark.parametrize("u", integrand_cases())
def test_pcc_functions_against_quadrature(u: float) -> None:
    # f2 = ∫ cos(θt) dt, f1 = ∫ (1-t) cos(θt) dt over [0, 1]; d/du cos(θt) = -(t²/2) sinc(θt).
    # 40-point Gauss-Legendre is exact to rounding for these entire integrands with θ <= 2π.
    nodes, weights = roots_legendre(40)
    t = 0.5 * (nodes + 1.0)
    w = 0.5 * weights
    th = math.sqrt(u)
    cos, sinc = np.cos(th * t), np.sinc(th * t / math.pi)
    ref = [w @ ((1 - t) * cos), w @ cos, w @ (-0.5 * (1 - t) * t * t * sinc), w @ (-0.5 * t * t * sinc)]
    got = pcc_functions(np.array([u]))
    for g, r in zip(got, ref, strict=True):
        assert abs(g[0] - r) <= 2e-15 * max(1.0, abs(r)), (u, g[0], r)


def test_series_and_closed_branches_agree_at_the_switch() -> None:
    from softpipe.kinematics import _SERIES_U_MAX, _closed, _series

    u = np.linspace(0.8, 1.2, 401) * _SERIES_U_MAX
    for s, c in zip(_series(u), _closed(u), strict=True):
        np.testing.assert_allclose(s, c, rtol=3e-15, atol=0)
    # A batch straddling the switch takes each element's own branch.
    mixed = pcc_functions(np.array([0.5 * _SERIES_U_MAX, 2.0 * _SERIES_U_MAX]))
    np.testing.assert_allclose(
        [m[0] for m in mixed], [f[0] for f in _series(np.array([0.5 * _SERIES_U_MAX]))]
    )
    np.testing.assert_allclose(
        [m[1] for m in mixed], [f[0] for f in _closed(np.array([2.0 * _SERIES_U_MAX]))]
    )


def test_pose_and_jacobian_are_continuous_across_the_switch() -> None:
    from softpipe.kinematics import _SERIES_U_MAX

    theta_switch = math.sqrt(_SERIES_U_MAX)
    eps = 1e-12
    q = np.array([q_from_polar(theta_switch * (1 + s), 0.7, 0.01) for s in (-eps, 0.0, eps)])
    T, dT = segment_transform_jacobian(q, L0, D)
    # From the series branch (just below) to the closed forms (at and above) the change of T is its
    # derivative times the step: no jump beyond rounding.
    dq = q[2] - q[0]
    np.testing.assert_allclose(T[2] - T[0], np.einsum("jrc,j->rc", dT[1], dq), atol=2e-15)
    # The Jacobian changes by the same amount on both half-steps, one of which crosses the switch.
    np.testing.assert_allclose(dT[1] - dT[0], dT[2] - dT[1], atol=1e-13)


def test_pose_and_jacobian_are_continuous_through_straight() -> None:
    # Δ from 0 through 1e-12 ... 1e-3 along a fixed direction: no NaN, no jump.
    deltas = np.concatenate([[0.0], np.logspace(-14, -3, 45)])
    direction = np.array([0.6, -0.8])
    q = np.column_stack([deltas * direction[0], deltas * direction[1], np.full(deltas.size, 0.01)])
    T, dT = segment_transform_jacobian(q, L0, D)
    assert np.all(np.isfinite(T)) and np.all(np.isfinite(dT))
    # Lipschitz in Δ: successive differences bounded by (a bound on) the derivative times the step.
    step = np.diff(deltas)[:, None, None]
    assert np.all(np.abs(np.diff(T, axis=0)) <= 60.0 * step + 1e-16)
    assert np.all(np.abs(np.diff(dT, axis=0)) <= 3e3 * step[:, None] + 1e-14)
    # At Δ = 0: R = I, t = (0, 0, L); dR/dΔx = (e1 e3ᵀ - e3 e1ᵀ)/d, dt/dΔx = (L/(2d), 0, 0).
    _, dT0 = segment_transform_jacobian([0.0, 0.0, 0.01], L0, D)
    expected_R = np.zeros((3, 3))
    expected_R[0, 2], expected_R[2, 0] = 1 / D, -1 / D
    np.testing.assert_allclose(dT0[0, :3, :3], expected_R, atol=1e-15)
    np.testing.assert_allclose(dT0[0, :3, 3], [(L0 + 0.01) / (2 * D), 0, 0], atol=1e-15)
    np.testing.assert_allclose(dT0[2, :3, 3], [0, 0, 1], atol=0)


def central_difference(f: Callable[[np.ndarray], np.ndarray], q: np.ndarray, h: float = 1e-7) -> np.ndarray:
    out = []
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        out.append((f(q + e) - f(q - e)) / (2 * h))
    return np.stack(out, axis=-3)


JAC_CASES = [
    np.zeros(3),
    np.array([1e-9, -1e-9, 0.0]),
    np.array([1e-9, 0.0, 0.02]),
    q_from_polar(0.3, 1.0, 0.01),
    q_from_polar(1.5, -2.0, -0.01),
    q_from_polar(3.5, 0.5, 0.02),
    q_from_polar(6.0, 2.5, 0.0),
]


@pytest.mark.parametrize("q", JAC_CASES, ids=lambda q: f"theta={math.hypot(q[0], q[1]) / D:.3g}")
def test_segment_jacobian_matches_finite_differences(q: np.ndarray) -> None:
    T, dT = segment_transform_jacobian(q, L0, D)
    np.testing.assert_array_equal(T, segment_transform(q, L0, D))
    fd = central_difference(lambda x: segment_transform(x, L0, D), q)
    # Central differences with h = 1e-7: truncation ~h² |T'''| ~ 1e-9, rounding ~1e-9.
    np.testing.assert_allclose(dT, fd, atol=2e-8 * max(1.0, np.abs(dT).max()))


def mount(rng: np.random.Generator) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
    M[:3, 3] = rng.normal(0, 0.01, 3)
    return M


def three_segment_robot(seed: int = 0) -> Robot:
    rng = np.random.default_rng(seed)
    segs = (Segment("a", 0.11, 0.021), Segment("b", 0.15, 0.018), Segment("c", 0.09, 0.015, extensible=False))
    cams = (
        Camera("ca", 0, 0.07, mount(rng)),
        Camera("cb", 1, 0.15, mount(rng)),
        Camera("cc", 2, 0.05, mount(rng)),
    )
    return Robot(segs, cams)


@pytest.mark.parametrize("q", JAC_CASES[:5], ids=lambda q: f"theta={math.hypot(q[0], q[1]) / D:.3g}")
def test_camera_jacobian_matches_finite_differences(q: np.ndarray) -> None:
    robot = three_segment_robot()
    for k in range(3):
        T, dT = camera_transform_jacobian(q, robot, k)
        np.testing.assert_allclose(T, camera_transform(q, robot, k), atol=1e-15)
        fd = central_difference(functools.partial(camera_transform, robot=robot, camera_index=k), q)
        np.testing.assert_allclose(dT, fd, atol=2e-8 * max(1.0, np.abs(dT).max()))


def test_camera_frame_is_the_tip_of_a_shorter_segment_and_the_ode_point() -> None:
    rng = np.random.default_rng(3)
    seg = Segment("s", L0, D)
    for lc in (0.02, 0.055, L0):
        M = mount(rng)
        robot = Robot((seg,), (Camera("c", 0, lc, M), Camera("bare", 0, lc)))
        for q in (q_from_polar(0.0, 0.0, 0.0), q_from_polar(1.2, 0.4, 0.015), q_from_polar(5.0, -1.0, -0.01)):
            rho = lc / L0
            shorter = segment_transform(rho * q, lc, D)  # eq. (2): q_č = (l_c / L0) q, L0 -> l_c
            np.testing.assert_allclose(camera_transform(q, robot, 1), shorter, atol=1e-15)
            np.testing.assert_allclose(camera_transform(q, robot, 0), shorter @ M, atol=1e-15)
            # Constant curvature: the frame at arc length ρ (L0 + δL) of the full segment's ODE.
            ode = ode_pose(q, L0, D, s_end=rho * (L0 + q[2]))
            np.testing.assert_allclose(shorter, ode, atol=1e-11)
            # ... and the rest of the arc carries it to the tip.
            rest = segment_transform((1 - rho) * q, L0 - lc, D) if lc < L0 else np.eye(4)
            np.testing.assert_allclose(shorter @ rest, segment_transform(q, L0, D), atol=1e-14)


def test_chain_and_camera_poses_compose_single_segments() -> None:
    robot = three_segment_robot(1)
    rng = np.random.default_rng(11)
    q = rng.normal(0, 0.02, (5, 3, 3))
    chain = chain_transforms(q, robot)
    cams = camera_poses(q, robot)
    assert chain.shape == (5, 3, 4, 4) and cams.shape == (5, 3, 4, 4)
    for n in range(5):
        T1 = segment_transform(q[n, 0], 0.11, 0.021)
        T2 = segment_transform(q[n, 1], 0.15, 0.018)
        T3 = segment_transform(q[n, 2], 0.09, 0.015)
        np.testing.assert_allclose(chain[n, 0], T1, atol=1e-15)
        np.testing.assert_allclose(chain[n, 1], T1 @ T2, atol=1e-15)
        np.testing.assert_allclose(chain[n, 2], T1 @ T2 @ T3, atol=1e-15)
        np.testing.assert_allclose(cams[n, 0], camera_transform(q[n, 0], robot, 0), atol=1e-15)
        np.testing.assert_allclose(cams[n, 1], T1 @ camera_transform(q[n, 1], robot, 1), atol=1e-15)
        np.testing.assert_allclose(cams[n, 2], T1 @ T2 @ camera_transform(q[n, 2], robot, 2), atol=1e-15)


def test_backbone_samples_the_ode_and_ends_at_the_tips() -> None:
    robot = three_segment_robot(2)
    q = np.array([[[0.01, -0.02, 0.01], [0.03, 0.01, -0.02], [0.0, 0.0, 0.0]]])
    s, points, frames = backbone(q, robot, samples_per_segment=4)
    assert s.shape == (13,) and points.shape == (1, 13, 3) and frames.shape == (1, 13, 4, 4)
    np.testing.assert_allclose(s[[0, 4, 8, 12]], [0.0, 0.11, 0.26, 0.35], atol=1e-15)
    chain = chain_transforms(q, robot)
    np.testing.assert_allclose(frames[0, [4, 8, 12]], chain[0], atol=1e-15)
    np.testing.assert_allclose(frames[0, 0], np.eye(4), atol=0)
    np.testing.assert_allclose(points, frames[..., :3, 3], atol=0)
    # Inside segment 1 the samples are the ODE at arc length k/4 (L0 + δL).
    for k in (1, 2, 3):
        ode = ode_pose(q[0, 0], 0.11, 0.021, s_end=k / 4 * (0.11 + 0.01))
        np.testing.assert_allclose(frames[0, k], ode, atol=1e-11)


bend = st.floats(-0.15, 0.15, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(bend, bend, st.floats(-0.9, 1.0), st.floats(0.01, 1.0), st.floats(0.005, 0.05))
def test_invariants(dx: float, dy: float, stretch: float, length: float, d: float) -> None:
    q = (dx, dy, stretch * length)  # δL > -L0: a positive arc length
    qa = np.array(q)
    T = segment_transform(qa, length, d)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-13)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-13)
    # The chord never exceeds the arc.
    assert np.linalg.norm(T[:3, 3]) <= (length + q[2]) * (1 + 1e-14)
    # The bend stays in the plane spanned by z and the bending direction (Δx, Δy, 0).
    normal = np.array([-q[1], q[0], 0.0])
    if np.linalg.norm(normal) > 0:
        normal /= np.linalg.norm(normal)
        assert abs(normal @ T[:3, 3]) <= 1e-14 * max(1.0, length)
        assert abs(normal @ R[:, 2]) <= 1e-13
        # The bending axis is the rotation's own axis: R leaves it fixed.
        np.testing.assert_allclose(R @ normal, normal, atol=1e-13)


def test_planar_backbone_stays_in_its_plane() -> None:
    robot = Robot((Segment("a", 0.2, 0.02), Segment("b", 0.2, 0.02)), ())
    q = np.array([[[0.03, 0.0, 0.01], [-0.05, 0.0, 0.0]]])  # Δy = 0 on both: the x-z plane
    _, points, frames = backbone(q, robot, 10)
    assert np.abs(points[..., 1]).max() == 0.0
    assert np.abs(frames[..., 1, 2]).max() == 0.0


# --- bad input -------------------------------------------------------------------------------


def test_bad_q_shape() -> None:
    with pytest.raises(ArgumentError, match=r"q: expected shape \(\.\.\., 3\)"):
        segment_transform(np.zeros(4), L0, D)
    with pytest.raises(ArgumentError, match=r"q: expected shape \(\.\.\., 3, 3\)"):
        chain_transforms(np.zeros((2, 2, 3)), three_segment_robot())


def test_non_positive_arc_length() -> None:
    with pytest.raises(ArgumentError, match=r"q\[\.\.\., 2\] \(δL\): found -0.11, expected δL > -L0 = -0.11"):
        segment_transform([0.0, 0.0, -0.11], L0, D)
    with pytest.raises(ArgumentError, match=r"q\[\.\.\., 2\] \(δL\)"):
        camera_poses(np.array([[[0, 0, 0], [0, 0, -0.2], [0, 0, 0]]]), three_segment_robot())


def test_non_finite_q() -> None:
    with pytest.raises(ArgumentError, match="q: found non-finite"):
        segment_transform_jacobian([np.nan, 0, 0], L0, D)
    with pytest.raises(ArgumentError, match="q: found non-finite"):
        camera_poses(np.full((1, 3, 3), np.inf), three_segment_robot())


@pytest.mark.parametrize("bad", [0.0, -0.1, float("nan"), float("inf"), "x"])
def test_bad_lengths(bad: object) -> None:
    with pytest.raises(ArgumentError, match="length_m: expected"):
        segment_transform(np.zeros(3), bad, D)  # type: ignore[arg-type]
    with pytest.raises(ArgumentError, match="delta_radius_m: expected"):
        segment_transform(np.zeros(3), L0, bad)  # type: ignore[arg-type]
    with pytest.raises(ArgumentError, match="segment 's' length_m"):
        Segment("s", bad, D)  # type: ignore[arg-type]
    with pytest.raises(ArgumentError, match="segment 's' delta_radius_m"):
        Segment("s", L0, bad)  # type: ignore[arg-type]


def test_bad_camera() -> None:
    with pytest.raises(ArgumentError, match="camera 'c' arc_length_m"):
        Camera("c", 0, 0.0)
    with pytest.raises(ArgumentError, match="camera 'c' segment"):
        Camera("c", -1, 0.05)
    with pytest.raises(ArgumentError, match=r"camera 'c' T_mount: expected shape \(4, 4\)"):
        Camera("c", 0, 0.05, np.eye(3))
    sheared = np.eye(4)
    sheared[0, 1] = 0.1
    with pytest.raises(ArgumentError, match=r"camera 'c' T_mount .*not a rotation"):
        Camera("c", 0, 0.05, sheared)
    with pytest.raises(ArgumentError, match="camera 'c' T_mount: found non-finite"):
        Camera("c", 0, 0.05, np.full((4, 4), np.nan))


def test_bad_robot() -> None:
    seg = Segment("s", L0, D)
    with pytest.raises(ArgumentError, match="robot segments: expected at least one"):
        Robot((), ())
    with pytest.raises(
        ArgumentError, match=r"camera 'c' arc_length_m: found 0\.2, expected 0 < arc_length_m <= 0\.11"
    ):
        Robot((seg,), (Camera("c", 0, 0.2),))
    with pytest.raises(ArgumentError, match="camera 'c' segment: index 1 out of range"):
        Robot((seg,), (Camera("c", 1, 0.05),))
    with pytest.raises(
        ArgumentError, match=r"robot segment names: expected unique names, found duplicates \['s'\]"
    ):
        Robot((seg, seg), ())
    with pytest.raises(ArgumentError, match=r"robot segments\[0\]: expected a Segment"):
        Robot(("s",), ())  # type: ignore[arg-type]
    robot = Robot((seg,), (Camera("c", 0, 0.05),))
    assert robot.segment_index("s") == 0 and robot.camera_index("c") == 0
    with pytest.raises(ArgumentError, match="segment name: found 'x'"):
        robot.segment_index("x")
    with pytest.raises(ArgumentError, match="camera name: found 'x'"):
        robot.camera_index("x")


def test_bad_camera_index_robot_and_samples() -> None:
    robot = three_segment_robot()
    with pytest.raises(ArgumentError, match="camera_index: found 3, expected 0 <= camera_index < 3"):
        camera_transform(np.zeros(3), robot, 3)
    with pytest.raises(ArgumentError, match="camera_index: expected an int"):
        camera_transform_jacobian(np.zeros(3), robot, 1.0)  # type: ignore[arg-type]
    with pytest.raises(ArgumentError, match=r"robot: expected a softpipe\.kinematics\.Robot"):
        camera_poses(np.zeros((1, 3, 3)), "robot")  # type: ignore[arg-type]
    with pytest.raises(ArgumentError, match="samples_per_segment: expected an int >= 1, found 0"):
        backbone(np.zeros((1, 3, 3)), robot, 0)


def test_camera_equality_and_read_only_mount() -> None:
    a = Camera("c", 0, 0.05, np.eye(4))
    b = Camera("c", 0, 0.05, np.eye(4))
    assert a == b and hash(a) == hash(b)
    assert a != Camera("c", 0, 0.05, mount(np.random.default_rng(0)))
    with pytest.raises(ValueError, match="read-only"):
        a.T_mount[0, 0] = 2.0
