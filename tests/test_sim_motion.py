"""Simulated robot motion: Table I, calibration move, start poses, the sagging rod."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softpipe.errors import SimulationError
from softpipe.kinematics import Camera, Robot, Segment, camera_poses
from softpipe.sim.deform import RodModel, camera_poses_for, rod_camera_poses
from softpipe.sim.motion import (
    START_EULER_XYZ_STD_RAD,
    START_POSITION_STD_M,
    TABLE_I,
    Motion,
    SegmentMotion,
    delta_radius_for_length,
    delta_xy,
    map_sweep,
    start_poses,
    trajectory,
)
from softpipe.sim.presets import paper_sim


def test_table_i_values() -> None:
    # traj1 peaks at k = 61 of 120 (sin(pi/2)) with A_x L0; traj2's Δy peaks at k = 61 too (F_y = 0.5).
    L0 = 0.3
    np.testing.assert_allclose(delta_xy(TABLE_I["traj1"], L0, 61), [0.1 * L0, 0.0], atol=1e-15)
    np.testing.assert_allclose(delta_xy(TABLE_I["traj2"], L0, 61), [0.0, 0.05 * L0], atol=1e-15)
    np.testing.assert_allclose(delta_xy(TABLE_I["traj3"], L0, 1), [0.0, 0.0], atol=0)
    k = np.arange(1, 121)
    expected = L0 * 0.05 * np.sin(2 * np.pi * 2 * (k - 1) / 120)
    np.testing.assert_allclose(delta_xy(TABLE_I["traj3"], L0, k)[:, 0], expected, rtol=0, atol=1e-16)


def test_d_keeps_the_15cm_case_and_the_bending_angle() -> None:
    assert delta_radius_for_length(0.15) == pytest.approx(0.010)
    for L0 in (0.15, 0.30, 1.00):
        d = delta_radius_for_length(L0)
        m = Motion((SegmentMotion(TABLE_I["traj1"], L0),))
        assert m.theta_max([d])[0] == pytest.approx(1.5, rel=1e-6)


def test_calibration_move_then_straight_at_t0() -> None:
    m = Motion((SegmentMotion(TABLE_I["traj1"], 0.15, elongation=0.08),), calib_frames=30, baseline_m=0.075)
    assert m.t0 == pytest.approx(1.0)
    off = m.base_offset(m.frame_times())
    assert off[0, 0] == pytest.approx(-0.075) and np.all(off[:, 1:] == 0)
    assert np.all(np.diff(off[:, 0]) >= 0)  # monotone sideways move along base x
    assert np.all(off[18:] == 0.0)  # resting at S0 from 60 % of the move to t0 and after
    assert np.all(off[4:18, 0] > off[0, 0]) and np.all(off[:4, 0] == off[0, 0])  # still, then moving
    q = m.q(m.frame_times())
    np.testing.assert_allclose(q[:31], 0.0, atol=1e-15)  # straight through the move and at t0
    assert q[:, 0, 2].max() == pytest.approx(0.08 * 0.15, rel=1e-3)  # δL up to 8 % of L0
    assert q[:, 0, 2].min() >= 0


def test_multi_segment_motion_rotates_each_segment() -> None:
    tr = trajectory("traj1")
    m = Motion(tuple(SegmentMotion(tr, 0.15, angle_rad=a) for a in (0.0, np.pi / 2, np.pi)))
    q = m.q(m.t0 + 60 / m.fps)  # k = 61: Δ = (0.015, 0) before rotation
    np.testing.assert_allclose(q[:, :2], [[0.015, 0.0], [0.0, 0.015], [-0.015, 0.0]], atol=1e-12)


def test_start_poses_are_seeded_with_the_paper_spread() -> None:
    nominal = np.eye(4)
    a = start_poses(1, nominal, 7)
    np.testing.assert_array_equal(a, start_poses(1, nominal, 7))
    assert not np.array_equal(a, start_poses(2, nominal, 7))
    many = start_poses(0, nominal, 4000)
    np.testing.assert_allclose(many[:, :3, 3].std(axis=0), START_POSITION_STD_M, rtol=0.06)
    from scipy.spatial.transform import Rotation

    ang = Rotation.from_matrix(many[:, :3, :3]).as_euler("xyz")
    np.testing.assert_allclose(ang.std(axis=0), START_EULER_XYZ_STD_RAD, rtol=0.08)


def test_paper_sim_has_63_trials_over_7_shared_start_poses() -> None:
    plans = paper_sim(0)
    assert len(plans) == 63
    poses = {p.T_E_S0.tobytes() for p in plans}
    assert len(poses) == 7
    assert sorted({p.segments[0].delta_radius_m for p in plans}) == pytest.approx([0.01, 0.02, 0.1 / 1.5])


def _robot(n: int = 2) -> Robot:
    segs = tuple(Segment(f"s{i}", 0.15, 0.01) for i in range(n))
    return Robot(segs, tuple(Camera(f"c{i}", i, 0.15 if i else 0.1) for i in range(n)))


def test_rod_without_gravity_or_taper_is_pcc() -> None:
    robot = _robot()
    q = np.random.default_rng(0).normal(0.0, 0.01, (20, 2, 3))
    T, _ = rod_camera_poses(q, robot, RodModel(taper=0.0), (0.0, 0.0, 0.0))
    np.testing.assert_allclose(T, camera_poses(q, robot), atol=1e-12)


def test_taper_keeps_the_tip_orientation_and_moves_the_tip() -> None:
    robot = Robot((Segment("s", 0.15, 0.01),), (Camera("c", 0, 0.15),))
    q = np.array([[[0.012, -0.004, 0.0]]])
    T = rod_camera_poses(q, robot, RodModel(taper=0.3), (0.0, 0.0, 0.0))[0][0, 0]
    P = camera_poses(q, robot)[0, 0]
    np.testing.assert_allclose(T[:3, :3], P[:3, :3], atol=1e-12)
    assert np.linalg.norm(T[:3, 3] - P[:3, 3]) > 1e-3


def test_cantilever_sag_matches_euler_bernoulli() -> None:
    """Known answer: tip deflection of a cantilever under its own weight is w L^4 / (8 EI)."""
    robot = Robot((Segment("s", 0.5, 0.01),), (Camera("c", 0, 0.5),))
    rod = RodModel(youngs_modulus_pa=1e8, taper=0.0, camera_mass_kg=0.0, steps=64)
    _, pts = rod_camera_poses(np.zeros((1, 1, 3)), robot, rod, (9.81, 0.0, 0.0))
    expected = rod.linear_weight(9.81) * 0.5**4 / (8 * rod.bending_stiffness)
    assert pts[0, -1, 0] == pytest.approx(expected, rel=2e-3)


def test_hanging_straight_robot_stays_straight() -> None:
    robot = _robot(1)
    T = camera_poses_for("rod-sag", np.zeros((1, 1, 3)), robot, RodModel(), (0.0, 0.0, 9.81))
    np.testing.assert_allclose(T[0, 0], camera_poses(np.zeros((1, 1, 3)), robot)[0, 0], atol=1e-12)


def test_sag_pulls_a_bent_hanging_robot_back_towards_the_vertical() -> None:
    robot = Robot((Segment("s", 0.11, 0.021),), (Camera("c", 0, 0.11),))
    q = np.array([[[0.011, 0.0, 0.0]]])
    rod = RodModel(taper=0.0)
    sag = rod_camera_poses(q, robot, rod, (0.0, 0.0, 9.81))[0][0, 0]
    pcc = camera_poses(q, robot)[0, 0]
    assert 0 < sag[0, 3] < pcc[0, 3]  # less sideways reach than PCC


def test_unknown_trajectory() -> None:
    with pytest.raises(SimulationError, match=r"trajectory: found 'traj9'"):
        trajectory("traj9")


@pytest.mark.parametrize("length", [0.0, -0.1, float("nan")])
def test_length_must_be_positive(length: float) -> None:
    with pytest.raises(SimulationError, match=r"length_m: found"):
        delta_radius_for_length(length)
    with pytest.raises(SimulationError, match=r"length_m: found"):
        Motion((SegmentMotion(TABLE_I["traj1"], length),))


def test_bad_motion_timing() -> None:
    with pytest.raises(SimulationError, match=r"n_t=1"):
        Motion((SegmentMotion(TABLE_I["traj1"], 0.1),), n_t=1)


def test_bad_rod_model() -> None:
    with pytest.raises(SimulationError, match=r"youngs_modulus_pa: found -1"):
        RodModel(youngs_modulus_pa=-1.0)


def test_rod_that_cannot_hold_itself_up() -> None:
    robot = Robot((Segment("s", 1.0, 0.01),), (Camera("c", 0, 1.0),))
    with pytest.raises(SimulationError, match=r"did not converge"):
        rod_camera_poses(
            np.zeros((1, 1, 3)), robot, RodModel(youngs_modulus_pa=1e3, iterations=30), (9.81, 0.0, 0.0)
        )


def test_unknown_deformation() -> None:
    with pytest.raises(SimulationError, match=r"deformation model: found 'fem'"):
        camera_poses_for("fem", np.zeros((1, 1, 3)), _robot(1))


def test_start_pose_count() -> None:
    with pytest.raises(SimulationError, match=r"count: found 0"):
        start_poses(0, np.eye(4), 0)


def test_delta_xy_bad_inputs() -> None:
    with pytest.raises(SimulationError, match=r"segment length_m: found -1"):
        delta_xy(TABLE_I["traj1"], -1.0, 1)
    with pytest.raises(SimulationError, match=r"n_t: found 1; expected at least 2"):
        delta_xy(TABLE_I["traj1"], 0.1, 1, n_t=1)


def test_motion_needs_segments() -> None:
    with pytest.raises(SimulationError, match=r"motion segments: found none"):
        Motion(())


def test_motion_needs_a_baseline_for_its_calibration_move() -> None:
    with pytest.raises(SimulationError, match=r"motion baseline_m: found 0.0; expected > 0 m"):
        Motion((SegmentMotion(TABLE_I["traj1"], 0.1),), baseline_m=0.0)


def test_bad_rod_taper() -> None:
    with pytest.raises(SimulationError, match=r"taper=1.5"):
        RodModel(taper=1.5)


def test_rod_q_shape() -> None:
    with pytest.raises(SimulationError, match=r"q: found shape \(4, 3\); expected finite \(N, 2, 3\)"):
        rod_camera_poses(np.zeros((4, 3)), _robot(), RodModel(), (0.0, 0.0, 9.81))


def test_rod_shortened_to_nothing() -> None:
    q = np.array([[[0.0, 0.0, -0.2]]])
    with pytest.raises(SimulationError, match=r"segment length <= 0"):
        rod_camera_poses(q, _robot(1), RodModel(), (0.0, 0.0, 9.81))


def test_map_sweep_moves_sideways_then_turns_more_and_more_with_parallax() -> None:
    T = map_sweep(400, span_m=0.25, lift_m=0.12, yaw_deg=55.0, pitch_deg=40.0, move_frames=40)
    assert T.shape == (400, 4, 4) and np.allclose(T[0], np.eye(4))
    assert np.allclose(T[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2), np.eye(3), atol=1e-12)
    # The move: a pure sideways translation of span_m along x, at rest at both ends.
    assert np.allclose(T[:40, :3, :3], np.eye(3)) and np.allclose(T[:40, 1:3, 3], 0.0)
    assert T[39, 0, 3] == pytest.approx(0.25) and T[1, 0, 3] < 0.01 * 0.25
    # Then the sweep: from places 2 span_m and 2 lift_m apart, turned up to the amplitudes, little
    # at first (the turn grows over the first 60 %).
    yaw, pitch, _ = Rotation.from_matrix(T[40:, :3, :3]).as_euler("yxz", degrees=True).T
    assert yaw.max() == pytest.approx(55.0, abs=1.5) and yaw.min() == pytest.approx(-55.0, abs=1.5)
    assert np.abs(pitch).max() == pytest.approx(40.0, abs=1.5)
    assert np.abs(yaw[:36]).max() < 0.5 * 55.0
    assert np.ptp(T[40:, 0, 3]) == pytest.approx(0.5, abs=0.01)
    assert np.ptp(T[40:, 1, 3]) == pytest.approx(0.24, abs=0.01)
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert step.max() < 0.015  # no jump, at the join either
    with pytest.raises(SimulationError, match="move_frames"):
        map_sweep(30, move_frames=40)
