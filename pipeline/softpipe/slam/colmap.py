"""Offline structure from motion through ``pycolmap`` (COLMAP 3.10+ / 4.x bindings).

Steps for one camera, in a temporary folder: frames written as PNG; SIFT feature extraction with
the trial's intrinsics fixed (one ``OPENCV`` camera shared by all frames); sequential matching of
each frame with its ``overlap`` successors (plus vocabulary-tree loop detection when a local
``vocab_tree`` file is given: COLMAP would otherwise download one, which softpipe never does);
incremental mapping, which registers every frame it can; a final global bundle adjustment.

When the mapper splits the sequence into several models, the model holding the trajectory start
(the first registered frame at or after ``trajectory_start``) is kept; frames registered only in
other models are flagged ``other_map`` and get no pose. Poses are ``T_slam_C`` = inverse of
COLMAP's ``cam_from_world``, in the kept model's world frame (arbitrary scale).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from softpipe.errors import ArgumentError, SlamError
from softpipe.slam.base import (
    CameraTrack,
    IntrinsicsLike,
    check_intrinsics,
    check_params,
    distortion_model,
    empty_poses,
    fill_skipped,
    strided,
    to_gray,
)

NAME = "colmap"

#: Parameters of the ``estimate.colmap`` group and their defaults.
DEFAULTS: dict[str, Any] = {
    "max_features": 4096,  # SIFT features per frame
    "overlap": 10,  # sequential matching: each frame against this many following frames
    "quadratic_overlap": True,  # also match frames 2^k apart (helps bridge weak stretches)
    "vocab_tree": None,  # local COLMAP vocabulary-tree file for loop detection; None = off
    "num_threads": -1,  # -1: all cores
    "seed": 0,  # COLMAP's random seed, for repeatable reconstructions
    "trajectory_start": 0,
    "global_ba": True,  # a final global bundle adjustment of the kept model
    "global_ba_iterations": 50,
    "log_level": 2,  # COLMAP (glog) messages below this level are dropped: 0 info, 1 warning, 2 error
    "min_model_size": 5,
    # Smallest triangulation angle (deg) of the initial pair. COLMAP's 16 deg refuses a tip camera's
    # short calibration move (a few cm at half a metre: 5-10 deg); 4 deg still gives stable depth.
    "init_min_tri_angle": 4.0,
    # Smallest triangulation angle (deg) of every later point, when it is made and when the mapper
    # filters (COLMAP's triangulation.min_angle and mapper.filter_min_tri_angle, 1.5 by default):
    # a short robot's tip camera gives its views about 0.6 deg (softpipe.slam.parallax).
    "min_tri_angle": 1.5,
    # Reconstruct every stride-th frame from the trajectory start on (1: every frame); the frames
    # between two registered ones get the SE(3) interpolation of their poses (base.fill_skipped).
    "stride": 1,
}


def _name(i: int) -> str:
    return f"frame_{i:08d}.png"


def _frame_of(name: str) -> int:
    return int(Path(name).stem.split("_")[-1])


class ColmapBackend:
    """Incremental SfM on one camera's frames (see the module docstring)."""

    name = NAME

    def run(
        self, frames: Iterable[tuple[int, np.ndarray]], intrinsics: IntrinsicsLike, params: Mapping[str, Any]
    ) -> CameraTrack:
        """``params``: the ``estimate.colmap`` group (keys of :data:`DEFAULTS`)."""
        import cv2
        import pycolmap

        p = check_params(NAME, params, DEFAULTS)
        for key, lo in (("max_features", 16), ("overlap", 1), ("min_model_size", 2), ("stride", 1)):
            if int(p[key]) < lo:
                raise ArgumentError(f"estimate.colmap.{key}: found {p[key]}; expected an integer >= {lo}")
        if not 0.0 < float(p["min_tri_angle"]) < 90.0:
            raise ArgumentError(
                f"estimate.colmap.min_tri_angle: found {p['min_tri_angle']}; expected degrees in (0, 90)"
            )
        if p["vocab_tree"] is not None and not Path(p["vocab_tree"]).is_file():
            raise ArgumentError(
                f"estimate.colmap.vocab_tree: {p['vocab_tree']} does not exist; expected a local COLMAP "
                "vocabulary-tree file (or null to match sequentially without loop detection)"
            )
        width, height, K, dist = check_intrinsics(intrinsics)
        d = np.zeros(4)
        if distortion_model(intrinsics) == "equidistant":
            model = "OPENCV_FISHEYE"  # fx fy cx cy k1 k2 k3 k4, the model of cv2.fisheye
            d = dist[:4].copy()
        elif dist.size > 4 and np.any(dist[4:] != 0):
            # COLMAP's OPENCV model has k1 k2 p1 p2; FULL_OPENCV adds k3..k6.
            model = "FULL_OPENCV"
            d = np.zeros(8)
            d[: min(8, dist.size)] = dist[:8]
            if dist.size > 8 and np.any(dist[8:] != 0):
                raise ArgumentError(
                    f"intrinsics.dist: {dist.size} coefficients with thin-prism/tilt terms; "
                    "COLMAP takes at most 8"
                )
        else:
            model = "OPENCV"
            d[: min(4, dist.size)] = dist[:4]
        cam_params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d.tolist()]
        timings: dict[str, float] = {}
        saved_level = pycolmap.logging.minloglevel
        pycolmap.logging.minloglevel = int(p["log_level"])  # COLMAP logs to stderr through glog
        stride = int(p["stride"])
        every: list[int] = []  # every frame index given, reconstructed or not
        fed = strided(frames, stride, int(p["trajectory_start"]), every)
        try:
            track = self._reconstruct(fed, width, height, model, cam_params, p, timings, pycolmap, cv2)
            if stride > 1:
                return fill_skipped(track, np.asarray(every, np.int64), dict(track.info), stride)
            return track
        finally:
            pycolmap.logging.minloglevel = saved_level

    def _reconstruct(
        self, frames: Iterable[tuple[int, np.ndarray]], width: int, height: int, model: str,
        cam_params: list[float], p: dict[str, Any], timings: dict[str, float], pycolmap: Any, cv2: Any,
    ) -> CameraTrack:  # fmt: skip
        import tempfile

        with tempfile.TemporaryDirectory(prefix="softpipe-colmap-") as tmp_name:
            tmp = Path(tmp_name)
            images = tmp / "images"
            images.mkdir()
            t0 = time.perf_counter()
            idx: list[int] = []
            for i, img in frames:
                i = int(i)
                if idx and i <= idx[-1]:
                    raise ArgumentError(
                        f"{NAME}: frame {i} after frame {idx[-1]}; expected increasing frames"
                    )
                gray = to_gray(NAME, i, img, width, height)
                if not cv2.imwrite(str(images / _name(i)), gray):
                    raise SlamError(f"{images / _name(i)}: could not write the frame for COLMAP")
                idx.append(i)
            frame = np.asarray(idx, np.int64)
            timings["write_s"] = time.perf_counter() - t0
            n = frame.size
            if n < 2:
                raise ArgumentError(
                    f"{NAME}: {n} frame(s) given; expected at least 2 for structure from motion"
                )
            db = tmp / "database.db"
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = model
            reader.camera_params = ",".join(repr(float(v)) for v in cam_params)
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.num_threads = int(p["num_threads"])
            extraction.sift.max_num_features = int(p["max_features"])
            t0 = time.perf_counter()
            pycolmap.extract_features(
                db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                extraction_options=extraction, device=pycolmap.Device.cpu,
            )  # fmt: skip
            timings["extract_s"] = time.perf_counter() - t0
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = int(p["overlap"])
            pairing.quadratic_overlap = bool(p["quadratic_overlap"])
            pairing.num_threads = int(p["num_threads"])
            if p["vocab_tree"] is not None:
                pairing.loop_detection = True
                pairing.vocab_tree_path = str(p["vocab_tree"])
            matching = pycolmap.FeatureMatchingOptions()
            matching.num_threads = int(p["num_threads"])
            t0 = time.perf_counter()
            pycolmap.match_sequential(
                db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
            )
            timings["match_s"] = time.perf_counter() - t0
            opts = pycolmap.IncrementalPipelineOptions()
            opts.num_threads = int(p["num_threads"])
            opts.random_seed = int(p["seed"])
            opts.min_model_size = int(p["min_model_size"])
            opts.mapper.init_min_tri_angle = float(p["init_min_tri_angle"])
            opts.triangulation.min_angle = float(p["min_tri_angle"])
            opts.mapper.filter_min_tri_angle = float(p["min_tri_angle"])
            # The intrinsics are calibrated: keep them fixed rather than let SfM re-estimate them.
            opts.ba_refine_focal_length = False
            opts.ba_refine_principal_point = False
            opts.ba_refine_extra_params = False
            opts.extract_colors = False
            out = tmp / "sparse"
            out.mkdir()
            t0 = time.perf_counter()
            models = pycolmap.incremental_mapping(db, images, out, options=opts)
            timings["map_s"] = time.perf_counter() - t0
            return self._assemble(frame, models, p, timings, pycolmap, model)

    def _assemble(
        self,
        frame: NDArray[np.int64],
        models: Mapping[int, Any],
        p: dict[str, Any],
        timings: dict[str, float],
        pycolmap: Any,
        camera_model: str = "",
    ) -> CameraTrack:  # fmt: skip
        n = frame.size
        pos = {int(f): j for j, f in enumerate(frame)}
        reg: dict[int, dict[int, Any]] = {}  # model id -> {frame: image}
        for mid, rec in models.items():
            reg[int(mid)] = {_frame_of(img.name): img for img in rec.images.values() if img.has_pose}
        start = int(p["trajectory_start"])

        def first_at_or_after(mid: int) -> int:
            later = [f for f in reg[mid] if f >= start]
            return min(later) if later else np.iinfo(np.int64).max

        kept = min(reg, key=lambda m: (first_at_or_after(m), -len(reg[m]))) if reg else -1
        T = empty_poses(n)
        state = np.full(n, "lost", dtype="<U16")
        points = np.zeros(n, np.int64)
        map_id = np.full(n, -1, np.int64)
        map_points = None
        if kept >= 0:
            rec = models[kept]
            if p["global_ba"]:
                t0 = time.perf_counter()
                ba = pycolmap.BundleAdjustmentOptions()
                ba.refine_focal_length = False  # calibrated intrinsics stay fixed, as in mapping
                ba.refine_extra_params = False
                ba.print_summary = False
                ba.ceres.solver_options.function_tolerance = 1e-7
                ba.ceres.solver_options.max_num_iterations = int(p["global_ba_iterations"])
                pycolmap.bundle_adjustment(rec, ba)
                timings["global_ba_s"] = time.perf_counter() - t0
                reg[kept] = {_frame_of(img.name): img for img in rec.images.values() if img.has_pose}
            for mid, imgs in reg.items():
                for f in imgs:
                    if mid != kept and f not in reg[kept]:
                        state[pos[f]] = "other_map"
                        map_id[pos[f]] = mid
            for f, img in reg[kept].items():
                j = pos[f]
                cfw = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
                M = np.eye(4)
                M[:3, :4] = np.asarray(cfw.matrix())
                T[j] = np.linalg.inv(M)
                state[j] = "ok"
                points[j] = int(img.num_points3D)
                map_id[j] = kept
            map_points = np.array([pt.xyz for pt in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
        info = {
            "version": f"pycolmap {pycolmap.__version__}",
            "settings": dict(p),
            "vocabulary": p["vocab_tree"],
            "timings": {**timings, "frames_per_s": n / max(sum(timings.values()), 1e-9)},
            "resets": 0,
            "maps": [{"model": mid, "frames": len(imgs)} for mid, imgs in sorted(reg.items())],
            "kept_model": kept,
            "camera_model": camera_model,
        }
        return CameraTrack(NAME, frame, T, state, points, map_id, map_points, np.zeros(n, bool), info)
