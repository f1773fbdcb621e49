"""Camera intrinsics: read OpenCV / ROS camera_info / Kalibr YAML, fit to a video, write OpenCV YAML.

Pinhole model in pixels with OpenCV's conventions: ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``
with the centre of the top-left pixel at (0, 0). Distortion models:

* ``"radtan"``: OpenCV's radial-tangential model, ``dist = (k1, k2, p1, p2[, k3[, k4, k5, k6]])``
  (ROS ``plumb_bob`` / ``rational_polynomial``, Kalibr ``radtan``);
* ``"equidistant"``: the Kannala-Brandt fisheye model of ``cv2.fisheye``, ``dist = (k1, k2, k3, k4)``
  (ROS and Kalibr ``equidistant``).

Files understood by :func:`read_intrinsics`:

* OpenCV FileStorage YAML (``%YAML:1.0`` header and ``!!opencv-matrix`` nodes, as
  ``cv2.FileStorage`` and OpenCV's calibration samples write), or the same keys in plain YAML:
  ``image_width``, ``image_height``, ``camera_matrix``, ``distortion_coefficients``
  (optional ``distortion_model``);
* ROS ``camera_info`` YAML (camera_calibration_parsers): ``image_width``, ``image_height``,
  ``camera_matrix.data``, ``distortion_model``, ``distortion_coefficients.data``;
* Kalibr camchain YAML: ``cam0: {camera_model: pinhole, intrinsics: [fu, fv, pu, pv],
  distortion_model, distortion_coeffs, resolution: [w, h]}``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from softpipe.atomic import atomic_path
from softpipe.errors import IntrinsicsError

__all__ = ["MODELS", "Intrinsics", "fit_to_video", "read_intrinsics", "write_intrinsics"]

FloatArray = NDArray[np.float64]

#: Distortion models and the numbers of coefficients each accepts.
MODELS: dict[str, tuple[int, ...]] = {"radtan": (4, 5, 8, 12, 14), "equidistant": (4,)}
# Names other tools use for softpipe's models.
_MODEL_ALIASES = {
    "radtan": "radtan",
    "plumb_bob": "radtan",
    "rational_polynomial": "radtan",
    "equidistant": "equidistant",
    "fisheye": "equidistant",
    "kannala_brandt": "equidistant",
}


@dataclass(frozen=True, eq=False)
class Intrinsics:
    """Calibration of one camera at one resolution.

    Attributes:
        width, height: image size in pixels the calibration holds for.
        K: (3, 3) float64 camera matrix, pixels, read-only.
        dist: (n,) float64 distortion coefficients of ``model`` (see module doc), read-only.
        model: ``"radtan"`` or ``"equidistant"``.
        source: where it came from (file and format, plus any scaling).
    """

    width: int
    height: int
    K: FloatArray
    dist: FloatArray
    model: str
    source: str

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=np.float64)
        dist = np.array(self.dist, dtype=np.float64).reshape(-1)
        where = self.source or "intrinsics"
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise IntrinsicsError(
                f"{where}: camera matrix must be a finite 3x3 matrix, found shape {K.shape}"
            )
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise IntrinsicsError(
                f"{where}: camera matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                f"found {K.tolist()}"
            )
        if self.model not in MODELS:
            raise IntrinsicsError(
                f"{where}: distortion model '{self.model}', expected one of {sorted(MODELS)}"
            )
        if dist.size not in MODELS[self.model] or not np.all(np.isfinite(dist)):
            raise IntrinsicsError(
                f"{where}: {self.model} distortion needs {MODELS[self.model]} finite coefficients, "
                f"found {dist.size}: {dist.tolist()}"
            )
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise IntrinsicsError(f"{where}: image size must be positive, found {self.width}x{self.height}")
        K.setflags(write=False)
        dist.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height


# ----------------------------------------------------------------------------- reading


def _field(path: Path, doc: Mapping[str, Any], key: str, what: str) -> Any:
    if key not in doc:
        raise IntrinsicsError(f"{path}: missing field '{key}' ({what})")
    return doc[key]


def _numbers(path: Path, field: str, value: Any, count: int | tuple[int, ...] | None = None) -> FloatArray:
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise IntrinsicsError(f"{path}: field '{field}' must be a list of numbers, found {value!r}") from err
    counts = (count,) if isinstance(count, int) else count
    if counts is not None and a.size not in counts:
        raise IntrinsicsError(
            f"{path}: field '{field}' must hold {' or '.join(map(str, counts))} numbers, found {a.size}"
        )
    if not np.all(np.isfinite(a)):
        raise IntrinsicsError(f"{path}: field '{field}' holds non-finite values: {a.tolist()}")
    return a


def _int(path: Path, field: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value) or value <= 0:
        raise IntrinsicsError(f"{path}: field '{field}' must be a positive integer, found {value!r}")
    return int(value)


def _model(path: Path, field: str, value: Any) -> str:
    name = str(value).strip().lower()
    if name not in _MODEL_ALIASES:
        raise IntrinsicsError(f"{path}: field '{field}' is '{value}'; supported: {sorted(_MODEL_ALIASES)}")
    return _MODEL_ALIASES[name]


def _matrix_data(path: Path, field: str, node: Any) -> Any:
    """The numbers of a ``{rows, cols, data}`` mapping (ROS / plain OpenCV YAML) or a plain list."""
    if isinstance(node, Mapping):
        if "data" not in node:
            raise IntrinsicsError(f"{path}: field '{field}' has no 'data' list")
        return node["data"]
    return node


def _make(
    path: Path, kind: str, width: Any, height: Any, K: FloatArray, dist: FloatArray, model: str
) -> Intrinsics:
    return Intrinsics(
        width=_int(path, "image_width", width),
        height=_int(path, "image_height", height),
        K=K.reshape(3, 3),
        dist=dist,
        model=model,
        source=f"{path} ({kind})",
    )


def _from_kalibr(path: Path, doc: Mapping[str, Any], camera: str | None) -> Intrinsics:
    cams = sorted(k for k, v in doc.items() if isinstance(v, Mapping) and "intrinsics" in v)
    name = camera or ("cam0" if "cam0" in cams else cams[0])
    if name not in cams:
        raise IntrinsicsError(f"{path}: no camera '{name}' in the Kalibr camchain; it has {cams}")
    cam = doc[name]
    model = str(cam.get("camera_model", "pinhole")).lower()
    if model != "pinhole":
        raise IntrinsicsError(f"{path}: field '{name}.camera_model' is '{model}'; expected 'pinhole'")
    fu, fv, pu, pv = _numbers(path, f"{name}.intrinsics", cam["intrinsics"], 4)
    dmodel = str(_field(path, cam, "distortion_model", f"{name}: radtan or equidistant")).lower()
    coeffs = _numbers(
        path, f"{name}.distortion_coeffs", _field(path, cam, "distortion_coeffs", "coefficients")
    )
    if dmodel == "none":
        dmodel, coeffs = "radtan", np.zeros(4)
    elif dmodel not in ("radtan", "equidistant"):
        raise IntrinsicsError(
            f"{path}: field '{name}.distortion_model' is '{dmodel}'; expected radtan, equidistant or none"
        )
    res = _numbers(path, f"{name}.resolution", _field(path, cam, "resolution", "[width, height]"), 2)
    K = np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])
    return _make(path, f"Kalibr camchain {name}", res[0], res[1], K, coeffs, dmodel)


def _from_ros(path: Path, doc: Mapping[str, Any]) -> Intrinsics:
    K = _numbers(path, "camera_matrix.data", _matrix_data(path, "camera_matrix", doc["camera_matrix"]), 9)
    model = _model(
        path, "distortion_model", _field(path, doc, "distortion_model", "plumb_bob or equidistant")
    )
    d_node = _field(path, doc, "distortion_coefficients", "the distortion coefficients")
    dist = _numbers(
        path, "distortion_coefficients.data", _matrix_data(path, "distortion_coefficients", d_node)
    )
    w = _field(path, doc, "image_width", "pixels")
    h = _field(path, doc, "image_height", "pixels")
    return _make(path, "ROS camera_info", w, h, K, dist, model)


def _from_ros_message(path: Path, doc: Mapping[str, Any]) -> Intrinsics:
    """A sensor_msgs/CameraInfo message dumped as YAML (ROS2 ``k``/``d``, ROS1 ``K``/``D``)."""
    low = {str(k).lower(): v for k, v in doc.items()}
    K = _numbers(path, "k", low["k"], 9)
    dist = _numbers(path, "d", low["d"])
    model = _model(path, "distortion_model", low.get("distortion_model", "plumb_bob"))
    return _make(path, "ROS CameraInfo message", low.get("width"), low.get("height"), K, dist, model)


def _from_opencv_plain(path: Path, doc: Mapping[str, Any]) -> Intrinsics:
    K = _numbers(path, "camera_matrix", _matrix_data(path, "camera_matrix", doc["camera_matrix"]), 9)
    d_node = _field(path, doc, "distortion_coefficients", "the distortion coefficients")
    dist = _numbers(path, "distortion_coefficients", _matrix_data(path, "distortion_coefficients", d_node))
    model = _model(path, "distortion_model", doc.get("distortion_model", "radtan"))
    w = _field(path, doc, "image_width", "pixels")
    h = _field(path, doc, "image_height", "pixels")
    return _make(path, "OpenCV YAML", w, h, K, dist, model)


def _from_filestorage(path: Path) -> Intrinsics:
    """OpenCV's own YAML dialect (``%YAML:1.0``, ``!!opencv-matrix``), through cv2.FileStorage."""
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_YAML)
    except cv2.error as err:
        raise IntrinsicsError(f"{path}: not a readable OpenCV YAML file: {err.msg.strip()}") from err
    try:
        if not fs.isOpened():
            raise IntrinsicsError(f"{path}: cv2.FileStorage cannot open it as OpenCV YAML")

        def node(key: str, what: str) -> Any:
            n = fs.getNode(key)
            if n.empty() or n.isNone():
                raise IntrinsicsError(f"{path}: missing field '{key}' ({what})")
            return n

        def matrix(key: str, what: str) -> FloatArray:
            n = node(key, what)
            if n.isSeq():  # a plain list instead of an !!opencv-matrix
                return _numbers(path, key, [n.at(i).real() for i in range(n.size())])
            m = n.mat()
            if m is None:
                raise IntrinsicsError(f"{path}: field '{key}' is not an !!opencv-matrix or a list of numbers")
            return _numbers(path, key, m)

        K = matrix("camera_matrix", "3x3 camera matrix")
        if K.size != 9:
            raise IntrinsicsError(f"{path}: field 'camera_matrix' must hold 9 numbers, found {K.size}")
        dist = matrix("distortion_coefficients", "distortion coefficients")
        w = node("image_width", "pixels").real()
        h = node("image_height", "pixels").real()
        m = fs.getNode("distortion_model")
        model = _model(path, "distortion_model", m.string()) if m.isString() else "radtan"
    finally:
        fs.release()
    return _make(path, "OpenCV FileStorage YAML", w, h, K, dist, model)


