"""Replay backend: poses from TUM / EuRoC files matched to frames by time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError, ConfigError, TrajectoryFileError
from softpipe.slam import get_backend


def _poses(n: int) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.c_[np.linspace(0, 1, n), np.zeros(n), np.zeros(n)]).as_matrix()
    T[:, :3, 3] = np.c_[np.arange(n) * 0.01, np.zeros(n), np.ones(n)]
    return T


def _write_tum(path: Path, t_s: np.ndarray, T: np.ndarray) -> Path:
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # x y z w
    with path.open("w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, p, qq in zip(t_s, T[:, :3, 3], q, strict=True):
            f.write(
                f"{t:.9f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f}\n"
            )
    return path


def test_tum_nearest_within_tolerance(tmp_path: Path) -> None:
    T = _poses(10)
    # Poses every other frame at 30 fps, 2 ms late; frames 10..11 beyond the file's end.
    t = np.arange(0, 10) * (2 / 30) + 0.002
    f = _write_tum(tmp_path / "cam.tum", t, T)
    tr = get_backend("replay").run(((i, None) for i in range(22)), None, {"trajectory": f, "fps": 30.0})
    expect_ok = np.zeros(22, bool)
    expect_ok[0:20:2] = True
    assert (tr.state == "ok").tolist() == expect_ok.tolist()
    assert np.allclose(tr.T_slam_C[expect_ok], T, atol=1e-6)
    assert np.isnan(tr.T_slam_C[~expect_ok]).all()
    assert set(tr.state[~expect_ok]) == {"lost"}
    assert tr.info["matched"] == 10 and abs(tr.info["max_dt_s"] - 0.002) < 1e-6


def test_frame_times_mapping_and_tolerance(tmp_path: Path) -> None:
    T = _poses(3)
    f = _write_tum(tmp_path / "cam.tum", np.array([1.0, 2.0, 3.0]), T)
    times = {5: 1_000_000_000, 6: 2_040_000_000, 7: 3_000_000_000}
    tr = get_backend("replay").run(
        [(5, None), (6, None), (7, None)], None, {"trajectory": f, "frame_t_ns": times, "tolerance_s": 0.03}
    )
    assert tr.state.tolist() == ["ok", "lost", "ok"]
    assert np.allclose(tr.T_slam_C[2], T[2], atol=1e-6)


def test_euroc_file(tmp_path: Path) -> None:
    T = _poses(4)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    t_ns = 1_600_000_000_000_000_000 + np.arange(4) * 50_000_000
    lines = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"]
    for tt, p, qq in zip(t_ns, T[:, :3, 3], q, strict=True):
        lines.append(f"{tt},{p[0]},{p[1]},{p[2]},{qq[3]},{qq[0]},{qq[1]},{qq[2]}")
    f = tmp_path / "data.csv"
    f.write_text("\n".join(lines) + "\n")
    tr = get_backend("replay").run(
        ((i, None) for i in range(4)),
        None,
        {"trajectory": f, "format": "euroc", "fps": 20.0, "t0_ns": int(t_ns[0])},
    )
    assert tr.tracked_fraction == 1.0
    assert np.allclose(tr.T_slam_C, T, atol=1e-6)


def test_missing_trajectory_param() -> None:
    with pytest.raises(ConfigError, match=r"estimate\.replay\.trajectory: missing"):
        get_backend("replay").run([], None, {})


def test_unknown_param() -> None:
    with pytest.raises(ConfigError, match=r"unknown parameter\(s\) \['bogus'\]"):
        get_backend("replay").run([], None, {"bogus": 1})


def test_bad_file(tmp_path: Path) -> None:
    f = tmp_path / "bad.tum"
    f.write_text("0.0 1 2 3\n")
    with pytest.raises(TrajectoryFileError):
        get_backend("replay").run([(0, None)], None, {"trajectory": f, "format": "tum"})


def test_frame_times_too_short(tmp_path: Path) -> None:
    f = _write_tum(tmp_path / "cam.tum", np.array([0.0]), _poses(1))
    with pytest.raises(ArgumentError, match="holds 1 times; frame 3 asked for"):
        get_backend("replay").run([(0, None), (3, None)], None, {"trajectory": f, "frame_t_ns": [0]})


def test_negative_tolerance(tmp_path: Path) -> None:
    f = _write_tum(tmp_path / "cam.tum", np.array([0.0]), _poses(1))
    with pytest.raises(ArgumentError, match=r"tolerance_s: found -1\.0"):
        get_backend("replay").run([(0, None)], None, {"trajectory": f, "tolerance_s": -1.0})
