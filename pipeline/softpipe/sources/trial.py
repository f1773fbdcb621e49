"""The trial folder contract: ``trial.yaml`` as validated pydantic models, and its loader.

A trial folder (docs/trial-folder.md, DESIGN.md section 4) holds ``trial.yaml`` and the files it
names: one video (optional timestamps file, intrinsics) per camera and one motion-capture file.
:func:`load_trial` parses and validates ``trial.yaml``, resolves every relative path against the
trial folder, checks that the named files exist, and returns a :class:`Trial`. Every failure is a
:class:`~softpipe.errors.TrialError` naming the file, the line, the field path
(``cameras[0].segment``), what was found and what was expected.

Units are SI (m); quaternions are scalar-first ``(w, x, y, z)``. A mount ``{translation_m,
rotation_wxyz}`` is the transform ``T_a_b`` of the field that holds it: ``cameras[].mount`` is
``T_Sč_C``, ``groundtruth.bodies[].body_to_camera`` is ``T_B_C``, ``groundtruth.base.body_to_base``
is ``T_Bbase_S0`` and ``groundtruth.base.fixed`` is ``T_W_S0``.
"""

from __future__ import annotations

import math
import re
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from softpipe.errors import TrialError
from softpipe.geometry import FloatArray, transform_from_mount

if typing.TYPE_CHECKING:  # kinematics is a sibling core module; imported lazily in to_robot
    from softpipe.kinematics import Robot

TRIAL_FILE = "trial.yaml"
SCHEMA_VERSION = 1
# Quaternions typed by hand with 4-5 digits are off unit length by ~1e-5; anything further off is
# a typo, not rounding. Accepted ones are normalised.
QUAT_NORM_TOL = 1e-3