def read_intrinsics(path: Path | str, camera: str | None = None) -> Intrinsics:
    """Read a calibration file in any format the module doc lists (detected from its content).

    Args:
        path: the YAML file.
        camera: for Kalibr camchains, which camera (default ``cam0``, else the first).

    Raises:
        IntrinsicsError: missing file, unknown layout, or a field with the wrong content
            (the message names the file and the field).
    """
    path = Path(path)
    if not path.is_file():
        raise IntrinsicsError(f"{path}: intrinsics file not found")
    text = path.read_text(encoding="utf-8", errors="replace")
    if text.lstrip().startswith("%YAML:") or "!!opencv-matrix" in text:
        # PyYAML rejects OpenCV's '%YAML:1.0' directive and its opencv-matrix tag (OpenCV >= 5
        # writes '%YAML 1.2' but keeps the tag).
        return _from_filestorage(path)
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise IntrinsicsError(f"{path}: not valid YAML: {err}") from err
    if not isinstance(doc, Mapping):
        raise IntrinsicsError(
            f"{path}: expected a YAML mapping of calibration fields, found {type(doc).__name__}"
        )
    if any(isinstance(v, Mapping) and "intrinsics" in v for v in doc.values()):
        return _from_kalibr(path, doc, camera)
    if "camera_matrix" in doc:
        if _is_ros(doc):
            return _from_ros(path, doc)
        return _from_opencv_plain(path, doc)
    low = {str(k).lower() for k in doc}
    if {"k", "d", "width", "height"} <= low:
        return _from_ros_message(path, doc)
    raise IntrinsicsError(
        f"{path}: unknown calibration layout (top-level keys {sorted(map(str, doc))[:8]}); expected "
        "OpenCV (camera_matrix, distortion_coefficients, image_width, image_height), ROS camera_info "
        "or a Kalibr camchain"
    )


