"""Motion-capture data model shared by the Motive CSV and ROS bag readers and writers.

A :class:`MocapData` holds what one motion-capture file recorded: rigid-body pose tracks
(:class:`BodyTrack`) and marker position tracks (:class:`MarkerTrack`), with the rate,
length unit and provenance of the source. Everything is already converted to SI at this
point: translations and positions in metres, times in int64 nanoseconds. Poses stay in the
motion-capture world ``W`` they were recorded in (Motive's default world is Y-up); no axis
is swapped here. Pose rows are ``(tx, ty, tz, qw, qx, qy, qz)``: the pose ``T_W_B`` of the
body ``B`` in ``W``, unit quaternion with ``qw >= 0``. Samples where a body or marker was
not tracked have ``valid == False`` and NaN in every value column (never zeros).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from softpipe.errors import ArgumentError
from softpipe.geometry import POSE_COLUMNS
from softpipe.sources.tables import MOCAP

BodyKind = Literal["rigid_body", "marker", "rigid_body_marker"]
MarkerKind = Literal["marker", "rigid_body_marker"]
_BODY_KINDS = ("rigid_body", "marker", "rigid_body_marker")
_MARKER_KINDS = ("marker", "rigid_body_marker")


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


def _times(name: str, t_ns: ArrayLike) -> NDArray[np.int64]:
    t = np.asarray(t_ns)
    if t.ndim != 1:
        raise ArgumentError(f"{name}: t_ns must have shape (N,), found {t.shape}")
    if t.size and not np.issubdtype(t.dtype, np.integer):
        raise ArgumentError(f"{name}: t_ns must be integer nanoseconds, found dtype {t.dtype}")
    return _readonly(t.astype(np.int64, copy=True))


def _values(name: str, field_name: str, values: ArrayLike, n: int, width: int) -> NDArray[np.float64]:
    arr = np.array(values, dtype=np.float64, copy=True)
    if arr.shape != (n, width):
        raise ArgumentError(f"{name}: {field_name} must have shape ({n}, {width}), found {arr.shape}")
    return arr


def _validity(name: str, valid: ArrayLike | None, values: NDArray[np.float64]) -> NDArray[np.bool_]:
    n = values.shape[0]
    if valid is None:
        ok = np.all(np.isfinite(values), axis=1)
    else:
        ok = np.array(valid, dtype=bool, copy=True)
        if ok.shape != (n,):
            raise ArgumentError(f"{name}: valid must have shape ({n},), found {ok.shape}")
        bad = ok & ~np.all(np.isfinite(values), axis=1)
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            raise ArgumentError(
                f"{name}: sample {i} is marked valid but holds non-finite values {values[i].tolist()}; "
                "expected finite values for valid samples"
            )
    # Invalid samples carry NaN, never zeros or stale values, so nothing downstream can use them by accident.
    if not ok.all():
        values[~ok] = np.nan
    return _readonly(ok)


@dataclass(frozen=True)
class BodyTrack:
    """Pose track of one motion-capture rigid body.

    Attributes:
        name: rigid-body name (Motive) or topic name (ROS; ``topic:child_frame`` for tf).
        t_ns: (N,) int64 sample times in ns on the motion-capture clock.
        pose: (N, 7) float64 ``(tx, ty, tz, qw, qx, qy, qz)``: the pose T_W_B in metres and a unit
            quaternion with qw >= 0; NaN rows where ``valid`` is False.
        valid: (N,) bool, False where the body was not tracked. When None at construction it is
            derived from the finiteness of ``pose``.
        kind: ``"rigid_body"`` for solved poses (``"marker"`` / ``"rigid_body_marker"`` are accepted
            for position-only sources converted to identity-rotation tracks).
        mean_marker_error_m: optional (N,) float64 mean marker residual in metres (Motive
            "Mean Marker Error" / "Error Per Marker"), NaN where not reported.
        frame_id: parent frame the pose is expressed in, when the source names it (ROS header frame_id).
    """

    name: str
    t_ns: NDArray[np.int64]
    pose: NDArray[np.float64]
    valid: NDArray[np.bool_] = None  # type: ignore[assignment]
    kind: BodyKind = "rigid_body"
    mean_marker_error_m: NDArray[np.float64] | None = None
    frame_id: str = ""

    def __post_init__(self) -> None:
        label = f"BodyTrack '{self.name}'"
        if self.kind not in _BODY_KINDS:
            raise ArgumentError(f"{label}: kind must be one of {_BODY_KINDS}, found {self.kind!r}")
        t = _times(label, self.t_ns)
        pose = _values(label, "pose", self.pose, t.size, 7)
        ok = _validity(label, self.valid, pose)
        if np.any(ok):
            # Whole-array arithmetic (invalid rows are NaN and stay NaN) is several times faster
            # than boolean-indexed copies on the long tracks a mocap file holds.
            quat = pose[:, 3:]
            norm = np.sqrt(np.einsum("ij,ij->i", quat, quat))
            worst = float(np.nanmax(np.abs(norm - 1.0)))
            if worst > 1e-3:
                raise ArgumentError(
                    f"{label}: quaternions must be unit length, found |q| off by up to {worst:.3g}"
                )
            quat /= np.where(quat[:, 0] < 0.0, -norm, norm)[:, None]
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "pose", _readonly(pose))
        object.__setattr__(self, "valid", ok)
        if self.mean_marker_error_m is not None:
            err = np.array(self.mean_marker_error_m, dtype=np.float64, copy=True).reshape(-1)
            if err.shape != (t.size,):
                raise ArgumentError(
                    f"{label}: mean_marker_error_m must have shape ({t.size},), found {err.shape}"
                )
            object.__setattr__(self, "mean_marker_error_m", _readonly(err))

    @classmethod
    def from_checked(
        cls,
        name: str,
        t_ns: NDArray[np.int64],
        pose: NDArray[np.float64],
        valid: NDArray[np.bool_],
        mean_marker_error_m: NDArray[np.float64] | None = None,
    ) -> BodyTrack:
        """A rigid-body track from arrays a reader has already checked, taken over without a copy.

        For readers of large files (a 400,000-row Motive export spends about a third of its
        post-parse time copying and re-checking what the reader just built). The caller guarantees
        what ``__post_init__`` would enforce: int64 ``t_ns`` (N,), float64 ``pose`` (N, 7) with unit
        quaternions, ``qw >= 0`` and NaN rows exactly where ``valid`` (N,) is False; the arrays are
        made read-only and must not be written afterwards. Only the shapes are checked here.
        """
        n = t_ns.shape[0]
        if pose.shape != (n, 7) or valid.shape != (n,) or t_ns.dtype != np.int64 or pose.dtype != np.float64:
            raise ArgumentError(
                f"BodyTrack '{name}': from_checked needs int64 t_ns (N,), float64 pose (N, 7) and "
                f"valid (N,); found {t_ns.dtype} {t_ns.shape}, {pose.dtype} {pose.shape}, {valid.shape}"
            )
        if mean_marker_error_m is not None and mean_marker_error_m.shape != (n,):
            raise ArgumentError(
                f"BodyTrack '{name}': mean_marker_error_m must have shape ({n},), "
                f"found {mean_marker_error_m.shape}"
            )
        track = object.__new__(cls)
        for key, value in (
            ("name", name),
            ("t_ns", _readonly(t_ns)),
            ("pose", _readonly(pose)),
            ("valid", _readonly(valid)),
            ("kind", "rigid_body"),
            ("mean_marker_error_m", None if mean_marker_error_m is None else _readonly(mean_marker_error_m)),
            ("frame_id", ""),
        ):
            object.__setattr__(track, key, value)
        return track

    def __len__(self) -> int:
        return int(self.t_ns.size)

    @property
    def gap_fraction(self) -> float:
        """Fraction of samples in which the body was not tracked (0 for an empty track)."""
        return float(1.0 - self.valid.mean()) if self.valid.size else 0.0


@dataclass(frozen=True)
class MarkerTrack:
    """Position track of one marker.

    Attributes:
        name: marker name as the source writes it (e.g. ``Unlabeled 1036``, ``RigidBody 01:Marker1``).
        t_ns: (N,) int64 sample times in ns.
        position: (N, 3) float64 position in W, metres; NaN where ``valid`` is False.
        valid: (N,) bool; derived from finiteness when None.
        kind: ``"marker"`` (reconstructed marker) or ``"rigid_body_marker"`` (the solver's expected
            position of a rigid body's marker).
        body: the rigid body the marker belongs to, when its name says so, else None.
        quality: optional (N,) float64 Motive "Marker Quality" (0..1), NaN where not reported.
    """

    name: str
    t_ns: NDArray[np.int64]
    position: NDArray[np.float64]
    valid: NDArray[np.bool_] = None  # type: ignore[assignment]
    kind: MarkerKind = "marker"
    body: str | None = None
    quality: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        label = f"MarkerTrack '{self.name}'"
        if self.kind not in _MARKER_KINDS:
            raise ArgumentError(f"{label}: kind must be one of {_MARKER_KINDS}, found {self.kind!r}")
        t = _times(label, self.t_ns)
        pos = _values(label, "position", self.position, t.size, 3)
        ok = _validity(label, self.valid, pos)
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "position", _readonly(pos))
        object.__setattr__(self, "valid", ok)
        if self.quality is not None:
            q = np.array(self.quality, dtype=np.float64, copy=True).reshape(-1)
            if q.shape != (t.size,):
                raise ArgumentError(f"{label}: quality must have shape ({t.size},), found {q.shape}")
            object.__setattr__(self, "quality", _readonly(q))

    def __len__(self) -> int:
        return int(self.t_ns.size)

    @property
    def gap_fraction(self) -> float:
        return float(1.0 - self.valid.mean()) if self.valid.size else 0.0


@dataclass(frozen=True)
class MocapData:
    """Everything one motion-capture file holds, in SI units, in the mocap world W.

    Attributes:
        source: the file or bag folder read.
        format: ``"motive_csv"``, ``"ros1"`` or ``"ros2"``.
        format_version: the source's own version string (Motive ``Format Version``, e.g. ``1.23``;
            ROS1 bag ``2.0``; rosbag2 metadata version).
        bodies: rigid-body pose tracks by name, in file order.
        markers: marker position tracks by name, in file order.
        rate_hz: nominal sample rate of the tracks (Motive: the export frame rate; ROS: the lowest
            per-topic median message rate).
        capture_rate_hz / export_rate_hz: Motive's two header rates; None for other sources.
        length_unit: the unit the source wrote (``m``, ``cm``, ``mm``); values here are in metres.
        length_unit_source: ``"header"`` when the source declares it (ROS: metres by REP 103),
            ``"inferred"`` when guessed from the data (see ``warnings``).
        rotation_type: ``Quaternion`` or a Motive Euler order (``XYZ``, ...), as read.
        start_time: ISO 8601 local capture start time (Motive) or UTC time of the first message
            (ROS), None when unknown.
        warnings: everything the reader assumed or repaired, one sentence each.
        header: the raw key/value header of the source (Motive header row; empty for ROS).
        frames: (N,) int64 Motive frame numbers of the rows (None for ROS).
    """

    source: Path
    format: str
    format_version: str
    bodies: dict[str, BodyTrack]
    markers: dict[str, MarkerTrack]
    rate_hz: float
    capture_rate_hz: float | None
    export_rate_hz: float | None
    length_unit: str
    length_unit_source: Literal["header", "inferred"]
    rotation_type: str
    start_time: str | None
    warnings: tuple[str, ...] = ()
    header: dict[str, str] = field(default_factory=dict)
    frames: NDArray[np.int64] | None = None


def mocap_table(data: MocapData) -> pd.DataFrame:
    """Rigid-body poses as a DataFrame matching :data:`softpipe.sources.tables.MOCAP`.

    One row per rigid body per sample, bodies in file order and samples in time order;
    ``sample`` is the 0-based index of the sample in that body's track. Untracked samples keep
    their row with ``valid=False`` and NaN pose columns. Only ``kind == "rigid_body"`` tracks
    are included (marker tracks have no orientation).
    """
    parts = []
    for name, body in data.bodies.items():
        if body.kind != "rigid_body":
            continue
        n = len(body)
        part = {
            "body": np.full(n, name, dtype=object),
            "sample": np.arange(n, dtype=np.int64),
            "t_ns": body.t_ns,
        }
        for i, col in enumerate(POSE_COLUMNS):
            part[col] = body.pose[:, i]
        part["valid"] = body.valid
        parts.append(pd.DataFrame(part))
    if not parts:
        return pd.DataFrame({c.name: pd.Series(dtype=_PANDAS_DTYPES[c.dtype]) for c in MOCAP.columns})
    df = pd.concat(parts, ignore_index=True)
    return df[MOCAP.column_names]


_PANDAS_DTYPES = {"string": object, "int64": np.int64, "float64": np.float64, "bool": bool}