# Strict numbers: "0.11" (a quoted string) is refused instead of silently converted.
Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Name = Annotated[str, Field(min_length=1, pattern=r"^\S(.*\S)?$")]
TagValue = str | int | float


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Mount(_Model):
    """A rigid transform ``T_a_b``: translation in metres and unit quaternion (w, x, y, z)."""

    translation_m: tuple[Number, Number, Number] = (0.0, 0.0, 0.0)
    rotation_wxyz: tuple[Number, Number, Number, Number] = (1.0, 0.0, 0.0, 0.0)

    @field_validator("rotation_wxyz")
    @classmethod
    def _unit_quaternion(cls, q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        norm = math.sqrt(sum(c * c for c in q))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise ValueError(
                f"rotation_wxyz must be a unit quaternion (w, x, y, z): found norm {norm:.6g}, "
                f"expected 1 within {QUAT_NORM_TOL:g}"
            )
        w, x, y, z = (c / norm for c in q)
        return (w, x, y, z)

    def matrix(self) -> FloatArray:
        """The 4x4 homogeneous transform."""
        return transform_from_mount(self.translation_m, self.rotation_wxyz)

    @classmethod
    def from_matrix(cls, T: FloatArray) -> Mount:
        """The mount of a 4x4 rigid transform (quaternion canonicalised to w >= 0)."""
        from softpipe.geometry import pose7_from_transform

        p = pose7_from_transform(np.asarray(T, dtype=np.float64))
        return cls(translation_m=(p[0], p[1], p[2]), rotation_wxyz=(p[3], p[4], p[5], p[6]))


IDENTITY = Mount()


class SegmentSpec(_Model):
    """One PCC segment, base to tip."""

    name: Name
    length_m: Annotated[Number, Field(gt=0, description="rest length L0 of the segment, m")]
    delta_radius_m: Annotated[
        Number, Field(gt=0, description="radial distance d of the Delta arcs from the centerline, m")
    ]
    extensible: bool = Field(True, description="estimate the elongation dL; false pins dL = 0")


class RobotSpec(_Model):
    segments: list[SegmentSpec] = Field(min_length=1, description="segments from base to tip")


class CalibrationSpec(_Model):
    """The optional lateral calibration move at the start of a video (frames inclusive)."""

    first_frame: Annotated[int, Field(strict=True, ge=0)]
    last_frame: Annotated[int, Field(strict=True, ge=0)]
    baseline_m: Annotated[Number, Field(gt=0)] | None = None

    @model_validator(mode="after")
    def _ordered(self) -> CalibrationSpec:
        if self.last_frame < self.first_frame:
            raise ValueError(
                f"calibration.last_frame: found {self.last_frame}, expected >= first_frame "
                f"({self.first_frame})"
            )
        return self


class CameraSpec(_Model):
    name: Name
    segment: Name = Field(description="name of the segment the camera rides on")
    arc_length_m: Annotated[Number, Field(gt=0)] | None = Field(
        None, description="arc length l_c from the segment base, m (default: the segment's length)"
    )
    mount: Mount = Field(IDENTITY, description="T_Sč_C: camera in the centerline frame at l_c")
    video: Name = Field(description="video file (mp4 / mkv / raw h264), relative to the trial folder")
    timestamps: Name | None = Field(
        None, description="optional timestamps file (ms): picamera2 / mkvmerge v2"
    )
    intrinsics: Name = Field(description="intrinsics file (OpenCV or ROS camera_info YAML)")
    calibration: CalibrationSpec | None = None
    map_video: Name | None = Field(
        None,
        description="optional video of the scene by this camera, recorded before the trial while "
        "moved sideways as well as turned: ORB-SLAM3 maps the scene from it first and tracks the "
        "trial in that map (same resolution as the trial video)",
    )


class BaseSpec(_Model):
    """Where S0 is in W: a rigid body plus ``body_to_base`` (T_Bbase_S0), or ``fixed`` (T_W_S0)."""

    rigid_body: Name | None = None
    body_to_base: Mount | None = None
    fixed: Mount | None = None

    @model_validator(mode="after")
    def _one_of(self) -> BaseSpec:
        if (self.rigid_body is None) == (self.fixed is None):
            raise ValueError(
                "groundtruth.base: expected exactly one of 'rigid_body' (with optional 'body_to_base') "
                f"or 'fixed', found {'both' if self.fixed is not None else 'neither'}"
            )
        if self.fixed is not None and self.body_to_base is not None:
            raise ValueError(
                "groundtruth.base.body_to_base: only allowed with 'rigid_body', not with 'fixed'"
            )
        return self

    @property
    def T_B_S0(self) -> FloatArray:
        """T_Bbase_S0 (identity when not given); only meaningful with ``rigid_body``."""
        return (self.body_to_base or IDENTITY).matrix()


class BodySpec(_Model):
    camera: Name
    rigid_body: Name = Field(description="Motive rigid-body name or ROS topic")
    body_to_camera: Mount = Field(IDENTITY, description="T_B_C: camera in the rigid body's frame")


class GroundTruthSpec(_Model):
    file: Name = Field(description="Motive CSV, ROS1 .bag, or ROS2 bag folder / .db3 / .mcap")
    base: BaseSpec
    bodies: list[BodySpec] = Field(min_length=1)


class SyncSpec(_Model):
    offset_s: float | Literal["auto"] = Field(
        "auto", description="t_mocap = t_camera + offset_s, s; 'auto' estimates it from rotation rates"
    )

    @field_validator("offset_s", mode="before")
    @classmethod
    def _number_or_auto(cls, v: Any) -> Any:
        if v == "auto" and isinstance(v, str):
            return v
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"expected a finite number of seconds or 'auto', found {v!r}")
        return float(v)