def _is_ros(doc: Mapping[str, Any]) -> bool:
    # camera_calibration_parsers always writes these beside camera_matrix.
    return "camera_name" in doc or "projection_matrix" in doc or "rectification_matrix" in doc


# ----------------------------------------------------------------------------- fitting and writing


def fit_to_video(intr: Intrinsics, width: int, height: int) -> tuple[Intrinsics, str | None]:
    """Make ``intr`` hold for a video of ``width`` x ``height`` pixels.

    The calibration's own size passes unchanged (note None). A uniformly binned or resized
    mode (same aspect ratio, scale s = width / intr.width) scales fx, fy by s and the principal
    point as ``c' = (c + 0.5) s - 0.5`` (pixel centres at integer coordinates); distortion acts
    on normalised coordinates and is unchanged. The note says what was done.

    Raises:
        IntrinsicsError: a different aspect ratio (a cropped sensor mode needs its own calibration).
    """
    if (width, height) == (intr.width, intr.height):
        return intr, None
    if width <= 0 or height <= 0 or width * intr.height != height * intr.width:
        raise IntrinsicsError(
            f"{intr.source}: calibrated at {intr.width}x{intr.height} but the video is {width}x{height}; "
            "expected the same resolution or a binned/resized mode with the same aspect ratio "
            "(a cropped mode needs its own calibration)"
        )
    s = Fraction(width, intr.width)
    sf = float(s)
    K = np.array(intr.K, dtype=np.float64)
    K[0, 0] *= sf
    K[0, 1] *= sf
    K[1, 1] *= sf
    K[0, 2] = (K[0, 2] + 0.5) * sf - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sf - 0.5
    note = (
        f"intrinsics calibrated at {intr.width}x{intr.height} scaled by {s} ({sf:.4g}) to the video's "
        f"{width}x{height} (same aspect ratio: binned/resized mode); distortion unchanged"
    )
    scaled = Intrinsics(
        width, height, K, intr.dist, intr.model, f"{intr.source}, scaled x{s} to {width}x{height}"
    )
    return scaled, note


