"""The SLAM backend protocol and the per-camera result every backend returns.

A backend turns one camera's frames into a :class:`CameraTrack`: for every frame the pose of
the camera (OpenCV optical frame ``C``) in the backend's own world frame ``slam`` (arbitrary
origin, orientation and, for monocular SLAM, scale), its tracking state and how many map points
supported it. Moving these poses into the robot base frame ``S0`` and fixing the scale is the job
of :mod:`softpipe.slam.align`, not of the backends.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from softpipe.errors import ArgumentError

#: Tracking states a frame can have, in every backend.
#: ``not_initialized``: no map yet; ``ok``: tracked in the map of the result; ``recently_lost``: pose
#: predicted by the motion model while the tracker searches (kept, but less trustworthy); ``lost``: no
#: pose; ``other_map``: tracked, but in a map other than the one holding the trajectory start, so the
#: pose is in a different, unrelated world frame and is not reported (NaN).
TRACK_STATES: tuple[str, ...] = ("not_initialized", "ok", "recently_lost", "lost", "other_map")

#: States whose frames carry a pose in the result's world frame.
POSED_STATES: frozenset[str] = frozenset({"ok", "recently_lost"})


@runtime_checkable
class IntrinsicsLike(Protocol):
    """What a backend reads of a camera calibration (see :mod:`softpipe.sources.intrinsics`).

    ``width``/``height`` in pixels, ``K`` the (3, 3) pinhole matrix in pixels, ``dist`` the OpenCV
    distortion coefficients ``(k1, k2, p1, p2[, k3, ...])`` of the radial-tangential model.
    """

    width: int
    height: int
    K: NDArray[np.float64]
    dist: NDArray[np.float64]


@dataclass(frozen=True)
class CameraTrack:
    """One camera's SLAM result, one row per input frame.

    Attributes:
        backend: registry name of the backend that produced it.
        frame: int64 (N,), the frame indices as given to the backend (increasing).
        T_slam_C: float64 (N, 4, 4), pose of the camera optical frame C in the SLAM world frame
            (unscaled for monocular backends); all NaN where the frame has no pose.
        state: str (N,), one of :data:`TRACK_STATES`.
        tracked_points: int64 (N,), map points matched in the frame (0 where none).
        map_id: int64 (N,), the backend's map the frame was tracked in, -1 where none.
        map_points: float64 (M, 3) points of the kept map in the SLAM world frame, or None.
        keyframe: bool (N,), frame became a keyframe of the kept map.
        info: backend version, settings, vocabulary, timings (s), resets, maps, runs ...
    """

    backend: str
    frame: NDArray[np.int64]
    T_slam_C: NDArray[np.float64]
    state: NDArray[np.str_]
    tracked_points: NDArray[np.int64]
    map_id: NDArray[np.int64]
    map_points: NDArray[np.float64] | None = None
    keyframe: NDArray[np.bool_] | None = None
    info: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        frame = np.asarray(self.frame)
        n = frame.shape[0] if frame.ndim == 1 else -1
        if n < 0 or not np.issubdtype(frame.dtype, np.integer):
            raise ArgumentError(
                f"CameraTrack.frame: expected an int array of shape (N,), found {frame.shape}"
            )
        object.__setattr__(self, "frame", frame.astype(np.int64))
        if n > 1 and np.any(np.diff(frame) <= 0):
            raise ArgumentError("CameraTrack.frame: frame indices must be strictly increasing")
        T = np.asarray(self.T_slam_C, dtype=np.float64)
        if T.shape != (n, 4, 4):
            raise ArgumentError(f"CameraTrack.T_slam_C: expected shape ({n}, 4, 4), found {T.shape}")
        object.__setattr__(self, "T_slam_C", T)
        state = np.asarray(self.state, dtype=str)
        if state.shape != (n,):
            raise ArgumentError(f"CameraTrack.state: expected shape ({n},), found {state.shape}")
        bad = sorted(set(state.tolist()) - set(TRACK_STATES))
        if bad:
            raise ArgumentError(f"CameraTrack.state: found {bad}; expected values in {list(TRACK_STATES)}")
        object.__setattr__(self, "state", state)
        posed = np.isin(state, list(POSED_STATES))
        finite = np.isfinite(T).all(axis=(1, 2))
        if np.any(posed & ~finite):
            i = int(np.flatnonzero(posed & ~finite)[0])
            raise ArgumentError(
                f"CameraTrack: frame {int(frame[i])} has state {str(state[i])!r} but a non-finite pose; "
                "expected a finite pose for states ok/recently_lost"
            )
        if np.any(~posed & ~np.isnan(T).all(axis=(1, 2))):
            i = int(np.flatnonzero(~posed & ~np.isnan(T).all(axis=(1, 2)))[0])
            raise ArgumentError(
                f"CameraTrack: frame {int(frame[i])} has state {str(state[i])!r} and a pose; expected NaN"
            )
        for name in ("tracked_points", "map_id"):
            arr = np.asarray(getattr(self, name))
            if arr.shape != (n,):
                raise ArgumentError(f"CameraTrack.{name}: expected shape ({n},), found {arr.shape}")
            object.__setattr__(self, name, arr.astype(np.int64))
        kf = np.zeros(n, dtype=bool) if self.keyframe is None else np.asarray(self.keyframe, dtype=bool)
        if kf.shape != (n,):
            raise ArgumentError(f"CameraTrack.keyframe: expected shape ({n},), found {kf.shape}")
        object.__setattr__(self, "keyframe", kf)
        if self.map_points is not None:
            mp = np.asarray(self.map_points, dtype=np.float64)
            if mp.ndim != 2 or mp.shape[1] != 3:
                raise ArgumentError(f"CameraTrack.map_points: expected shape (M, 3), found {mp.shape}")
            object.__setattr__(self, "map_points", mp)

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    @property
    def posed(self) -> NDArray[np.bool_]:
        """bool (N,): the frame has a pose in this track's world frame (state ok or recently_lost)."""
        return np.isin(self.state, list(POSED_STATES))

    @property
    def tracked_fraction(self) -> float:
        """Fraction of frames with state ``ok`` (0 for an empty track)."""
        return float(np.mean(self.state == "ok")) if len(self) else 0.0


