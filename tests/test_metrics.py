"""softpipe.metrics: known answers, and agreement with evo (the reference implementation) to 1e-9."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from evo import main_ape, main_rpe
from evo.core import geometry as evo_geometry
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.core import trajectory as evo_trajectory
from scipy.spatial.transform import Rotation

from softpipe import metrics as m
from softpipe.errors import ArgumentError, EvaluationError
from softpipe.sources.trajectory import Trajectory

RTOL = 1e-9
EVO_RELATIONS = {
    "translation_part": evo_metrics.PoseRelation.translation_part,
    "rotation_angle_rad": evo_metrics.PoseRelation.rotation_angle_rad,
    "rotation_angle_deg": evo_metrics.PoseRelation.rotation_angle_deg,
    "rotation_part": evo_metrics.PoseRelation.rotation_part,
    "full_transformation": evo_metrics.PoseRelation.full_transformation,
    "point_distance": evo_metrics.PoseRelation.point_distance,
}
EVO_ALIGN = {
    "none": {},
    "se3": {"align": True},
    "sim3": {"align": True, "correct_scale": True},
    "scale": {"correct_scale": True},
    "origin": {"align_origin": True},
}


def poses(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = p
    return T


def random_pair(seed: int, n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """A random-walk reference and a noisy, scaled, rotated, shifted estimate of it."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    p = np.cumsum(rng.normal(scale=0.1, size=(n, 3)), axis=0)
    ref = poses(R, p)
    noise = Rotation.from_rotvec(rng.normal(scale=0.05, size=(n, 3))).as_matrix()
    G = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    est = poses(G @ noise @ R, 0.4 * p @ G.T + [1.0, -2.0, 0.5] + rng.normal(scale=0.01, size=(n, 3)))
    return ref, est


def evo_traj(T: np.ndarray, stamps: np.ndarray | None = None) -> evo_trajectory.PoseTrajectory3D:
    ts = np.arange(len(T), dtype=float) if stamps is None else stamps
    return evo_trajectory.PoseTrajectory3D(poses_se3=list(T), timestamps=ts)


def assert_stats_match(ours: m.ErrorStatistics, evo_stats: dict[str, float]) -> None:
    for key, value in evo_stats.items():
        assert getattr(ours, key) == pytest.approx(value, rel=RTOL, abs=1e-12), key


# ----------------------------------------------------------------------------- known answers


def test_identical_trajectories_give_zero() -> None:
    ref, _ = random_pair(0)
    res = m.compare_poses(ref, ref.copy())
    assert res.e_t_percent == 0.0 and res.e_R == 0.0
    assert res.e_theta_z_rad == pytest.approx(0.0, abs=1e-14)
    for err in (res.ape_translation, res.ape_rotation, res.rpe_translation, res.rpe_rotation):
        assert err.stats.rmse == pytest.approx(0.0, abs=1e-12)


def test_constant_translation_offset() -> None:
    ref, _ = random_pair(1)
    c = np.array([0.03, -0.04, 0.12])  # |c| = 0.13
    est = ref.copy()
    est[:, :3, 3] += c
    res = m.compare_poses(ref, est)
    length = float(np.sum(np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)))
    assert res.path_length_m == pytest.approx(length, rel=1e-12)
    assert res.ape_translation.stats.rmse == pytest.approx(0.13, rel=1e-12)
    assert res.ape_translation.stats.std == pytest.approx(0.0, abs=1e-12)
    assert res.e_t_percent == pytest.approx(100 * 0.13 / length, rel=1e-12)
    assert res.e_R == 0.0
    assert res.rpe_translation.stats.rmse == pytest.approx(0.0, abs=1e-12)  # a world shift is no drift
    # SE(3) alignment removes a pure shift entirely.
    assert m.compare_poses(ref, est, align="se3").ape_translation.stats.rmse == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("alpha", [0.1, -0.7, 2.5])
def test_rotation_about_the_tip_z_axis(alpha: float) -> None:
    ref, _ = random_pair(2)
    est = ref.copy()
    est[:, :3, :3] = ref[:, :3, :3] @ Rotation.from_euler("z", alpha).as_matrix()
    # ||R (Rz - I)||_F^2 = ||Rz - I||_F^2 = 2 (1 - cos a)^2 + 2 sin^2 a = 4 (1 - cos a) = 8 sin^2(a / 2)
    assert m.e_R(est[:, :3, :3], ref[:, :3, :3]) == pytest.approx(2 * np.sqrt(2) * abs(np.sin(alpha / 2)))
    assert m.e_theta_z_rad(est[:, :3, :3], ref[:, :3, :3]) == pytest.approx(0.0, abs=1e-14)
    assert m.ape(ref, est, "rotation_angle_rad").stats.rmse == pytest.approx(abs(alpha), rel=1e-9)
    assert m.ape(ref, est, "rotation_angle_deg").stats.max == pytest.approx(np.degrees(abs(alpha)), rel=1e-9)
    assert m.ape(ref, est, "translation_part").stats.max == 0.0


