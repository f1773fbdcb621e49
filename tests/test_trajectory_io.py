"""softpipe.sources.trajectory: TUM / EuRoC / KITTI readers and writers on small hand-written files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from evo.tools import file_interface
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError, TrajectoryFileError
from softpipe.sources.trajectory import (
    Trajectory,
    detect_format,
    read_euroc,
    read_kitti,
    read_trajectory,
    read_tum,
    write_euroc,
    write_kitti,
    write_tum,
)

S45 = np.sqrt(0.5)
RZ90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # 90 degrees about z: x -> y

TUM_TEXT = f"""# ground truth trajectory
# timestamp tx ty tz qx qy qz qw

1403636579.763555584 1.0 2.0 3.0 0 0 0 1
1403636579.813555456 1.5 2.0 3.0 0 0 {S45} {S45}
1403636579.863555328\t2.0 2.0 3.0 0 0 0 -1
"""


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def random_trajectory(n: int = 25, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3))
    t = 1_700_000_000_123_456_789 + np.cumsum(rng.integers(1, 50_000_000, n))
    return Trajectory(t.astype(np.int64), T)


# ----------------------------------------------------------------------------- TUM


def test_read_tum(tmp_path: Path) -> None:
    traj = read_tum(write(tmp_path, "gt.tum", TUM_TEXT))
    assert len(traj) == 3
    # Exact ns from the decimal text (float64 seconds would be off by ~100 ns here).
    assert traj.t_ns.tolist() == [1403636579763555584, 1403636579813555456, 1403636579863555328]
    assert traj.positions.tolist() == [[1, 2, 3], [1.5, 2, 3], [2, 2, 3]]
    np.testing.assert_allclose(traj.rotations[0], np.eye(3), atol=1e-15)
    np.testing.assert_allclose(traj.rotations[1], RZ90, atol=1e-15)  # qx qy qz qw order
    np.testing.assert_allclose(traj.rotations[2], np.eye(3), atol=1e-15)  # q and -q: the same rotation


def test_tum_agrees_with_evo(tmp_path: Path) -> None:
    path = write_tum(tmp_path / "est.tum", random_trajectory())
    ours = read_tum(path)
    theirs = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(ours.t_s, theirs.timestamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ours.T, np.array(theirs.poses_se3), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("line", "message"),
    [
        (
            "1.0 1 2 3 0 0",
            r"bad.tum line 7: TUM rows have 8 numbers \(timestamp tx ty tz qx qy qz qw\), found 6",
        ),
        ("1.0 1 2 x 0 0 0 1", r"bad.tum line 7: 'x' is not a number"),
        ("1.0 1 2 nan 0 0 0 1", r"bad.tum line 7: found 'nan'; expected finite numbers"),
        ("abc 1 2 3 0 0 0 1", r"bad.tum line 7: timestamp 'abc' is not a number"),
        ("inf 1 2 3 0 0 0 1", r"bad.tum line 7: timestamp 'inf'; expected a finite number"),
        ("1.0 1 2 3 0 0 0 0", r"bad.tum line 7: zero quaternion; expected a unit quaternion"),
        ("0.2 1 2 3 0 0 0 1", r"bad.tum line 7: timestamp 0.200000000 s is not after the previous one"),
    ],
)
def test_tum_bad_line(tmp_path: Path, line: str, message: str) -> None:
    text = "# header\n0.1 0 0 0 0 0 0 1\n\n# note\n0.5 0 0 0 0 0 0 1\n0.7 0 0 0 0 0 0 1\n" + line + "\n"
    with pytest.raises(TrajectoryFileError, match=message):
        read_tum(write(tmp_path, "bad.tum", text))


def test_tum_empty_and_missing(tmp_path: Path) -> None:
    with pytest.raises(TrajectoryFileError, match=r"empty.tum: no poses found"):
        read_tum(write(tmp_path, "empty.tum", "# nothing\n\n"))
    with pytest.raises(TrajectoryFileError, match=r"missing.tum: trajectory file not found"):
        read_tum(tmp_path / "missing.tum")


# ----------------------------------------------------------------------------- EuRoC

EUROC_GT = (
    "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
    "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
    "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n"
    f"1403636580838555648,4.688319,-1.786938,0.783338,{S45},0,0,{S45},-0.027,0.009,-0.008,-0.002,0.02,0.07,-0.01,0.1,0.09\n"
    "1403636580843555328,4.688177,-1.786770,0.787142,1,0,0,0,-0.027,0.009,-0.008,-0.002,0.02,0.07,-0.01,0.1,0.09\n"
)


def test_read_euroc_groundtruth_csv(tmp_path: Path) -> None:
    traj = read_euroc(write(tmp_path, "data.csv", EUROC_GT))
    assert traj.t_ns.tolist() == [1403636580838555648, 1403636580843555328]
    assert traj.positions[0].tolist() == [4.688319, -1.786938, 0.783338]
    np.testing.assert_allclose(traj.rotations[0], RZ90, atol=1e-15)  # q_RS_w first
    ours = read_euroc(tmp_path / "data.csv")
    theirs = file_interface.read_euroc_csv_trajectory(str(tmp_path / "data.csv"))
    np.testing.assert_allclose(ours.T, np.array(theirs.poses_se3), rtol=0, atol=1e-12)


def test_euroc_columns_found_by_header_name(tmp_path: Path) -> None:
    text = (
        "#timestamp [ns],q_RS_x [],q_RS_y [],q_RS_z [],q_RS_w [],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m]\n"
        f"100,0,0,{S45},{S45},7,8,9\n"
    )
    traj = read_euroc(write(tmp_path, "reordered.csv", text))
    assert traj.positions[0].tolist() == [7, 8, 9]
    np.testing.assert_allclose(traj.rotations[0], RZ90, atol=1e-15)


def test_euroc_header_without_hash_and_no_header(tmp_path: Path) -> None:
    text = "timestamp,p_RS_R_x,p_RS_R_y,p_RS_R_z,q_RS_w,q_RS_x,q_RS_y,q_RS_z\n5,1,2,3,1,0,0,0\n"
    assert read_euroc(write(tmp_path, "a.csv", text)).t_ns.tolist() == [5]
    assert read_euroc(write(tmp_path, "b.csv", "5,1,2,3,1,0,0,0\n6,1,2,3,1,0,0,0\n")).t_ns.tolist() == [5, 6]


def test_read_orbslam3_euroc_export(tmp_path: Path) -> None:
    # ORB-SLAM3 SaveTrajectoryEuRoC: fixed notation, 1e9 * t, then tx ty tz qx qy qz qw.
    text = (
        f"1403636579763555584.000000 0.000000000 0.000000000 0.000000000 0 0 {S45} {S45}\n"
        "1403636579813555456.000000 0.010000000 0.002000000 -0.001000000 0 0 0 1\n"
    )
    path = write(tmp_path, "f_dataset-MH01_mono.txt", text)
    assert detect_format(path) == "euroc"
    traj = read_trajectory(path)
    assert traj.t_ns.tolist() == [1403636579763555584, 1403636579813555456]
    np.testing.assert_allclose(traj.rotations[0], RZ90, atol=1e-15)
    assert traj.positions[1].tolist() == [0.01, 0.002, -0.001]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("#timestamp,p_RS_R_x,p_RS_R_y\n1,2,3\n", r"short.csv line 2: EuRoC rows have at least 8"),
        ("1,2,3,4,5,6,7,x\n", r"short.csv line 1: 'x' is not a number"),
        (
            "timestamp,x,y,z,qw,qx,qy,qz\n1,2,3,4,1,0,0,0\n",
            r"short.csv line 1: header .* lacks EuRoC columns",
        ),
        (
            "1,0,0,0,1,0,0,0\n1,0,0,0,1,0,0,0\n",
            r"short.csv line 2: timestamp .* is not after the previous one",
        ),
    ],
)
def test_euroc_bad_input(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(TrajectoryFileError, match=message):
        read_euroc(write(tmp_path, "short.csv", text))


# ----------------------------------------------------------------------------- KITTI


def test_read_kitti(tmp_path: Path) -> None:
    text = "1 0 0 0.5 0 1 0 0 0 0 1 0\n0 -1 0 1 1 0 0 2 0 0 1 3\n0 -1 0 1 1 0 0 2 0 0 1 4\n"
    traj = read_kitti(write(tmp_path, "poses.txt", text), rate_hz=20.0)
    assert traj.t_ns.tolist() == [0, 50_000_000, 100_000_000]
    np.testing.assert_allclose(traj.rotations[1], RZ90, atol=1e-15)
    assert traj.positions.tolist() == [[0.5, 0, 0], [1, 2, 3], [1, 2, 4]]


def test_kitti_rounded_rotation_is_projected(tmp_path: Path) -> None:
    R = Rotation.from_rotvec([0.3, 0.2, -0.1]).as_matrix()
    row = np.c_[R, [1.0, 2.0, 3.0]].ravel()
    path = write(tmp_path, "rounded.kitti", " ".join(f"{v:.6e}" for v in row) + "\n")
    traj = read_trajectory(path)
    np.testing.assert_allclose(traj.rotations[0], R, atol=2e-6)
    np.testing.assert_allclose(traj.rotations[0].T @ traj.rotations[0], np.eye(3), atol=1e-14)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1 0 0 0 0 1 0 0 0 0 1\n", r"bad.kitti line 1: KITTI rows have 12 numbers .*found 11"),
        ("2 0 0 0 0 1 0 0 0 0 1 0\n", r"bad.kitti line 1: the 3x3 block is not a rotation"),
        ("-1 0 0 0 0 1 0 0 0 0 1 0\n", r"bad.kitti line 1: the 3x3 block is not a rotation .*det = -1"),
    ],
)
def test_kitti_bad_input(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(TrajectoryFileError, match=message):
        read_kitti(write(tmp_path, "bad.kitti", text))


def test_kitti_bad_rate(tmp_path: Path) -> None:
    with pytest.raises(ArgumentError, match=r"rate_hz: expected a positive frame rate in Hz, found 0"):
        read_kitti(write(tmp_path, "ok.kitti", "1 0 0 0 0 1 0 0 0 0 1 0\n"), rate_hz=0)


# ----------------------------------------------------------------------------- detection and round trips


@pytest.mark.parametrize(
    ("name", "text", "fmt"),
    [
        ("a.tum", "1e13 0 0 0 0 0 0 1\n", "tum"),  # the extension wins over the magnitude
        ("a.kitti", "1 0 0 0 0 1 0 0 0 0 1 0\n", "kitti"),
        ("a.csv", "1 0 0 0 1 0 0 0\n", "euroc"),
        ("a.txt", "# c\n1.5 0 0 0 0 0 0 1\n", "tum"),
        ("a.txt", "1500000000000000000 0 0 0 0 0 0 1\n", "euroc"),
        ("a.txt", "15,0,0,0,1,0,0,0\n", "euroc"),
        ("a", "1 0 0 0 0 1 0 0 0 0 1 0\n", "kitti"),
    ],
)
def test_detect_format(tmp_path: Path, name: str, text: str, fmt: str) -> None:
    assert detect_format(write(tmp_path, name, text)) == fmt


def test_detect_format_fails_clearly(tmp_path: Path) -> None:
    with pytest.raises(TrajectoryFileError, match=r"odd.txt line 1: cannot tell the format from 5 fields"):
        detect_format(write(tmp_path, "odd.txt", "1 2 3 4 5\n"))
    with pytest.raises(ArgumentError, match=r"fmt: expected one of tum, euroc, kitti or None, found 'g2o'"):
        read_trajectory(write(tmp_path, "x.tum", "1 0 0 0 0 0 0 1\n"), fmt="g2o")


def test_round_trips(tmp_path: Path) -> None:
    traj = random_trajectory()
    for writer, reader, name in ((write_tum, read_tum, "t.tum"), (write_euroc, read_euroc, "t.csv")):
        back = reader(writer(tmp_path / name, traj))
        assert back.t_ns.tolist() == traj.t_ns.tolist()  # exact ns
        np.testing.assert_allclose(back.T, traj.T, rtol=0, atol=1e-15)
    back = read_kitti(write_kitti(tmp_path / "t.kitti", traj))
    np.testing.assert_allclose(back.T, traj.T, rtol=0, atol=1e-15)
    # evo reads what softpipe writes.
    theirs = file_interface.read_euroc_csv_trajectory(str(tmp_path / "t.csv"))
    np.testing.assert_allclose(np.array(theirs.poses_se3), traj.T, rtol=0, atol=1e-12)


def test_negative_and_small_stamps_round_trip(tmp_path: Path) -> None:
    traj = Trajectory(np.array([-1_500_000_000, -1, 0, 7], dtype=np.int64), np.tile(np.eye(4), (4, 1, 1)))
    assert read_tum(write_tum(tmp_path / "n.tum", traj)).t_ns.tolist() == [-1_500_000_000, -1, 0, 7]


# ----------------------------------------------------------------------------- the Trajectory itself


def test_trajectory_validation() -> None:
    eye = np.tile(np.eye(4), (3, 1, 1))
    with pytest.raises(ArgumentError, match=r"t_ns: expected a non-empty 1-D integer array of ns"):
        Trajectory(np.array([0.0, 1.0, 2.0]), eye)
    with pytest.raises(
        ArgumentError, match=r"T: expected shape \(3, 4, 4\) to match t_ns, found \(2, 4, 4\)"
    ):
        Trajectory(np.arange(3), eye[:2])
    with pytest.raises(ArgumentError, match=r"t_ns: timestamps must increase strictly; entry 2"):
        Trajectory(np.array([0, 5, 5]), eye)
    bad = eye.copy()
    bad[1, 0, 0] = 3.0
    with pytest.raises(ArgumentError, match=r"T \(rotation block\): not a rotation matrix"):
        Trajectory(np.arange(3), bad)


def test_trajectory_is_read_only() -> None:
    traj = random_trajectory(5)
    with pytest.raises(ValueError, match="read-only"):
        traj.T[0, 0, 3] = 1.0
    q = np.tile([1.0, 0, 0, 0], (2, 1))
    from_pose = Trajectory.from_pose7([1, 2], np.c_[np.zeros((2, 3)), 2 * q])  # normalised
    np.testing.assert_allclose(from_pose.rotations, np.tile(np.eye(3), (2, 1, 1)))