class TrialSpec(_Model):
    """``trial.yaml``: what was recorded in one trial (DESIGN.md section 4)."""

    schema_version: Literal[1] = Field(description="version of the trial.yaml format")
    robot: RobotSpec
    cameras: list[CameraSpec] = Field(min_length=1)
    groundtruth: GroundTruthSpec
    sync: SyncSpec = Field(default_factory=lambda: SyncSpec(offset_s="auto"))
    tags: dict[str, TagValue] = Field(
        default_factory=dict, description="free key/values; reports group by them"
    )

    @field_validator("tags", mode="before")
    @classmethod
    def _plain_tags(cls, v: Any) -> Any:
        if not isinstance(v, dict):
            return v
        for key, value in v.items():
            # YAML turns `yes` into True and 2026-12-12 into a date: refuse rather than store a surprise.
            if isinstance(value, bool) or not isinstance(value, str | int | float):
                raise ValueError(
                    f"tags.{key}: found {value!r} ({type(value).__name__}), expected a string or number "
                    "(quote it in YAML)"
                )
        return v

    @model_validator(mode="after")
    def _references(self) -> TrialSpec:
        seg_names = [s.name for s in self.robot.segments]
        _unique("robot.segments", "name", seg_names)
        cam_names = [c.name for c in self.cameras]
        _unique("cameras", "name", cam_names)
        cameras = []
        for i, cam in enumerate(self.cameras):
            if cam.segment not in seg_names:
                raise ValueError(f"cameras[{i}].segment: found {cam.segment!r}, expected one of {seg_names}")
            length = self.robot.segments[seg_names.index(cam.segment)].length_m
            if cam.arc_length_m is None:
                cam = cam.model_copy(update={"arc_length_m": length})
            elif not 0.0 < cam.arc_length_m <= length:
                raise ValueError(
                    f"cameras[{i}].arc_length_m: found {cam.arc_length_m}, expected in (0, {length}] "
                    f"(the length of segment {cam.segment!r})"
                )
            cameras.append(cam)
        # Frozen model: the resolved default arc length is written back once, here.
        object.__setattr__(self, "cameras", cameras)
        body_cams = [b.camera for b in self.groundtruth.bodies]
        for j, cam_name in enumerate(body_cams):
            if cam_name not in cam_names:
                raise ValueError(
                    f"groundtruth.bodies[{j}].camera: found {cam_name!r}, expected one of {cam_names}"
                )
        _unique("groundtruth.bodies", "camera", body_cams)
        for i, cam_name in enumerate(cam_names):
            if cam_name not in body_cams:
                raise ValueError(
                    f"cameras[{i}]: camera {cam_name!r} has no ground-truth body; expected an entry "
                    f"{{camera: {cam_name}, rigid_body: ...}} in groundtruth.bodies"
                )
        return self

    def camera(self, name: str) -> CameraSpec:
        """The camera called ``name``."""
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise TrialError(f"trial.yaml: no camera {name!r}; cameras are {[c.name for c in self.cameras]}")

    def body_of(self, camera: str) -> BodySpec:
        """The ground-truth body of ``camera``."""
        for body in self.groundtruth.bodies:
            if body.camera == camera:
                return body
        raise TrialError(f"trial.yaml: groundtruth.bodies has no entry for camera {camera!r}")

    def segment_index(self, camera: str) -> int:
        """0-based index (base to tip) of the segment ``camera`` rides on."""
        seg = self.camera(camera).segment
        return [s.name for s in self.robot.segments].index(seg)


def _unique(where: str, key: str, names: list[str]) -> None:
    seen: set[str] = set()
    for i, name in enumerate(names):
        if name in seen:
            raise ValueError(f"{where}[{i}].{key}: found {name!r} a second time, expected unique names")
        seen.add(name)


# ----------------------------------------------------------------------------- loading


@dataclass(frozen=True)
class CameraFiles:
    """Absolute paths of one camera's files."""

    name: str
    video: Path
    timestamps: Path | None
    intrinsics: Path
    map_video: Path | None = None


@dataclass(frozen=True)
class Trial:
    """A validated trial: the parsed ``trial.yaml`` plus the absolute paths it names."""

    spec: TrialSpec
    root: Path  # the trial folder, absolute
    yaml_path: Path
    cameras: tuple[CameraFiles, ...]
    groundtruth_file: Path

    @property
    def name(self) -> str:
        return self.root.name

    def files(self, camera: str) -> CameraFiles:
        for c in self.cameras:
            if c.name == camera:
                return c
        raise TrialError(f"{self.yaml_path}: no camera {camera!r}")


