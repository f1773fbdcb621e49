"""Algorithm 1: exact recovery, agreement of the two solvers, noise, untracked frames, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError, ProjectionError
from softpipe.geometry import invert_transform
from softpipe.kinematics import Camera, Robot, Segment, camera_poses, chain_transforms
from softpipe.projection import Method, ProjectionResult, project, segment_cameras


def mount(rng: np.random.Generator) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
    M[:3, 3] = rng.normal(0, 0.01, 3)
    return M


def make_robot(n_segments: int, extensible: bool, seed: int = 0) -> Robot:
    rng = np.random.default_rng(seed)
    segs = tuple(Segment(f"s{i}", 0.11 + 0.03 * i, 0.021 - 0.002 * i, extensible) for i in range(n_segments))
    # Cameras part-way along proximal segments and at the tip of the last one, with random mounts.
    cams = tuple(
        Camera(f"c{i}", i, segs[i].length_m * (1.0 if i == n_segments - 1 else 0.6), mount(rng))
        for i in range(n_segments)
    )
    return Robot(segs, cams)


def random_q(robot: Robot, n: int, seed: int) -> np.ndarray:
    """Random configurations: θ up to 2.5 rad, δL within ±20% of L0; the first frames (nearly) straight."""
    rng = np.random.default_rng(seed)
    q = np.zeros((n, robot.n_segments, 3))
    for i, seg in enumerate(robot.segments):
        theta = rng.uniform(0, 2.5, n)
        phi = rng.uniform(-math.pi, math.pi, n)
        q[:, i, 0] = seg.delta_radius_m * theta * np.cos(phi)
        q[:, i, 1] = seg.delta_radius_m * theta * np.sin(phi)
        q[:, i, 2] = rng.uniform(-0.2, 0.2, n) * seg.length_m if seg.extensible else 0.0
    q[0] = 0.0
    q[1, :, :2] = 1e-12
    q[2, :, :2] = 1e-9
    q[1:3, :, 2] = np.where([s.extensible for s in robot.segments], 1e-12, 0.0)
    return q


def smooth_q(robot: Robot, n: int) -> np.ndarray:
    """A trial-like trajectory: sinusoids in Δx, Δy (and δL), starting straight."""
    k = np.arange(n) / n
    q = np.zeros((n, robot.n_segments, 3))
    for i, seg in enumerate(robot.segments):
        q[:, i, 0] = 1.2 * seg.delta_radius_m * np.sin(2 * math.pi * (1 + i) * k)
        q[:, i, 1] = 0.8 * seg.delta_radius_m * np.sin(2 * math.pi * (0.5 + i) * k)
        if seg.extensible:
            q[:, i, 2] = 0.1 * seg.length_m * np.sin(2 * math.pi * k) ** 2
    return q


def add_noise(T: np.ndarray, sigma_t: float, sigma_r: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = T.copy()
    dR = Rotation.from_rotvec(rng.normal(0, sigma_r, (*T.shape[:-2], 3)).reshape(-1, 3)).as_matrix()
    out[..., :3, :3] = dR.reshape(*T.shape[:-2], 3, 3) @ T[..., :3, :3]
    out[..., :3, 3] += rng.normal(0, sigma_t, (*T.shape[:-2], 3))
    return out


@pytest.mark.parametrize("n_segments", [1, 3])
@pytest.mark.parametrize("extensible", [True, False])
def test_batched_recovers_q_from_exact_poses(n_segments: int, extensible: bool) -> None:
    robot = make_robot(n_segments, extensible, seed=n_segments)
    q = random_q(robot, 400, seed=10 * n_segments + extensible)
    res = project(camera_poses(q, robot), robot)
    assert isinstance(res, ProjectionResult)
    assert res.q.shape == q.shape and res.cost.shape == (400, n_segments)
    assert res.converged.all()
    np.testing.assert_allclose(res.q, q, atol=1e-9, rtol=0)
    assert np.abs(res.cost).max() < 1e-12
    np.testing.assert_allclose(res.T_S0_C_projected, camera_poses(q, robot), atol=1e-12)
    if not extensible:
        assert np.all(res.q[..., 2] == 0.0)


@pytest.mark.parametrize("method", ["batched", "scipy"])
@pytest.mark.parametrize(("n_segments", "extensible"), [(1, False), (1, True), (3, False), (3, True)])
def test_rotation_only_frames_recover_the_bending(n_segments: int, extensible: bool, method: Method) -> None:
    # Every other frame loses its translation: the rotation alone fixes (Δx, Δy) of each segment
    # (θ < π here); δL is not observable from rotation and stays 0 on those frames.
    robot = make_robot(n_segments, extensible, seed=20 + n_segments)
    # The scipy reference warm-starts from the previous frame: it needs a trajectory, not random q.
    n = 60 if method == "scipy" else 300
    q = smooth_q(robot, n) if method == "scipy" else random_q(robot, n, seed=30 + n_segments)
    T = camera_poses(q, robot)
    rot_only = np.arange(n) % 2 == 1
    T[rot_only, :, :3, 3] = np.nan
    res = project(T, robot, method=method)
    assert res.converged.all()
    np.testing.assert_array_equal(res.rotation_only, np.repeat(rot_only[:, None], n_segments, axis=1))
    np.testing.assert_allclose(res.q[..., :2], q[..., :2], atol=1e-9, rtol=0)
    np.testing.assert_allclose(res.q[~rot_only], q[~rot_only], atol=1e-9, rtol=0)
    assert np.all(res.q[rot_only, :, 2] == 0.0)
    assert np.isnan(res.f_t[rot_only]).all() and np.isfinite(res.f_t[~rot_only]).all()
    np.testing.assert_allclose(res.cost[rot_only], 0.4 * res.f_R[rot_only], rtol=1e-12, atol=0)
    # The projected rotations are the measured ones; translations follow from the kinematics.
    np.testing.assert_allclose(
        res.T_S0_C_projected[rot_only][..., :3, :3], T[rot_only][..., :3, :3], atol=1e-9, rtol=0
    )
    if not extensible:
        np.testing.assert_allclose(res.T_S0_C_projected, camera_poses(q, robot), atol=1e-9, rtol=0)


def test_batched_recovers_bends_beyond_pi() -> None:
    # The measured rotation alone cannot tell θ from 2π − θ; the start picks the branch that fits.
    robot = make_robot(1, True, seed=5)
    theta = np.linspace(0.0, 2 * math.pi - 0.05, 60)
    phi = np.linspace(-3.0, 3.0, 60)
    d = robot.segments[0].delta_radius_m
    q = np.stack([d * theta * np.cos(phi), d * theta * np.sin(phi), np.full(60, 0.01)], axis=-1)[:, None, :]
    res = project(camera_poses(q, robot), robot, max_bend_rad=None)
    np.testing.assert_allclose(res.q, q, atol=1e-9, rtol=0)
    # Bounded at π (the default), the same poses never bend the segment further: the frames within
    # the bound are recovered as before, the others end on the bound or below it.
    bounded = project(camera_poses(q, robot), robot)
    bend = np.hypot(bounded.q[:, 0, 0], bounded.q[:, 0, 1]) / d
    assert bend.max() <= math.pi + 1e-12
    inside = theta < math.pi - 0.3
    np.testing.assert_allclose(bounded.q[inside], q[inside], atol=1e-9, rtol=0)
    assert not bounded.bend_bounded[inside].any() and bounded.bend_bounded[theta > math.pi + 0.3].all()


def _loop_twin(q: np.ndarray, robot: Robot) -> np.ndarray:
    """The configuration that gives the tip camera the same rotation by bending the other way round
    (θ -> θ - 2π), as (N, 1, 3); a camera at the tip of a one-segment robot."""
    d = robot.segments[0].delta_radius_m
    theta = np.hypot(q[:, 0, 0], q[:, 0, 1]) / d
    twin = q.copy()
    twin[:, 0, :2] *= ((theta - 2 * math.pi) / theta)[:, None]
    return twin


def test_a_drifted_translation_does_not_loop_the_segment() -> None:
    """A tip rotation of θ is also the one of a loop bent by 2π − θ the other way. With the
    measured translation moved 60 % of the way to that loop's (a monocular map's drift), the
    loop fits better; no segment bends that far, and with the bound (π) the fit keeps the bend
    below it, on the side of the measured rotation. (The scipy path, warm started from the frame
    before, stays near the smaller bend anyway: both solvers agree with the bound.)"""
    seg = Segment("s", 0.15, 0.01, False)
    robot = Robot((seg,), (Camera("tip", 0, 0.15, np.eye(4)),))
    theta = np.linspace(0.5, 1.2, 8)  # 29-69 degrees
    phi = np.linspace(-2.0, 2.0, 8)
    q = np.stack([0.01 * theta * np.cos(phi), 0.01 * theta * np.sin(phi), np.zeros(8)], axis=-1)[:, None]
    T = camera_poses(q, robot)
    T_loop = camera_poses(_loop_twin(q, robot), robot)
    np.testing.assert_allclose(T_loop[..., :3, :3], T[..., :3, :3], atol=1e-9)  # the same rotation
    measured = T.copy()
    measured[..., :3, 3] += 0.6 * (T_loop[..., :3, 3] - T[..., :3, 3])
    free = project(measured, robot, max_bend_rad=None)
    bounded = project(measured, robot)
    free_bend = np.hypot(free.q[:, 0, 0], free.q[:, 0, 1]) / 0.01
    bend = np.hypot(bounded.q[:, 0, 0], bounded.q[:, 0, 1]) / 0.01
    assert np.all(free_bend > math.pi)  # unbounded: the loop
    assert np.all(bend < math.pi) and bounded.converged.all()
    assert bounded.bend_bounded.all() and not free.bend_bounded.any()  # the bound acted on each frame
    # The bounded fit bends the way the measured rotation does (the bending plane's direction).
    cos = np.sum(bounded.q[:, 0, :2] * q[:, 0, :2], axis=1) / (
        np.linalg.norm(bounded.q[:, 0, :2], axis=1) * np.linalg.norm(q[:, 0, :2], axis=1)
    )
    assert np.all(cos > 0.9), cos
    assert np.all(bounded.cost > free.cost)  # the loop is the cheaper fit: only the bound rules it out
    ref = project(measured, robot, method="scipy")
    assert np.abs(ref.q - bounded.q).max() < 1e-8


def test_bad_max_bend() -> None:
    robot = make_robot(1, True)
    T = camera_poses(np.zeros((2, 1, 3)), robot)
    with pytest.raises(ArgumentError, match=r"max_bend_rad: expected a number in \(0, 2π\] or None, found 0"):
        project(T, robot, max_bend_rad=0)


@pytest.mark.parametrize("n_segments", [1, 3])
def test_scipy_reference_recovers_q_on_a_trajectory(n_segments: int) -> None:
    robot = make_robot(n_segments, True, seed=7)
    q = smooth_q(robot, 40)
    res = project(camera_poses(q, robot), robot, method="scipy")
    assert res.method == "scipy" and res.converged.all()
    np.testing.assert_allclose(res.q, q, atol=1e-9, rtol=0)


@pytest.mark.parametrize(("n_segments", "extensible"), [(1, True), (1, False), (3, True), (3, False)])
def test_batched_and_scipy_agree_on_noisy_poses(n_segments: int, extensible: bool) -> None:
    robot = make_robot(n_segments, extensible, seed=11)
    q = smooth_q(robot, 60)
    T = add_noise(camera_poses(q, robot), 1e-3, 1e-2, seed=3)
    batched = project(T, robot, method="batched")
    ref = project(T, robot, method="scipy")
    assert batched.converged.all() and ref.converged.all()
    assert np.abs(batched.q - ref.q).max() < 1e-8
    np.testing.assert_allclose(batched.cost, ref.cost, atol=1e-12)


def test_error_is_bounded_by_the_noise_level() -> None:
    robot = make_robot(1, True, seed=2)
    q = smooth_q(robot, 300)
    T_true = camera_poses(q, robot)
    errors = []
    for sigma in (1e-4, 1e-3):
        T = add_noise(T_true, sigma, 10 * sigma, seed=4)
        res = project(T, robot)
        t_meas = np.linalg.norm(T[..., :3, 3] - T_true[..., :3, 3], axis=-1)
        t_proj = np.linalg.norm(res.T_S0_C_projected[..., :3, 3] - T_true[..., :3, 3], axis=-1)
        # Projection onto the 3-dimensional model removes noise: the fitted camera is closer to the truth.
        assert np.sqrt(np.mean(t_proj**2)) < np.sqrt(np.mean(t_meas**2))
        rms_q = np.sqrt(np.mean((res.q - q) ** 2))
        errors.append(rms_q)
        assert rms_q < 5 * sigma
    # Linear in the noise (small-noise regime): 10x the noise gives ~10x the error.
    assert 5 < errors[1] / errors[0] < 20


def test_reported_cost_is_ft_plus_lambda_fr() -> None:
    robot = make_robot(3, True, seed=9)
    q = smooth_q(robot, 20)
    T = add_noise(camera_poses(q, robot), 2e-3, 2e-2, seed=5)
    lam = 0.7
    res = project(T, robot, lambda_R=lam)
    # Recompute eq. (5) and (7) by hand from the fitted q: Ψ through the inverse of the fitted chain.
    chain = chain_transforms(res.q, robot)
    model = camera_poses(res.q, robot)
    for i in range(3):
        base = np.eye(4) if i == 0 else chain[:, i - 1]
        psi = invert_transform(base) @ T[:, i]
        pi = invert_transform(base) @ model[:, i]
        f_t = np.linalg.norm(pi[:, :3, 3] - psi[:, :3, 3], axis=1)
        f_R = np.linalg.norm(pi[:, :3, :3] - psi[:, :3, :3], axis=(1, 2))
        np.testing.assert_allclose(res.f_t[:, i], f_t, atol=1e-14)
        np.testing.assert_allclose(res.f_R[:, i], f_R, atol=1e-13)
        np.testing.assert_allclose(res.cost[:, i], f_t + lam * f_R, atol=1e-13)
    assert res.lambda_R == (lam, lam, lam)


@pytest.mark.parametrize("extensible", [True, False])
def test_per_segment_lambda(extensible: bool) -> None:
    # Each segment is fitted and costed with its own weight: both solvers agree, the reported cost is
    # f_t + λ_i f_R per segment, and the first segment (nothing proximal) is what a single weight
    # λ_1 gives it, while the others differ from that run.
    robot = make_robot(3, extensible, seed=12)
    q = smooth_q(robot, 40)
    T = add_noise(camera_poses(q, robot), 2e-3, 2e-2, seed=8)
    lams = (0.2, 0.8, 3.0)
    batched = project(T, robot, lambda_R=lams, method="batched")
    ref = project(T, robot, lambda_R=list(lams), method="scipy")
    assert batched.lambda_R == ref.lambda_R == lams
    assert batched.converged.all() and ref.converged.all()
    assert np.abs(batched.q - ref.q).max() < 1e-8
    np.testing.assert_allclose(batched.cost, batched.f_t + np.array(lams) * batched.f_R, atol=1e-13)
    single = project(T, robot, lambda_R=lams[0])
    np.testing.assert_allclose(batched.q[:, 0], single.q[:, 0], atol=1e-12)
    assert np.abs(batched.q[:, 2] - single.q[:, 2]).max() > 1e-5


def test_solution_is_a_stationary_point_of_the_least_squares_objective() -> None:
    # At the optimum, f_t² + λ² f_R² cannot be lowered by a small move of q in any direction.
    robot = make_robot(1, True, seed=4)
    q = smooth_q(robot, 10)
    T = add_noise(camera_poses(q, robot), 1e-3, 1e-2, seed=6)
    res = project(T, robot)
    (lam,) = res.lambda_R

    def objective(qq: np.ndarray) -> np.ndarray:
        P = camera_poses(qq, robot)[:, 0]
        return np.sum((P[:, :3, 3] - T[:, 0, :3, 3]) ** 2, axis=1) + lam**2 * np.sum(
            (P[:, :3, :3] - T[:, 0, :3, :3]) ** 2, axis=(1, 2)
        )

    base = objective(res.q)
    for j in range(3):
        for h in (1e-6, -1e-6):
            dq = np.zeros_like(res.q)
            dq[:, 0, j] = h
            assert np.all(objective(res.q + dq) >= base - 1e-15)


def test_lambda_zero_fits_translation_only() -> None:
    robot = make_robot(1, True, seed=3)
    q = smooth_q(robot, 30)
    T = camera_poses(q, robot)
    T_bad_rotation = add_noise(T, 0.0, 0.2, seed=1)  # rotations wrong, translations exact
    res = project(T_bad_rotation, robot, lambda_R=0.0)
    np.testing.assert_allclose(res.q, q, atol=1e-9)
    assert np.all(res.f_R > 0) and np.abs(res.f_t).max() < 1e-12


def test_untracked_frames_give_nan_and_do_not_disturb_the_rest() -> None:
    robot = make_robot(3, True, seed=1)
    q = smooth_q(robot, 12)
    T = camera_poses(q, robot)
    T[3, 0] = np.nan  # camera on segment 1 lost: the whole chain is unknown at frame 3
    T[5, 2] = np.nan  # tip camera lost: only segment 3 unknown at frame 5
    T[7, 1, 0, 0] = np.nan  # one NaN entry is enough
    methods: tuple[Method, ...] = ("batched", "scipy")
    for method in methods:
        res = project(T, robot, method=method)
        assert np.isnan(res.q[3]).all() and not res.converged[3].any()
        assert np.isnan(res.q[5, 2]).all() and np.isfinite(res.q[5, :2]).all()
        assert np.isnan(res.q[7, 1:]).all() and np.isfinite(res.q[7, 0]).all()
        assert np.isnan(res.cost[3]).all() and np.isnan(res.T_S0_C_projected[3]).all()
        assert np.isnan(res.T_S0_C_projected[5, 2]).all() and np.isfinite(res.T_S0_C_projected[5, :2]).all()
        good = np.ones(12, dtype=bool)
        good[[3, 5, 7]] = False
        np.testing.assert_allclose(res.q[good], q[good], atol=1e-9)
        assert res.converged[good].all()


def test_empty_and_all_untracked_input() -> None:
    robot = make_robot(2, True)
    res = project(np.zeros((0, 2, 4, 4)), robot)
    assert res.q.shape == (0, 2, 3) and res.T_S0_C_projected.shape == (0, 2, 4, 4)
    res = project(np.full((4, 2, 4, 4), np.nan), robot)
    assert np.isnan(res.q).all() and not res.converged.any()


def test_iterations_are_counted() -> None:
    robot = make_robot(1, True)
    q = smooth_q(robot, 30)
    T = add_noise(camera_poses(q, robot), 1e-3, 1e-2, seed=8)
    res = project(T, robot)
    assert res.iterations.dtype == np.int64 and np.all(res.iterations >= 1)
    # A cap of one iteration stops short of the xtol test on noisy data.
    capped = project(T, robot, max_iterations=1)
    assert not capped.converged.all()


# --- bad input -------------------------------------------------------------------------------


def test_segment_without_camera() -> None:
    segs = (Segment("base", 0.1, 0.02), Segment("mid", 0.1, 0.02))
    robot = Robot(segs, (Camera("c", 0, 0.1),))
    with pytest.raises(ProjectionError, match=r"robot segment 'mid' \(index 1\): no camera rides on it"):
        project(np.zeros((1, 1, 4, 4)), robot)


def test_segment_with_two_cameras() -> None:
    robot = Robot((Segment("s", 0.1, 0.02),), (Camera("a", 0, 0.05), Camera("b", 0, 0.1)))
    with pytest.raises(ProjectionError, match=r"robot segment 's' \(index 0\): found cameras \['a', 'b'\]"):
        segment_cameras(robot)


def test_bad_pose_array() -> None:
    robot = make_robot(2, True)
    with pytest.raises(ArgumentError, match=r"T_S0_C: expected shape \(N, 2, 4, 4\) .*found \(3, 1, 4, 4\)"):
        project(np.zeros((3, 1, 4, 4)), robot)
    T = np.broadcast_to(np.eye(4), (3, 2, 4, 4)).copy()
    T[1, 1, 0, 3] = np.inf
    with pytest.raises(ArgumentError, match="T_S0_C: found inf values"):
        project(T, robot)
    T[1, 1, 0, 3] = 0.0
    T[2, 0, :3, :3] *= 2.0  # a scaled rotation block
    with pytest.raises(ArgumentError, match=r"T_S0_C \(tracked frames\) \(rotation block\): not a rotation"):
        project(T, robot)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"lambda_R": -0.1}, "lambda_R: expected a finite number >= 0"),
        ({"lambda_R": "x"}, "lambda_R: expected a number >= 0"),
        ({"lambda_R": [0.4, 0.5]}, r"lambda_R: expected one number or one per segment \(1\), found 2"),
        ({"lambda_R": [float("nan")]}, "lambda_R: expected a finite number >= 0, found nan"),
        ({"method": "gauss"}, "method: found 'gauss', expected 'batched' or 'scipy'"),
        ({"max_iterations": 0}, "max_iterations: expected an int >= 1, found 0"),
        ({"xtol": 0.0}, r"xtol: expected a number in \[2\.2e-16, 1\), found 0\.0"),
    ],
)
def test_bad_options(kwargs: dict[str, object], message: str) -> None:
    robot = make_robot(1, True)
    with pytest.raises(ArgumentError, match=message):
        project(np.broadcast_to(np.eye(4), (2, 1, 4, 4)), robot, **kwargs)  # type: ignore[arg-type]


def test_bad_robot() -> None:
    with pytest.raises(ArgumentError, match=r"robot: expected a softpipe\.kinematics\.Robot"):
        project(np.zeros((1, 1, 4, 4)), object())  # type: ignore[arg-type]
