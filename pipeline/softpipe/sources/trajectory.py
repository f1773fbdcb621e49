"""Trajectory files: TUM, EuRoC (CSV and ORB-SLAM3's space-separated export) and KITTI.

A :class:`Trajectory` is timestamps ``t_ns`` (int64 nanoseconds, strictly increasing) and poses
``T`` (N, 4, 4), ``T_W_C``: the pose of the tracked frame C in the file's world frame W, metres.

Formats (rows; ``#`` starts a comment line; blank lines are skipped; line numbers in errors are
1-based lines of the file):

``tum``
    ``timestamp tx ty tz qx qy qz qw``, whitespace-separated, timestamp in seconds (TUM RGB-D,
    ORB-SLAM3 ``SaveTrajectoryTUM``, evo).
``euroc``
    (a) EuRoC ground-truth / vicon CSV: comma-separated, at least 8 columns, timestamp in ns, then
    ``p_RS_R_x, p_RS_R_y, p_RS_R_z, q_RS_w, q_RS_x, q_RS_y, q_RS_z`` (scalar first), optional header
    ``#timestamp [ns], p_RS_R_x [m], ...``; when a header names the columns, they are found by name,
    so reordered or extra columns (velocities, biases) are fine.
    (b) ORB-SLAM3 ``SaveTrajectoryEuRoC``: whitespace-separated ``timestamp tx ty tz qx qy qz qw`` with
    the timestamp in ns, printed as ``1e9 * t`` in fixed notation (``1403636579763555584.000000``).
``kitti``
    12 numbers a line, the row-major first three rows of ``T``; no timestamps: pose k gets
    ``t0_ns + round(k * 1e9 / rate_hz)``. Rotation blocks printed with few digits are projected onto
    the nearest rotation (SVD) when within 1e-4 of orthonormal, refused beyond that.

Detection (:func:`read_trajectory` with ``fmt=None``): extension ``.tum`` -> tum, ``.kitti`` -> kitti,
``.csv`` -> euroc; otherwise the first data line decides: a comma -> euroc CSV; 12 fields -> kitti;
8 fields -> tum when the first timestamp is below 1e12, else ORB-SLAM3 euroc in ns (1e12 s is 31 700
years, so a timestamp that large is nanoseconds). Nanosecond files whose stamps start near 0 cannot
be told from seconds: pass ``fmt="euroc"``.

Timestamps are parsed from their decimal text (``decimal.Decimal``), so ``1403636579.763555584`` s is
exactly ``1403636579763555584`` ns rather than the nearest float64.
"""

from __future__ import annotations

import decimal
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from softpipe.errors import ArgumentError, TrajectoryFileError
from softpipe.geometry import (
    check_transform,
    matrix_from_quat_wxyz,
    pose7_from_transform,
    transform_from_pose7,
)
from softpipe.sources.tables import atomic_path

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