def load_trial(trial_dir: Path | str) -> Trial:
    """Read, validate and resolve ``<trial_dir>/trial.yaml``.

    Raises TrialError when the folder or file is missing, the YAML does not parse, a key is
    unknown or missing, a value is out of range, a reference is dangling, or a named file is absent.
    """
    root = Path(trial_dir).expanduser().resolve()
    path = root / TRIAL_FILE
    if not root.is_dir():
        raise TrialError(f"{root}: trial folder not found (expected a folder holding {TRIAL_FILE})")
    if not path.is_file():
        raise TrialError(f"{path}: {TRIAL_FILE} not found in the trial folder")
    spec = parse_trial_yaml(path.read_text(encoding="utf-8"), source=str(path))

    def resolve(field: str, name: str, folder_ok: bool = False) -> Path:
        p = Path(name).expanduser()
        p = p if p.is_absolute() else root / p
        ok = p.exists() if folder_ok else p.is_file()
        if not ok:
            kind = "file or folder" if folder_ok else "file"
            raise TrialError(f"{path}: {field}: {kind} {name!r} not found (looked for {p})")
        return p

    cams = []
    for i, cam in enumerate(spec.cameras):
        cams.append(
            CameraFiles(
                name=cam.name,
                video=resolve(f"cameras[{i}].video", cam.video),
                timestamps=resolve(f"cameras[{i}].timestamps", cam.timestamps) if cam.timestamps else None,
                intrinsics=resolve(f"cameras[{i}].intrinsics", cam.intrinsics),
                map_video=resolve(f"cameras[{i}].map_video", cam.map_video) if cam.map_video else None,
            )
        )
    # A ROS2 bag is a folder.
    gt = resolve("groundtruth.file", spec.groundtruth.file, folder_ok=True)
    return Trial(spec=spec, root=root, yaml_path=path, cameras=tuple(cams), groundtruth_file=gt)