def write_intrinsics(
    path: Path | str, intr: Intrinsics, extra: Mapping[str, float | int | str] | None = None
) -> Path:
    """Write ``intr`` as OpenCV FileStorage YAML (``%YAML:1.0``), atomically.

    Keys: ``image_width``, ``image_height``, ``camera_matrix`` (3x3), ``distortion_model``,
    ``distortion_coefficients`` (1xN) and any ``extra`` scalars (e.g. ``rms_px``). Readable back
    by :func:`read_intrinsics` and by ``cv2.FileStorage``.
    """
    path = Path(path)
    for key, value in (extra or {}).items():
        if not key.isidentifier() or isinstance(value, bool) or not isinstance(value, int | float | str):
            raise IntrinsicsError(f"extra: key '{key}' must be an identifier with a number or string value")
        if isinstance(value, float) and not math.isfinite(value):
            raise IntrinsicsError(f"extra: key '{key}' must be finite, found {value}")
    with atomic_path(path, suffix=".yaml") as tmp:
        # The temporary name ends in .tmp, so the YAML format is named rather than guessed from it.
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
        try:
            fs.writeComment(f"camera intrinsics, pinhole + {intr.model} distortion; from {intr.source}")
            fs.write("image_width", intr.width)
            fs.write("image_height", intr.height)
            fs.write("camera_matrix", np.array(intr.K))
            fs.write("distortion_model", intr.model)
            fs.write("distortion_coefficients", np.array(intr.dist).reshape(1, -1))
            for key, value in (extra or {}).items():
                fs.write(key, value)
        finally:
            fs.release()
    return path