FORMATS: tuple[str, ...] = ("tum", "euroc", "kitti")
NS_THRESHOLD = 1e12  # a timestamp at or above this in an 8-column text file is taken as ns
KITTI_ORTHO_TOL = 1e-4
_EUROC_NAMES = ("p_rs_r_x", "p_rs_r_y", "p_rs_r_z", "q_rs_w", "q_rs_x", "q_rs_y", "q_rs_z")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Timed poses: ``t_ns`` int64 (N,) strictly increasing ns; ``T`` float64 (N, 4, 4) rigid transforms.

    Validated on construction (shapes, finite, rotations orthonormal to 1e-6, increasing stamps);
    arrays are copied and made read-only.
    """

    t_ns: IntArray
    T: FloatArray

    def __post_init__(self) -> None:
        t = np.asarray(self.t_ns)
        if t.ndim != 1 or t.size == 0 or not np.issubdtype(t.dtype, np.integer):
            raise ArgumentError(
                f"t_ns: expected a non-empty 1-D integer array of ns, found {t.dtype} {t.shape}"
            )
        T = np.asarray(self.T, dtype=np.float64)
        if T.shape != (len(t), 4, 4):
            raise ArgumentError(f"T: expected shape ({len(t)}, 4, 4) to match t_ns, found {T.shape}")
        check_transform("T", T)
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            k = int(bad[0]) + 1
            raise ArgumentError(
                f"t_ns: timestamps must increase strictly; entry {k} is {int(t[k])} ns "
                f"after {int(t[k - 1])} ns"
            )
        t = t.astype(np.int64, copy=True)
        T = T.copy()
        t.flags.writeable = False
        T.flags.writeable = False
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "T", T)

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def positions(self) -> FloatArray:
        """Positions (N, 3), metres."""
        return self.T[:, :3, 3]

    @property
    def rotations(self) -> FloatArray:
        """Rotations (N, 3, 3)."""
        return self.T[:, :3, :3]

    @property
    def t_s(self) -> FloatArray:
        """Timestamps as float seconds (for display only)."""
        return self.t_ns.astype(np.float64) / 1e9

    @classmethod
    def from_pose7(cls, t_ns: ArrayLike, pose7: ArrayLike) -> Trajectory:
        """From poses (N, 7) laid out ``tx, ty, tz, qw, qx, qy, qz`` (quaternions are normalised)."""
        return cls(np.asarray(t_ns), transform_from_pose7(pose7))


# ----------------------------------------------------------------------------- parsing helpers


def _data_lines(path: Path) -> Iterator[tuple[int, str]]:
    """(1-based line number, stripped text) of every non-blank, non-comment line."""
    try:
        text = path.read_text(encoding="utf-8-sig")  # -sig: tolerate a UTF-8 byte-order mark
    except FileNotFoundError as err:
        raise TrajectoryFileError(f"{path}: trajectory file not found") from err
    except (OSError, UnicodeDecodeError) as err:
        raise TrajectoryFileError(f"{path}: cannot be read as text: {err}") from err
    for number, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if s and not s.startswith("#"):
            yield number, s


def _floats(path: Path, number: int, fields: list[str]) -> list[float]:
    out = []
    for f in fields:
        try:
            v = float(f)
        except ValueError:
            raise TrajectoryFileError(f"{path} line {number}: {f!r} is not a number") from None
        if not np.isfinite(v):
            raise TrajectoryFileError(f"{path} line {number}: found {f!r}; expected finite numbers")
        out.append(v)
    return out


def _ns_from_text(path: Path, number: int, text: str, unit_ns: int) -> int:
    """Exact integer ns from a decimal timestamp in seconds (unit_ns=1e9) or ns (unit_ns=1)."""
    try:
        value = decimal.Decimal(text)
    except decimal.InvalidOperation:
        raise TrajectoryFileError(f"{path} line {number}: timestamp {text!r} is not a number") from None
    if not value.is_finite():
        raise TrajectoryFileError(f"{path} line {number}: timestamp {text!r}; expected a finite number")
    return int((value * unit_ns).to_integral_value(rounding=decimal.ROUND_HALF_EVEN))


def _build(path: Path, numbers: list[int], t_ns: list[int], T: FloatArray) -> Trajectory:
    if not numbers:
        raise TrajectoryFileError(f"{path}: no poses found (only comments or blank lines)")
    t = np.asarray(t_ns, dtype=np.int64)
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise TrajectoryFileError(
            f"{path} line {numbers[k]}: timestamp {t[k] / 1e9:.9f} s is not after the previous one "
            f"({t[k - 1] / 1e9:.9f} s on line {numbers[k - 1]}); expected strictly increasing timestamps"
        )
    return Trajectory(t, T)


def _quat_pose(path: Path, numbers: list[int], xyz: FloatArray, q_wxyz: FloatArray) -> FloatArray:
    norms = np.linalg.norm(q_wxyz, axis=1)
    bad = np.flatnonzero(norms < 1e-9)
    if bad.size:
        raise TrajectoryFileError(
            f"{path} line {numbers[int(bad[0])]}: zero quaternion; expected a unit quaternion"
        )
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    T[:, :3, :3] = matrix_from_quat_wxyz(q_wxyz)  # normalises, as evo does
    T[:, :3, 3] = xyz
    return T


# ----------------------------------------------------------------------------- readers


def _read_8_columns(path: Path, fmt: str, unit_ns: int) -> Trajectory:
    numbers: list[int] = []
    stamps: list[int] = []
    rows: list[list[float]] = []
    for number, line in _data_lines(path):
        fields = line.split()
        if len(fields) != 8:
            raise TrajectoryFileError(
                f"{path} line {number}: {fmt} rows have 8 numbers (timestamp tx ty tz qx qy qz qw), "
                f"found {len(fields)}"
            )
        stamps.append(_ns_from_text(path, number, fields[0], unit_ns))
        rows.append(_floats(path, number, fields[1:]))
        numbers.append(number)
    if not numbers:
        raise TrajectoryFileError(f"{path}: no poses found (only comments or blank lines)")
    mat = np.asarray(rows)
    T = _quat_pose(path, numbers, mat[:, :3], mat[:, [6, 3, 4, 5]])
    return _build(path, numbers, stamps, T)


def read_tum(path: Path | str) -> Trajectory:
    """Read a TUM file: ``timestamp tx ty tz qx qy qz qw`` a line, timestamp in seconds."""
    return _read_8_columns(Path(path), "TUM", 1_000_000_000)


def read_euroc(path: Path | str) -> Trajectory:
    """Read an EuRoC CSV (comma-separated, ns, ``q_RS_w`` first) or ORB-SLAM3's EuRoC text export.

    The variant is chosen by the first data line: with a comma it is the CSV, else the
    space-separated ``timestamp[ns] tx ty tz qx qy qz qw`` of ORB-SLAM3.
    """
    path = Path(path)
    first = next(_data_lines(path), None)
    if first is not None and "," not in first[1]:
        return _read_8_columns(path, "ORB-SLAM3 EuRoC", 1)
    return _read_euroc_csv(path)


def _euroc_columns(path: Path) -> tuple[list[int], int | None]:
    """Column indices (timestamp, px, py, pz, qw, qx, qy, qz) and the header's line number, if any.

    The header is the first ``#`` line that names every ``p_RS_R_*`` / ``q_RS_*`` column, or a
    first data line that does not start with a number (a header written without ``#``).
    """
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError as err:
        raise TrajectoryFileError(f"{path}: trajectory file not found") from err
    except (OSError, UnicodeDecodeError) as err:
        raise TrajectoryFileError(f"{path}: cannot be read as text: {err}") from err
    for number, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        names = [n.strip().lstrip("#").split("[")[0].strip().lower() for n in s.split(",")]
        if s.startswith("#") and not all(n in names for n in _EUROC_NAMES):
            continue  # a free-text comment, not the column header
        if not s.startswith("#"):
            try:
                float(names[0])
            except ValueError:
                pass  # a header line without '#'
            else:
                return list(range(8)), None
        if not all(n in names for n in _EUROC_NAMES):
            raise TrajectoryFileError(
                f"{path} line {number}: header {s!r} lacks EuRoC columns; expected "
                f"{', '.join(_EUROC_NAMES)} (any case, units in brackets)"
            )
        return [0] + [names.index(n) for n in _EUROC_NAMES], number
    return list(range(8)), None


def _read_euroc_csv(path: Path) -> Trajectory:
    cols, header = _euroc_columns(path)
    need = max(cols) + 1
    numbers: list[int] = []
    stamps: list[int] = []
    rows: list[list[float]] = []
    for number, line in _data_lines(path):
        if number == header:
            continue
        fields = [f.strip() for f in line.split(",")]
        if len(fields) < need:
            raise TrajectoryFileError(
                f"{path} line {number}: EuRoC rows have at least {need} comma-separated numbers "
                f"(timestamp [ns], p_RS_R_x/y/z [m], q_RS_w/x/y/z), found {len(fields)}"
            )
        stamps.append(_ns_from_text(path, number, fields[cols[0]], 1))
        rows.append(_floats(path, number, [fields[c] for c in cols[1:]]))
        numbers.append(number)
    if not numbers:
        raise TrajectoryFileError(f"{path}: no poses found (only comments or blank lines)")
    mat = np.asarray(rows)
    return _build(path, numbers, stamps, _quat_pose(path, numbers, mat[:, :3], mat[:, 3:7]))


def read_kitti(path: Path | str, rate_hz: float = 10.0, t0_ns: int = 0) -> Trajectory:
    """Read a KITTI pose file (12 numbers a line); pose k is stamped ``t0_ns + round(k * 1e9 / rate_hz)``."""
    path = Path(path)
    if not np.isfinite(rate_hz) or rate_hz <= 0:
        raise ArgumentError(f"rate_hz: expected a positive frame rate in Hz, found {rate_hz!r}")
    numbers: list[int] = []
    rows: list[list[float]] = []
    for number, line in _data_lines(path):
        fields = line.split()
        if len(fields) != 12:
            raise TrajectoryFileError(
                f"{path} line {number}: KITTI rows have 12 numbers (a 3x4 matrix, row-major), "
                f"found {len(fields)}"
            )
        rows.append(_floats(path, number, fields))
        numbers.append(number)
    if not numbers:
        raise TrajectoryFileError(f"{path}: no poses found (only comments or blank lines)")
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :] = np.asarray(rows).reshape(-1, 3, 4)
    R = T[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((err > KITTI_ORTHO_TOL) | (det <= 0))
    if bad.size:
        k = int(bad[0])
        raise TrajectoryFileError(
            f"{path} line {numbers[k]}: the 3x3 block is not a rotation (max |R^T R - I| = {err[k]:.3g}, "
            f"det = {det[k]:.3g}); expected orthonormal with det +1"
        )
    # Printed digits leave the block slightly off SO(3); the nearest rotation (polar factor) is
    # what was meant, and downstream checks demand orthonormality to 1e-6.
    u, _, vt = np.linalg.svd(R)
    T[:, :3, :3] = u @ vt
    stamps = [int(t0_ns) + round(k * 1e9 / rate_hz) for k in range(len(rows))]
    return _build(path, numbers, stamps, T)


def detect_format(path: Path | str) -> str:
    """``tum``, ``euroc`` or ``kitti`` from the extension, else from the first data line (module docs)."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".tum":
        return "tum"
    if ext == ".kitti":
        return "kitti"
    if ext == ".csv":
        return "euroc"
    first = next(_data_lines(path), None)
    if first is None:
        raise TrajectoryFileError(f"{path}: no poses found (only comments or blank lines)")
    number, line = first
    if "," in line:
        return "euroc"
    fields = line.split()
    if len(fields) == 12:
        return "kitti"
    if len(fields) == 8:
        try:
            stamp = float(fields[0])
        except ValueError:
            raise TrajectoryFileError(
                f"{path} line {number}: timestamp {fields[0]!r} is not a number"
            ) from None
        return "euroc" if abs(stamp) >= NS_THRESHOLD else "tum"
    raise TrajectoryFileError(
        f"{path} line {number}: cannot tell the format from {len(fields)} fields; expected 8 "
        "(TUM, or ORB-SLAM3 EuRoC in ns), 12 (KITTI) or a comma-separated EuRoC CSV; pass the format"
    )


def read_trajectory(path: Path | str, fmt: str | None = None, kitti_rate_hz: float = 10.0) -> Trajectory:
    """Read a trajectory file in ``fmt`` (tum, euroc, kitti) or, when None, the detected format."""
    path = Path(path)
    if fmt is None:
        fmt = detect_format(path)
    fmt = fmt.lower()
    if fmt == "tum":
        return read_tum(path)
    if fmt == "euroc":
        return read_euroc(path)
    if fmt == "kitti":
        return read_kitti(path, rate_hz=kitti_rate_hz)
    raise ArgumentError(f"fmt: expected one of {', '.join(FORMATS)} or None, found {fmt!r}")


# ----------------------------------------------------------------------------- writers


def _format_seconds(t_ns: int) -> str:
    sign = "-" if t_ns < 0 else ""
    s, ns = divmod(abs(int(t_ns)), 1_000_000_000)
    return f"{sign}{s}.{ns:09d}"


def _pose_rows(traj: Trajectory) -> FloatArray:
    """(N, 7) ``tx ty tz qw qx qy qz``, qw >= 0."""
    return pose7_from_transform(traj.T)


def write_tum(path: Path | str, traj: Trajectory) -> Path:
    """Write ``timestamp tx ty tz qx qy qz qw`` (seconds with 9 decimals, exact ns), atomically."""
    path = Path(path)
    pose = _pose_rows(traj)
    lines = ["# timestamp[s] tx ty tz qx qy qz qw"]
    for t, p in zip(traj.t_ns, pose, strict=True):
        values = (p[0], p[1], p[2], p[4], p[5], p[6], p[3])
        lines.append(" ".join([_format_seconds(int(t)), *(repr(float(v)) for v in values)]))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def write_euroc(path: Path | str, traj: Trajectory) -> Path:
    """Write an EuRoC CSV: ``#timestamp [ns],p_RS_R_x [m],...,q_RS_w [],q_RS_x [],...``, atomically."""
    path = Path(path)
    pose = _pose_rows(traj)
    lines = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"]
    for t, p in zip(traj.t_ns, pose, strict=True):
        lines.append(",".join([str(int(t)), *(repr(float(v)) for v in p)]))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def write_kitti(path: Path | str, traj: Trajectory) -> Path:
    """Write a KITTI pose file (first three rows of each T, row-major); timestamps are not stored."""
    path = Path(path)
    lines = [" ".join(repr(float(v)) for v in T[:3, :].ravel()) for T in traj.T]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
