"""Parquet tables: one schema per table, defined once here, written atomically.

Every table softpipe writes is described by a :class:`TableSchema` in :data:`SCHEMAS`. The
file metadata carries ``softpipe.schema`` (table name), ``softpipe.schema_version`` and, for
pose tables, ``softpipe.frames`` (the frame pair, e.g. ``S0->C``: poses of C in S0).
``schemas/<name>.schema.json`` is the exported copy (``softpipe schemas export``); a test fails
when it is stale.

Atomic output: :func:`atomic_path` yields a temporary sibling path and renames it over the
target only when the block succeeds, so a failed stage never leaves a partial file.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from softpipe.atomic import atomic_path
from softpipe.errors import TableError

_ARROW_TYPES: dict[str, pa.DataType] = {
    "int8": pa.int8(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float64": pa.float64(),
    "bool": pa.bool_(),
    "string": pa.string(),
}


@dataclass(frozen=True)
class Column:
    name: str
    dtype: str  # a key of _ARROW_TYPES
    description: str
    unit: str = ""
    nullable: bool = False


@dataclass(frozen=True)
class TableSchema:
    name: str
    version: int
    description: str
    columns: tuple[Column, ...]
    frames: str = ""  # frame pair of the pose columns, "" when the table holds no poses
    extra_metadata: Mapping[str, str] = field(default_factory=dict)

    @property
    def column_names(self) -> list[str]:
        return [c.name for c in self.columns]

    def arrow_schema(self) -> pa.Schema:
        return pa.schema([pa.field(c.name, _ARROW_TYPES[c.dtype], nullable=c.nullable) for c in self.columns])

    def to_json(self) -> dict[str, Any]:
        return {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": f"softpipe table '{self.name}'",
            "description": self.description,
            "x-softpipe-schema-version": self.version,
            "x-softpipe-frames": self.frames,
            "type": "object",
            "properties": {
                c.name: {
                    "type": _json_type(c.dtype) if not c.nullable else [_json_type(c.dtype), "null"],
                    "x-arrow-type": c.dtype,
                    "description": c.description + (f" [{c.unit}]" if c.unit else ""),
                }
                for c in self.columns
            },
            "required": [c.name for c in self.columns],
            "additionalProperties": False,
        }


def _json_type(dtype: str) -> str:
    if dtype.startswith("int"):
        return "integer"
    if dtype.startswith("float"):
        return "number"
    if dtype == "bool":
        return "boolean"
    return "string"


def _pose_columns(prefix: str, frames: str) -> tuple[Column, ...]:
    names = ("tx", "ty", "tz", "qw", "qx", "qy", "qz")
    out = []
    for n in names:
        unit = "m" if n.startswith("t") else ""
        kind = "translation" if n.startswith("t") else "unit quaternion component (qw >= 0)"
        # Nullable: a frame without a pose is stored as null and read back as NaN.
        desc = f"{kind} of the pose {frames}; null (NaN when read) where there is no pose"
        out.append(Column(prefix + n, "float64", desc, unit, nullable=True))
    return tuple(out)


SCHEMAS: dict[str, TableSchema] = {}


def register(schema: TableSchema) -> TableSchema:
    SCHEMAS[schema.name] = schema
    return schema


FRAMES = register(
    TableSchema(
        name="frames",
        version=1,
        description="One row per decoded video frame of each camera; no pixels are stored.",
        columns=(
            Column("camera", "string", "camera name from trial.yaml"),
            Column("frame", "int64", "0-based index of the frame in decode order"),
            Column("pts", "int64", "presentation timestamp in the stream's time base"),
            Column("t_camera_ns", "int64", "frame time on the camera clock", "ns"),
            Column("t_ns", "int64", "frame time on the reference (motion-capture) clock", "ns"),
            Column("dropped_before", "int64", "frames missing between this frame and the previous one"),
        ),
    )
)

MOCAP = register(
    TableSchema(
        name="mocap",
        version=1,
        description="Motion-capture rigid-body poses at the native rate, in the mocap world W.",
        frames="W->B",
        columns=(
            Column("body", "string", "rigid-body name (Motive) or topic (ROS)"),
            Column("sample", "int64", "0-based sample index in the source file"),
            Column("t_ns", "int64", "sample time on the motion-capture clock", "ns"),
            # Untracked samples keep their row; Arrow stores their NaN pose as null (NaN in pandas).
            *_pose_columns("", "of the body B in the mocap world W"),
            Column("valid", "bool", "false for occluded / missing samples (pose columns NaN / null)"),
        ),
    )
)

GROUNDTRUTH = register(
    TableSchema(
        name="groundtruth",
        version=1,
        description="Ground-truth camera poses T_S0_C at each video frame, interpolated from mocap.",
        frames="S0->C",
        columns=(
            Column("camera", "string", "camera name from trial.yaml"),
            Column("frame", "int64", "0-based video frame index"),
            Column("t_ns", "int64", "frame time on the reference clock", "ns"),
            # Frames without ground truth keep their row; their NaN pose is stored as null.
            *_pose_columns("", "of the camera C in the robot base S0"),
            Column("valid", "bool", "false outside the mocap span or inside a long gap (pose NaN / null)"),
        ),
    )
)

SLAM = register(
    TableSchema(
        name="slam",
        version=2,
        description=(
            "Per-frame SLAM output: pose in the SLAM frame and moved into S0, and the camera "
            "orientation bridged by rotation-only visual odometry where SLAM gave no pose."
        ),
        frames="SLAM->C, S0->C",
        columns=(
            Column("backend", "string", "SLAM backend name"),
            Column("run", "int64", "index of the kept run"),
            Column("camera", "string", "camera name"),
            Column("frame", "int64", "0-based video frame index"),
            Column("t_ns", "int64", "frame time on the reference clock", "ns"),
            Column("state", "string", "tracking state: not_initialized, ok, recently_lost, lost, other_map"),
            Column("tracked_points", "int64", "map points tracked in this frame"),
            *_pose_columns("slam_", "of the camera in the SLAM frame (unscaled)"),
            *_pose_columns("s0_", "of the camera in S0 (scaled)"),
            Column(
                "bridged",
                "bool",
                "true where SLAM gave no usable pose and the orientation comes from rotation-only "
                "visual odometry (bridged_q* columns); the projection fits these frames on rotation",
            ),
            *tuple(
                Column(
                    f"bridged_{n}",
                    "float64",
                    "unit quaternion component (qw >= 0) of the bridged orientation R_S0_C; "
                    "null (NaN when read) where not bridged",
                    "",
                    nullable=True,
                )
                for n in ("qw", "qx", "qy", "qz")
            ),
        ),
    )
)

SHAPE = register(
    TableSchema(
        name="shape",
        version=1,
        description="PCC configuration per segment per frame from the projection (Algorithm 1).",
        frames="S0->C",
        columns=(
            Column("frame", "int64", "0-based video frame index"),
            Column("t_ns", "int64", "frame time on the reference clock", "ns"),
            Column("segment", "string", "segment name"),
            Column("camera", "string", "camera fitted on this segment"),
            Column("dx", "float64", "Delta_x of the segment; null where not projected", "m", nullable=True),
            Column("dy", "float64", "Delta_y of the segment; null where not projected", "m", nullable=True),
            Column("dl", "float64", "elongation delta L; null where not projected", "m", nullable=True),
            Column(
                "cost", "float64", "final cost f_t + lambda_R f_R; null where not projected", nullable=True
            ),
            Column("converged", "bool", "whether the solver converged"),
            *_pose_columns("", "of the projected camera C in S0"),
        ),
    )
)

BACKBONE = register(
    TableSchema(
        name="backbone",
        version=1,
        description="Backbone points of the estimated shape, sampled along every segment, in S0.",
        columns=(
            Column("frame", "int64", "0-based video frame index"),
            Column("segment", "string", "segment name"),
            Column("s", "float64", "arc length from the robot base", "m"),
            Column("x", "float64", "backbone point x in S0", "m"),
            Column("y", "float64", "backbone point y in S0", "m"),
            Column("z", "float64", "backbone point z in S0", "m"),
        ),
    )
)


SERIES = register(
    TableSchema(
        name="series",
        version=1,
        description=(
            "Per-frame camera poses of one trial for plots, long format: ground truth, SLAM in S0 "
            "and projected, one row per camera, frame and kind (written by evaluate)."
        ),
        frames="S0->C",
        columns=(
            Column("camera", "string", "camera name"),
            Column("frame", "int64", "0-based video frame index"),
            Column("t_ns", "int64", "frame time on the reference clock", "ns"),
            Column("kind", "string", "groundtruth, slam or projected"),
            *_pose_columns("", "of the camera C in S0"),
            Column("valid", "bool", "false where this kind has no pose for the frame"),
        ),
    )
)

SNAPSHOTS = register(
    TableSchema(
        name="snapshots",
        version=1,
        description=(
            "Backbone points at a few instants for the 3-D shape figure: the estimate, and the "
            "truth where a simulated trial provides it (written by evaluate)."
        ),
        columns=(
            Column("frame", "int64", "0-based video frame index"),
            Column("kind", "string", "estimate or truth"),
            Column("segment", "string", "segment name"),
            Column("s", "float64", "arc length from the robot base", "m"),
            Column("x", "float64", "backbone point x in S0", "m"),
            Column("y", "float64", "backbone point y in S0", "m"),
            Column("z", "float64", "backbone point z in S0", "m"),
        ),
    )
)


# --------------------------------------------------------------------------- atomic output


def json_safe(obj: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays become numbers/lists, NaN/inf become None, other
    objects (paths, enums) their text."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, str | int | bool) or obj is None:
        return obj
    return str(obj)


def write_json(path: Path | str, obj: Any) -> Path:
    """Write JSON atomically (sorted keys, 2-space indent, NaN refused)."""
    path = Path(path)
    text = json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path


def write_table(
    path: Path | str,
    schema: TableSchema,
    data: pd.DataFrame | Mapping[str, Any],
    metadata: Mapping[str, str] | None = None,
) -> Path:
    """Validate ``data`` against ``schema`` and write it as Parquet, atomically."""
    path = Path(path)
    df = data if isinstance(data, pd.DataFrame) else pd.DataFrame(dict(data))
    missing = [c for c in schema.column_names if c not in df.columns]
    extra = [c for c in df.columns if c not in schema.column_names]
    if missing or extra:
        raise TableError(
            f"{path}: table '{schema.name}' columns do not match its schema "
            f"(missing: {missing or 'none'}, unexpected: {extra or 'none'})"
        )
    try:
        table = pa.Table.from_pandas(
            df[schema.column_names], schema=schema.arrow_schema(), preserve_index=False
        )
    except (pa.ArrowInvalid, pa.ArrowTypeError, ValueError) as err:
        raise TableError(f"{path}: data does not fit table '{schema.name}': {err}") from err
    meta = {
        "softpipe.schema": schema.name,
        "softpipe.schema_version": str(schema.version),
        "softpipe.frames": schema.frames,
        **dict(schema.extra_metadata),
        **dict(metadata or {}),
    }
    table = table.replace_schema_metadata({k.encode(): str(v).encode() for k, v in meta.items()})
    with atomic_path(path, suffix=".parquet") as tmp:
        pq.write_table(table, tmp)
    return path


def read_table(path: Path | str, schema: TableSchema) -> tuple[pd.DataFrame, dict[str, str]]:
    """Read a table written by :func:`write_table`, checking its schema name, version and columns."""
    path = Path(path)
    if not path.is_file():
        raise TableError(f"{path}: table '{schema.name}' not found")
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as err:
        raise TableError(f"{path}: not a readable Parquet file: {err}") from err
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    name, version = meta.get("softpipe.schema"), meta.get("softpipe.schema_version")
    if name != schema.name or version != str(schema.version):
        raise TableError(
            f"{path}: expected table '{schema.name}' version {schema.version}, "
            f"found '{name}' version {version}"
        )
    missing = [c for c in schema.column_names if c not in table.column_names]
    if missing:
        raise TableError(f"{path}: table '{schema.name}' lacks columns {missing}")
    return table.to_pandas(), meta


def export_schemas(out_dir: Path | str, extra: Mapping[str, Mapping[str, Any]] | None = None) -> list[Path]:
    """Write ``<name>.json`` for every table schema (and any extra JSON schemas) into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    docs: dict[str, Mapping[str, Any]] = {name: s.to_json() for name, s in SCHEMAS.items()}
    docs.update(extra or {})
    for name, doc in sorted(docs.items()):
        written.append(write_json(out / f"{name}.schema.json", doc))
    return written