@pytest.mark.parametrize("beta", [0.2, -1.1])
def test_tilt_of_the_tip_axis(beta: float) -> None:
    ref, _ = random_pair(3)
    est = ref.copy()
    est[:, :3, :3] = ref[:, :3, :3] @ Rotation.from_euler("x", beta).as_matrix()
    assert m.e_theta_z_rad(est[:, :3, :3], ref[:, :3, :3]) == pytest.approx(abs(beta), rel=1e-9)


def test_rpe_of_a_stretched_path() -> None:
    n, k = 20, 0.25
    a = np.linspace(0, np.pi, n)
    p = np.c_[np.cos(a), np.sin(a), 0.1 * a]  # a helix arc: not collinear, so Sim(3) is defined
    ref = poses(np.tile(np.eye(3), (n, 1, 1)), p)
    est = ref.copy()
    est[:, :3, 3] *= 1 + k
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)  # with identity rotations E's translation is k * step
    r1 = m.rpe(ref, est, "translation_part")
    np.testing.assert_allclose(r1.errors, k * step, rtol=1e-12)
    r3 = m.rpe(ref, est, "translation_part", delta=3)
    assert r3.pairs.tolist() == [[i, i + 3] for i in range(0, n - 3, 3)]
    np.testing.assert_allclose(r3.errors, k * np.linalg.norm(p[3::3] - p[:-3:3], axis=1), rtol=1e-12)
    assert m.rpe(ref, est, "translation_part", delta=3, all_pairs=True).pairs.shape == (n - 3, 2)
    # Sim(3) alignment finds the scale 1 / (1 + k) and removes the error.
    assert m.rpe(ref, est, align="sim3").stats.max == pytest.approx(0.0, abs=1e-12)
    assert m.align_poses(ref, est, "sim3").scale == pytest.approx(1 / (1 + k))


def test_path_length_and_e_t_with_given_length() -> None:
    t = np.array([[0.0, 0, 0], [3, 4, 0], [3, 4, 12]])
    assert m.path_length(t) == 17.0
    assert m.path_length(t[:1]) == 0.0
    est = t + np.array([0.0, 0.0, 1.0])
    assert m.e_t_percent(est, t) == pytest.approx(100 / 17)
    assert m.e_t_percent(est, t, path_length_m=2.0) == pytest.approx(50.0)


def test_umeyama_recovers_a_known_similarity() -> None:
    rng = np.random.default_rng(4)
    src = rng.normal(size=(30, 3))
    R0 = Rotation.from_rotvec([0.4, 1.2, -0.3]).as_matrix()
    t0, s0 = np.array([0.5, -1.0, 2.0]), 2.7
    dst = s0 * src @ R0.T + t0
    R, t, s = m.umeyama_alignment(src, dst, with_scale=True)
    assert R == pytest.approx(R0, abs=1e-12)
    assert t == pytest.approx(t0, abs=1e-12)
    assert s == pytest.approx(s0, rel=1e-12)
    _, _, s_rigid = m.umeyama_alignment(src, dst, with_scale=False)
    assert s_rigid == 1.0


@pytest.mark.parametrize("with_scale", [False, True])
@pytest.mark.parametrize("seed", [5, 6, 7])
def test_umeyama_matches_evo(seed: int, with_scale: bool) -> None:
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(40, 3))
    dst = rng.normal(size=(40, 3)) + 0.5 * src  # a poor fit on purpose, reflections included
    R, t, s = m.umeyama_alignment(src, dst, with_scale)
    R_e, t_e, s_e = evo_geometry.umeyama_alignment(src.T, dst.T, with_scale)
    np.testing.assert_allclose(R, R_e, rtol=0, atol=1e-12)
    np.testing.assert_allclose(t, t_e, rtol=0, atol=1e-12)
    assert s == pytest.approx(s_e, rel=1e-12)


# ----------------------------------------------------------------------------- evo agreement


