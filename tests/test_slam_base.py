"""CameraTrack validation, the backend registry and the missing-extra error."""

from __future__ import annotations

import sys

import numpy as np
import pytest

import softpipe.slam as slam
from softpipe.errors import ArgumentError, BackendUnavailableError, ConfigError
from softpipe.slam.base import CameraTrack, check_intrinsics, check_params, to_gray


def _track(n: int = 3, **kw: object) -> CameraTrack:
    T = np.tile(np.eye(4), (n, 1, 1))
    args: dict[str, object] = {
        "backend": "x",
        "frame": np.arange(n),
        "T_slam_C": T,
        "state": ["ok"] * n,
        "tracked_points": np.full(n, 10),
        "map_id": np.zeros(n, int),
    }
    args.update(kw)
    return CameraTrack(**args)  # type: ignore[arg-type]


def test_track_fields_and_fraction() -> None:
    T = np.tile(np.eye(4), (4, 1, 1))
    T[1:3] = np.nan
    tr = _track(4, T_slam_C=T, state=["ok", "lost", "other_map", "recently_lost"], map_id=[0, -1, 1, 0])
    assert tr.frame.dtype == np.int64 and len(tr) == 4
    assert tr.tracked_fraction == 0.25
    assert tr.posed.tolist() == [True, False, False, True]
    assert tr.keyframe is not None and tr.keyframe.dtype == bool and not tr.keyframe.any()


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"state": ["ok", "bogus", "ok"]}, r"found \['bogus'\]"),
        ({"frame": np.array([0, 2, 1])}, "strictly increasing"),
        ({"T_slam_C": np.zeros((2, 4, 4))}, r"expected shape \(3, 4, 4\)"),
        ({"state": ["ok", "lost", "ok"]}, "state 'lost' and a pose; expected NaN"),
        ({"tracked_points": np.zeros(2)}, r"tracked_points: expected shape \(3,\)"),
        ({"map_points": np.zeros((4, 2))}, r"map_points: expected shape \(M, 3\)"),
    ],
)
def test_track_rejects(kw: dict[str, object], match: str) -> None:
    with pytest.raises(ArgumentError, match=match):
        _track(**kw)


def test_track_rejects_nan_pose_for_ok() -> None:
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1] = np.nan
    with pytest.raises(ArgumentError, match="state 'ok' but a non-finite pose"):
        _track(T_slam_C=T)


def test_registry_lists_backends_and_builds_replay() -> None:
    assert {"orbslam3", "colmap", "replay"} <= set(slam.BACKENDS)
    assert slam.get_backend("replay").name == "replay"


def test_registry_unknown_name() -> None:
    with pytest.raises(ConfigError, match="unknown SLAM backend 'nope'; expected one of"):
        slam.get_backend("nope")


def test_registry_is_patchable(monkeypatch: pytest.MonkeyPatch) -> None:
    class Fake:
        name = "fake"

    monkeypatch.setitem(slam.BACKENDS, "fake", Fake)
    assert slam.get_backend("fake").name == "fake"


@pytest.mark.parametrize(
    ("backend", "module", "extra"), [("orbslam3", "pyorbslam3", "orbslam3"), ("colmap", "pycolmap", "colmap")]
)
def test_missing_extra_names_it(
    monkeypatch: pytest.MonkeyPatch, backend: str, module: str, extra: str
) -> None:
    # None in sys.modules makes every import of the module raise ImportError, as when absent.
    monkeypatch.setitem(sys.modules, module, None)
    with pytest.raises(BackendUnavailableError, match=rf"pip install 'softpipe\[{extra}\]'"):
        slam.get_backend(backend)


class _Intr:
    def __init__(self, **kw: object) -> None:
        self.__dict__.update(
            {"width": 64, "height": 48, "K": np.diag([50.0, 50.0, 1.0]), "dist": np.zeros(5)}
        )
        self.__dict__.update(kw)


def test_check_intrinsics_ok_and_bad() -> None:
    w, h, K, d = check_intrinsics(_Intr())
    assert (w, h, K.shape, d.shape) == (64, 48, (3, 3), (5,))
    with pytest.raises(ArgumentError, match=r"lacks \['dist'\]"):
        check_intrinsics(type("I", (), {"width": 1, "height": 1, "K": np.eye(3)})())
    with pytest.raises(ArgumentError, match="fx, fy > 0"):
        check_intrinsics(_Intr(K=np.zeros((3, 3))))
    with pytest.raises(ArgumentError, match="found 3 coefficients"):
        check_intrinsics(_Intr(dist=np.zeros(3)))
    with pytest.raises(ArgumentError, match="image size 0x48"):
        check_intrinsics(_Intr(width=0))


def test_check_params_unknown_key() -> None:
    assert check_params("b", {"a": 2}, {"a": 1, "c": 3}) == {"a": 2, "c": 3}
    with pytest.raises(ConfigError, match=r"estimate.b: unknown parameter\(s\) \['z'\]"):
        check_params("b", {"z": 1}, {"a": 1})


def test_to_gray() -> None:
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 2] = 255  # red in BGR
    g = to_gray("b", 0, bgr, 5, 4)
    assert g.shape == (4, 5) and int(g[0, 0]) == 76  # 0.299 * 255, OpenCV's BGR2GRAY weights
    with pytest.raises(ArgumentError, match="is 5x4; the intrinsics are for 6x4"):
        to_gray("b", 3, bgr, 6, 4)
    with pytest.raises(ArgumentError, match="dtype float64"):
        to_gray("b", 3, np.zeros((4, 5)), 5, 4)


def test_real_intrinsics_class_is_accepted() -> None:
    from softpipe.slam.base import distortion_model
    from softpipe.sources.intrinsics import read_intrinsics

    from .conftest import REPO

    path = REPO / "datasets" / "raw" / "demo" / "intrinsics.yaml"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    intr = read_intrinsics(path)
    w, h, K, dist = check_intrinsics(intr)
    assert np.array_equal(dist, np.ravel(intr.dist))
    assert (w, h) == (intr.width, intr.height) and np.array_equal(K, intr.K)
    assert distortion_model(intr) == intr.model