class SlamBackend(Protocol):
    """A monocular SLAM / SfM backend.

    ``run`` consumes ``(frame_index, image)`` pairs in increasing frame order, ``image`` uint8 (H, W)
    grayscale or (H, W, 3) BGR, of the size the intrinsics give; ``params`` is the backend's group of
    the estimate stage's parameters (unknown keys are an error). It returns one row per frame given.
    """

    name: str

    def run(
        self, frames: Iterable[tuple[int, np.ndarray]], intrinsics: IntrinsicsLike, params: Mapping[str, Any]
    ) -> CameraTrack: ...


def check_intrinsics(intrinsics: object) -> tuple[int, int, NDArray[np.float64], NDArray[np.float64]]:
    """Return ``(width, height, K (3, 3), dist (n,))`` of an intrinsics-like object, validated."""
    missing = [a for a in ("width", "height", "K", "dist") if not hasattr(intrinsics, a)]
    if missing:
        raise ArgumentError(
            f"intrinsics: {type(intrinsics).__name__} lacks {missing}; expected width, height, K, dist"
        )
    width, height = int(getattr(intrinsics, "width")), int(getattr(intrinsics, "height"))  # noqa: B009
    K = np.asarray(getattr(intrinsics, "K"), dtype=np.float64)  # noqa: B009
    dist = np.asarray(getattr(intrinsics, "dist"), dtype=np.float64).ravel()  # noqa: B009
    if width <= 0 or height <= 0:
        raise ArgumentError(f"intrinsics: image size {width}x{height}; expected positive width and height")
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ArgumentError(f"intrinsics.K: expected a finite (3, 3) matrix with fx, fy > 0, found {K!r}")
    if dist.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
        raise ArgumentError(
            f"intrinsics.dist: found {dist.size} coefficients; expected 0, 4, 5, 8, 12 or 14 finite values"
        )
    return width, height, K, dist


#: Distortion models the backends understand (``Intrinsics.model``; absent means radtan).
DISTORTION_MODELS: tuple[str, ...] = ("radtan", "equidistant")


def distortion_model(intrinsics: object) -> str:
    """``intrinsics.model`` ("radtan" when the object has none), validated against the dist size."""
    model = str(getattr(intrinsics, "model", "radtan"))
    if model not in DISTORTION_MODELS:
        raise ArgumentError(f"intrinsics.model: found {model!r}; expected one of {list(DISTORTION_MODELS)}")
    n = np.asarray(getattr(intrinsics, "dist", ())).size
    if model == "equidistant" and n != 4:
        raise ArgumentError(f"intrinsics.dist: {n} coefficients for the equidistant model; expected 4")
    return model


def check_params(backend: str, params: Mapping[str, Any], defaults: Mapping[str, Any]) -> dict[str, Any]:
    """Merge ``params`` over ``defaults``; an unknown key raises ConfigError naming it."""
    from softpipe.errors import ConfigError

    unknown = sorted(set(params) - set(defaults))
    if unknown:
        raise ConfigError(
            f"estimate.{backend}: unknown parameter(s) {unknown}; expected some of {sorted(defaults)}"
        )
    return {**defaults, **params}