@pytest.mark.parametrize("align", list(EVO_ALIGN))
@pytest.mark.parametrize("relation", list(EVO_RELATIONS))
def test_ape_matches_evo(align: str, relation: str) -> None:
    ref, est = random_pair(8)
    ours = m.ape(ref, est, relation, align=align)
    res = main_ape.ape(evo_traj(ref), evo_traj(est), EVO_RELATIONS[relation], **EVO_ALIGN[align])
    assert_stats_match(ours.stats, res.stats)
    np.testing.assert_allclose(ours.errors, res.np_arrays["error_array"], rtol=RTOL, atol=1e-12)
    if align not in ("none", "scale"):  # evo reports the unused Umeyama rotation with --correct_scale alone
        np.testing.assert_allclose(
            ours.alignment.matrix, res.np_arrays["alignment_transformation_sim3"], rtol=0, atol=1e-12
        )


@pytest.mark.parametrize("delta", [1, 4])
@pytest.mark.parametrize("align", list(EVO_ALIGN))
@pytest.mark.parametrize("relation", list(EVO_RELATIONS))
def test_rpe_matches_evo(align: str, relation: str, delta: int) -> None:
    ref, est = random_pair(9)
    ours = m.rpe(ref, est, relation, delta=delta, align=align)
    res = main_rpe.rpe(
        evo_traj(ref),
        evo_traj(est),
        EVO_RELATIONS[relation],
        delta=delta,
        delta_unit=evo_metrics.Unit.frames,
        **EVO_ALIGN[align],
    )
    assert_stats_match(ours.stats, res.stats)


def test_rpe_all_pairs_matches_evo() -> None:
    ref, est = random_pair(10)
    ours = m.rpe(ref, est, "rotation_angle_rad", delta=2, all_pairs=True, align="se3")
    res = main_rpe.rpe(
        evo_traj(ref),
        evo_traj(est),
        evo_metrics.PoseRelation.rotation_angle_rad,
        delta=2,
        delta_unit=evo_metrics.Unit.frames,
        all_pairs=True,
        align=True,
    )
    assert_stats_match(ours.stats, res.stats)


def _evo_associated_indices(
    t_ref_ns: np.ndarray, t_est_ns: np.ndarray, max_dt_s: float
) -> tuple[list[int], list[int]]:
    """Run evo's association on trajectories whose x coordinate is the pose index."""

    def indexed(t_ns: np.ndarray) -> evo_trajectory.PoseTrajectory3D:
        n = len(t_ns)
        xyz = np.c_[np.arange(n, dtype=float), np.zeros(n), np.zeros(n)]
        quat = np.tile([1.0, 0, 0, 0], (n, 1))
        return evo_trajectory.PoseTrajectory3D(xyz, quat, t_ns / 1e9)

    a, b = evo_sync.associate_trajectories(indexed(t_ref_ns), indexed(t_est_ns), max_diff=max_dt_s)
    return a.positions_xyz[:, 0].astype(int).tolist(), b.positions_xyz[:, 0].astype(int).tolist()