def parse_trial_yaml(text: str, source: str = TRIAL_FILE) -> TrialSpec:
    """Validate the text of a trial.yaml; errors name ``source``, the line and the field path."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err)
        raise TrialError(f"{source}:{where}: not valid YAML: {problem}") from err
    if node is None:
        raise TrialError(f"{source}: empty file, expected a trial.yaml mapping (schema_version, robot, ...)")
    _check_duplicate_keys(node, source)
    data = yaml.safe_load(text)
    if not isinstance(data, dict):
        raise TrialError(f"{source}: found a {type(data).__name__} at the top level, expected a mapping")
    try:
        return TrialSpec.model_validate(data)
    except ValidationError as err:
        raise TrialError(_format_validation_error(err, source, node)) from err


def _check_duplicate_keys(node: yaml.Node, source: str, path: str = "") -> None:
    # PyYAML silently keeps the last of two equal keys; a duplicated key is almost always a mistake.
    if isinstance(node, yaml.MappingNode):
        seen: set[str] = set()
        for key, value in node.value:
            k = str(key.value)
            if k in seen:
                raise TrialError(
                    f"{source}: line {key.start_mark.line + 1}: {_join(path, k)}: key given twice, "
                    "expected once"
                )
            seen.add(k)
            _check_duplicate_keys(value, source, _join(path, k))
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _check_duplicate_keys(item, source, f"{path}[{i}]")


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _loc_path(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out = f"{out}[{part}]" if isinstance(part, int) else _join(out, str(part))
    return out


def _parse_loc(path: str) -> tuple[int | str, ...]:
    """``cameras[0].segment`` -> ("cameras", 0, "segment"); () when ``path`` is not a field path."""
    if not re.fullmatch(r"[A-Za-z_]\w*(\[\d+\]|\.[A-Za-z_]\w*)*", path):
        return ()
    return tuple(int(p) if p.isdigit() else p for p in re.findall(r"[A-Za-z_]\w*|\d+", path))


def _line_of(node: yaml.Node | None, loc: tuple[int | str, ...]) -> int | None:
    """1-based line of the deepest YAML node on ``loc`` that exists."""
    line = None
    for part in loc:
        if node is None:
            break
        line = node.start_mark.line + 1
        nxt = None
        if isinstance(node, yaml.MappingNode) and isinstance(part, str):
            for key, value in node.value:
                if str(key.value) == part:
                    nxt = value
                    line = key.start_mark.line + 1
                    break
        elif isinstance(node, yaml.SequenceNode) and isinstance(part, int) and part < len(node.value):
            nxt = node.value[part]
            line = nxt.start_mark.line + 1
        node = nxt
    return line


def _model_at(loc: tuple[int | str, ...]) -> type[BaseModel] | None:
    """The pydantic model whose fields sit at ``loc`` (for listing allowed keys), if any."""
    ann: Any = TrialSpec
    for part in loc:
        model = _unwrap_model(ann)
        if isinstance(part, int):
            args = [a for a in typing.get_args(ann) if a is not type(None)]
            ann = args[0] if args else None
        elif model is not None and part in model.model_fields:
            ann = model.model_fields[part].annotation
        else:
            return None
    return _unwrap_model(ann)


def _unwrap_model(ann: Any) -> type[BaseModel] | None:
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    origin = typing.get_origin(ann)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(ann):
            m = _unwrap_model(arg)
            if m is not None:
                return m
    return None


def _format_validation_error(err: ValidationError, source: str, root: yaml.Node) -> str:
    # Only the first few problems: one is usually the cause, the rest its echoes.
    parts = []
    errors = err.errors(include_url=False)
    for e in errors[:3]:
        loc = tuple(e["loc"])
        msg = str(e["msg"]).removeprefix("Value error, ")
        field = _loc_path(loc)
        # Cross-field checks raise at the model's root and name their field path in the message.
        line = _line_of(root, loc if loc else _parse_loc(msg.split(":", 1)[0]))
        where = f"line {line}: " if line else ""
        if e["type"] == "missing":
            text = f"{field}: required field missing"
        elif e["type"] == "extra_forbidden":
            parent = _model_at(loc[:-1])
            allowed = f", expected one of {sorted(parent.model_fields)}" if parent else ""
            text = f"{field}: unknown key {loc[-1]!r}{allowed}"
        elif not loc:
            text = msg  # cross-field checks name their own field path
        elif "found" in msg:
            text = f"{field}: {msg}"
        else:
            text = f"{field}: {msg}; found {e.get('input')!r}"
        parts.append(f"{where}{text}")
    more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
    return f"{source}: " + "; ".join(parts) + more


# ----------------------------------------------------------------------------- writing, robot


def dump_trial_yaml(spec: TrialSpec) -> str:
    """The YAML text of ``spec`` (round-trips through :func:`parse_trial_yaml`)."""
    data = spec.model_dump(mode="json", exclude_none=True)
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, allow_unicode=True)


def to_robot(spec: TrialSpec) -> Robot:
    """The kinematic robot (segments base to tip, cameras with mounts) that ``spec`` describes."""
    from softpipe import kinematics

    segments = [
        kinematics.Segment(
            name=s.name, length_m=s.length_m, delta_radius_m=s.delta_radius_m, extensible=s.extensible
        )
        for s in spec.robot.segments
    ]
    cameras = [
        kinematics.Camera(
            name=c.name,
            segment=spec.segment_index(c.name),
            arc_length_m=float(c.arc_length_m if c.arc_length_m is not None else 0.0),
            T_mount=c.mount.matrix(),
        )
        for c in spec.cameras
    ]
    return kinematics.Robot(segments=tuple(segments), cameras=tuple(cameras))


def _trial_schema() -> dict[str, Any]:
    doc = TrialSpec.model_json_schema()
    doc["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    doc["title"] = "softpipe trial.yaml"
    return doc


JSON_SCHEMAS: dict[str, Callable[[], dict[str, Any]]] = {"trial": _trial_schema}

__all__ = [
    "JSON_SCHEMAS",
    "BaseSpec",
    "BodySpec",
    "CalibrationSpec",
    "CameraFiles",
    "CameraSpec",
    "GroundTruthSpec",
    "Mount",
    "RobotSpec",
    "SegmentSpec",
    "SyncSpec",
    "Trial",
    "TrialSpec",
    "dump_trial_yaml",
    "load_trial",
    "parse_trial_yaml",
    "to_robot",
]