def to_gray(name: str, frame: int, image: np.ndarray, width: int, height: int) -> NDArray[np.uint8]:
    """Validate one frame and return it as uint8 grayscale (H, W); colour input is BGR."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 3)):
        raise ArgumentError(
            f"{name}: frame {frame} has dtype {img.dtype} shape {img.shape}; "
            "expected uint8 (H, W) or (H, W, 3)"
        )
    if img.shape[:2] != (height, width):
        raise ArgumentError(
            f"{name}: frame {frame} is {img.shape[1]}x{img.shape[0]}; the intrinsics are for {width}x{height}"
        )
    if img.ndim == 3:
        img = img[:, :, 0] if img.shape[2] == 1 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(img)


_heartbeat: Callable[[], None] | None = None


def set_heartbeat(beat: Callable[[], None] | None) -> None:
    """Have :func:`heartbeat` call ``beat`` (None: nothing); set in a SLAM child process."""
    global _heartbeat
    _heartbeat = beat


def heartbeat() -> None:
    """Called by a backend after each frame it tracked, so that a watcher can tell a run that still
    moves from one stuck in native code (softpipe.stages.estimate stops a stalled child)."""
    if _heartbeat is not None:
        _heartbeat()


def empty_poses(n: int) -> NDArray[np.float64]:
    """float64 (n, 4, 4) all NaN: the pose array of n untracked frames."""
    return np.full((n, 4, 4), np.nan)


def strided(
    frames: Iterable[tuple[int, np.ndarray]], stride: int, start: int, every: list[int]
) -> Iterator[tuple[int, np.ndarray]]:
    """The frames whose index is ``start`` plus a multiple of ``stride`` (before ``start`` too);
    every index seen, fed or not, is appended to ``every`` (for :func:`fill_skipped`)."""
    for i, img in frames:
        every.append(int(i))
        if (int(i) - start) % stride == 0:
            yield int(i), img


def fill_skipped(
    fed: CameraTrack, every: NDArray[np.int64], info: dict[str, Any], stride: int
) -> CameraTrack:
    """The track over ``every`` frame from the track of the frames a backend was fed (``stride``).

    A frame between two fed frames that both have a pose (they are then in the kept map) gets the
    SE(3) interpolation of the two (slerp and linear, :func:`softpipe.interpolate.interpolate_poses`
    over the frame index), the worse of their two states and the fewer of their tracked points;
    any other skipped frame takes the state and map of the fed frame before it ("lost" when that
    one has a pose), with no pose. ``info["stride"]`` records what was interpolated.
    """
    from softpipe.geometry import pose7_or_nan, transform_from_pose7
    from softpipe.interpolate import interpolate_poses

    if len(every) > 1 and np.any(np.diff(every) <= 0):
        raise ArgumentError(f"{fed.backend}: frame indices must be strictly increasing")
    n = len(every)
    pos = np.searchsorted(every, fed.frame)
    is_fed = np.zeros(n, dtype=bool)
    is_fed[pos] = True
    state = np.full(n, "not_initialized", dtype="<U16")
    T = np.full((n, 4, 4), np.nan)
    points = np.zeros(n, np.int64)
    map_id = np.full(n, -1, np.int64)
    keyframe = np.zeros(n, dtype=bool)
    state[pos], T[pos], points[pos], map_id[pos] = fed.state, fed.T_slam_C, fed.tracked_points, fed.map_id
    assert fed.keyframe is not None
    keyframe[pos] = fed.keyframe
    skipped = np.flatnonzero(~is_fed)
    interpolated = np.zeros(n, dtype=bool)
    if skipped.size and len(fed):
        prev = np.searchsorted(fed.frame, every[skipped], side="right") - 1
        has_prev = prev >= 0
        nxt = np.minimum(prev + 1, len(fed) - 1)
        posed = fed.posed
        both = has_prev & (prev + 1 < len(fed)) & posed[np.maximum(prev, 0)] & posed[nxt]
        both &= fed.map_id[np.maximum(prev, 0)] == fed.map_id[nxt]
        if both.any():
            # Frame indices as seconds: only the two fed frames around a skipped one are bridged.
            pose, ok = interpolate_poses(
                fed.frame * 1_000_000_000,
                pose7_or_nan(fed.T_slam_C),
                posed,
                every[skipped[both]] * 1_000_000_000,
                max_gap_s=float(stride),
            )
            rows = skipped[both][ok]
            a, b = prev[both][ok], nxt[both][ok]
            T[rows] = transform_from_pose7(pose[ok])
            both_ok = (fed.state[a] == "ok") & (fed.state[b] == "ok")
            state[rows] = np.where(both_ok, "ok", "recently_lost")
            points[rows] = np.minimum(fed.tracked_points[a], fed.tracked_points[b])
            map_id[rows] = fed.map_id[a]
            interpolated[rows] = True
        rest = ~interpolated[skipped] & has_prev
        r, pr = skipped[rest], prev[rest]
        state[r] = np.where(np.isin(fed.state[pr], ["ok", "recently_lost"]), "lost", fed.state[pr])
        map_id[r] = np.where(fed.state[pr] == "other_map", fed.map_id[pr], -1)
    info = dict(info)
    info["stride"] = {
        "stride": stride,
        "frames_fed": len(fed),
        "frames_interpolated": int(interpolated.sum()),
        "tracked_fraction_fed": fed.tracked_fraction,
    }
    return CameraTrack(fed.backend, every, T, state, points, map_id, fed.map_points, keyframe, info)