@pytest.mark.parametrize(("n_ref", "n_est"), [(200, 120), (120, 200), (150, 150)])
@pytest.mark.parametrize("seed", [11, 12])
def test_association_matches_evo(n_ref: int, n_est: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    # Different rates, jitter, gaps and a partial overlap: every branch of the nearest-time rule.
    t_ref = np.cumsum(rng.integers(5_000_000, 15_000_000, n_ref)) + 1_000_000_000
    t_est = np.cumsum(rng.integers(3_000_000, 25_000_000, n_est)) + 1_100_000_000 + rng.integers(0, 10**6)
    i_ref, i_est = m.associate(t_ref, t_est, 4_000_000)
    e_ref, e_est = _evo_associated_indices(t_ref, t_est, 0.004)
    assert len(i_ref) > 10
    assert (i_ref.tolist(), i_est.tolist()) == (e_ref, e_est)


def test_association_tie_and_inclusive_bound() -> None:
    ref = np.array([0, 10, 20, 30], dtype=np.int64)
    # 15 is 5 from both 10 and 20: the earlier one wins; 41 is exactly max_dt=11 past the end: kept.
    est = np.array([15, 41, 100], dtype=np.int64)
    i_ref, i_est = m.associate(ref, est, 11)
    assert i_ref.tolist() == [1, 3] and i_est.tolist() == [0, 1]


@pytest.mark.parametrize("align", ["none", "se3", "sim3"])
def test_compare_trajectories_matches_evo(align: str) -> None:
    ref, est = random_pair(13, n=80)
    t_ref = 5 * 10**9 + np.arange(80, dtype=np.int64) * 33_333_333
    t_est = t_ref + 2_000_000  # 2 ms late, inside max_dt
    keep = np.r_[0:30, 35:80]  # the estimate lost 5 frames
    res = m.compare_trajectories(Trajectory(t_ref, ref), Trajectory(t_est[keep], est[keep]), align=align)
    assert res["pairs"] == 75 and res["align"] == align
    tr, te = evo_sync.associate_trajectories(
        evo_traj(ref, t_ref / 1e9), evo_traj(est[keep], t_est[keep] / 1e9)
    )
    kw = EVO_ALIGN[align]
    ape_t = main_ape.ape(copy.deepcopy(tr), copy.deepcopy(te), EVO_RELATIONS["translation_part"], **kw)
    ape_r = main_ape.ape(copy.deepcopy(tr), copy.deepcopy(te), EVO_RELATIONS["rotation_angle_rad"], **kw)
    rpe_args = {"delta": 1, "delta_unit": evo_metrics.Unit.frames, **kw}
    rpe_t = main_rpe.rpe(copy.deepcopy(tr), copy.deepcopy(te), EVO_RELATIONS["translation_part"], **rpe_args)
    rpe_r = main_rpe.rpe(
        copy.deepcopy(tr), copy.deepcopy(te), EVO_RELATIONS["rotation_angle_rad"], **rpe_args
    )
    assert res["ape_translation_rmse_m"] == pytest.approx(ape_t.stats["rmse"], rel=RTOL)
    assert res["ape_rotation_rmse_rad"] == pytest.approx(ape_r.stats["rmse"], rel=RTOL)
    assert res["rpe_translation_rmse_m"] == pytest.approx(rpe_t.stats["rmse"], rel=RTOL)
    assert res["rpe_rotation_rmse_rad"] == pytest.approx(rpe_r.stats["rmse"], rel=RTOL)
    assert_stats_match(m.ErrorStatistics(**res["ape_translation_m"]), ape_t.stats)
    # The paper metrics from evo's aligned estimate, computed here by hand.
    te_aligned = copy.deepcopy(te)
    if align != "none":
        te_aligned.align(tr, correct_scale=align == "sim3")
    p_ref, p_est = tr.positions_xyz, te_aligned.positions_xyz
    R_ref = np.array([T[:3, :3] for T in tr.poses_se3])
    R_est = np.array([T[:3, :3] for T in te_aligned.poses_se3])
    length = tr.path_length
    e_t = 100 * np.sqrt(np.mean(np.sum((p_est - p_ref) ** 2, axis=1))) / length
    e_r = np.sqrt(np.mean([np.linalg.norm(a - b, "fro") ** 2 for a, b in zip(R_est, R_ref, strict=True)]))
    e_z = np.sqrt(np.mean(np.arccos(np.clip(np.sum(R_est[:, :, 2] * R_ref[:, :, 2], axis=1), -1, 1)) ** 2))
    assert res["path_length_m"] == pytest.approx(length, rel=RTOL)
    assert res["e_t_percent"] == pytest.approx(e_t, rel=RTOL)
    assert res["e_R"] == pytest.approx(e_r, rel=RTOL)
    assert res["e_theta_z_rad"] == pytest.approx(e_z, rel=1e-9)
    if align == "sim3":
        sim3 = ape_t.np_arrays["alignment_transformation_sim3"]
        assert res["sim3_scale"] == pytest.approx(np.cbrt(np.linalg.det(sim3[:3, :3])), rel=1e-9)
    else:
        assert res["sim3_scale"] is None


def test_error_statistics_match_numpy() -> None:
    e = np.array([3.0, 1.0, 4.0, 1.0, 5.0])
    s = m.ErrorStatistics.from_errors(e)
    assert (s.rmse, s.mean, s.median, s.min, s.max, s.sse) == (
        pytest.approx(np.sqrt(52 / 5)),
        2.8,
        3.0,
        1.0,
        5.0,
        52.0,
    )
    assert s.std == pytest.approx(np.sqrt(np.mean((e - 2.8) ** 2)))  # population std, as evo


# ----------------------------------------------------------------------------- bad input


def test_mismatched_lengths() -> None:
    ref, est = random_pair(14)
    with pytest.raises(ArgumentError, match=r"T_est: expected 60 entries like T_ref, found 59"):
        m.ape(ref, est[:-1])
    with pytest.raises(ArgumentError, match=r"t_est: expected 60 entries like t_gt, found 59"):
        m.e_t_percent(est[:-1, :3, 3], ref[:, :3, 3])
    with pytest.raises(ArgumentError, match=r"R_est: expected 60 entries like R_gt, found 59"):
        m.e_R(est[:-1, :3, :3], ref[:, :3, :3])


def test_fewer_than_two_poses() -> None:
    ref, est = random_pair(15)
    with pytest.raises(ArgumentError, match=r"T_ref: expected at least 2 poses, found 1"):
        m.compare_poses(ref[:1], est[:1])
    with pytest.raises(ArgumentError, match=r"t_est: expected at least 2 points, found 1"):
        m.e_t_percent(est[:1, :3, 3], ref[:1, :3, 3])


def test_non_finite() -> None:
    ref, est = random_pair(16)
    est[3, 0, 3] = np.nan
    with pytest.raises(ArgumentError, match=r"T_est: found non-finite values"):
        m.ape(ref, est)
    with pytest.raises(ArgumentError, match=r"t_est: found non-finite values"):
        m.e_t_percent(est[:, :3, 3], ref[:, :3, 3])


def test_not_rotations() -> None:
    ref, est = random_pair(17)
    est[5, :3, :3] *= 1.1
    with pytest.raises(ArgumentError, match=r"T_est \(rotation block\): not a rotation matrix"):
        m.rpe(ref, est)
    with pytest.raises(ArgumentError, match=r"R_est: not a rotation matrix"):
        m.e_theta_z_rad(est[:, :3, :3], ref[:, :3, :3])


def test_wrong_shapes() -> None:
    with pytest.raises(ArgumentError, match=r"t: expected shape \(N, 3\), found \(4, 2\)"):
        m.path_length(np.zeros((4, 2)))
    with pytest.raises(ArgumentError, match=r"R_gt: expected shape \(N, 3, 3\), found \(3, 3\)"):
        m.e_R(np.eye(3)[None], np.eye(3))


def test_unknown_align_relation_delta() -> None:
    ref, est = random_pair(18)
    with pytest.raises(
        ArgumentError, match=r"align: expected one of none, se3, sim3, scale, origin, found 'rigid'"
    ):
        m.ape(ref, est, align="rigid")
    with pytest.raises(ArgumentError, match=r"relation: expected one of .*found 'angle'"):
        m.ape(ref, est, relation="angle")
    with pytest.raises(ArgumentError, match=r"delta: expected a positive whole number of frames, found 0"):
        m.rpe(ref, est, delta=0)
    with pytest.raises(EvaluationError, match=r"delta: 60 frames leaves no pose pair among 60 poses"):
        m.rpe(ref, est, delta=60)


def test_degenerate_alignment() -> None:
    n = 10
    line = np.c_[np.arange(n, dtype=float), np.zeros(n), np.zeros(n)]
    T = poses(np.tile(np.eye(3), (n, 1, 1)), line)
    with pytest.raises(EvaluationError, match=r"src/dst: degenerate point sets"):
        m.align_poses(T, T, "se3")


def test_motionless_reference_has_no_e_t() -> None:
    t = np.zeros((5, 3))
    with pytest.raises(EvaluationError, match=r"path_length_m: the ground-truth path length is 0.0 m"):
        m.e_t_percent(t + 1.0, t)


def test_no_pairs_in_time() -> None:
    ref, est = random_pair(19, n=10)
    t = np.arange(10, dtype=np.int64) * 10**8
    with pytest.raises(EvaluationError, match=r"est.tum vs gt.tum: 0 pose pairs within 0.01 s"):
        m.compare_trajectories(
            Trajectory(t, ref), Trajectory(t + 10**10, est), ref_name="gt.tum", est_name="est.tum"
        )
    with pytest.raises(ArgumentError, match=r"max_dt_s: expected a finite non-negative number"):
        m.compare_trajectories(Trajectory(t, ref), Trajectory(t, est), max_dt_s=-1.0)


def test_association_bad_stamps() -> None:
    with pytest.raises(
        ArgumentError, match=r"t_est_ns: timestamps must increase strictly; entry 2 is 5 after 7"
    ):
        m.associate(np.array([1, 2, 3]), np.array([1, 7, 5]), 1)
    with pytest.raises(ArgumentError, match=r"t_ref_ns: expected a non-empty 1-D integer array of ns"):
        m.associate(np.array([0.5, 1.5]), np.array([1, 2]), 1)
    with pytest.raises(ArgumentError, match=r"max_dt_ns: expected a non-negative whole number"):
        m.associate(np.array([1, 2]), np.array([1, 2]), -1)
