"""The ``simulate`` stage: synthetic trials in the lab's raw format, plus the truth beside them.

One folder per trial, laid out as a real recording (DESIGN.md section 4)::

    <trial>/trial.yaml  <camera>.mp4  <camera>_pts.txt  intrinsics.yaml  take.csv  [run/ (ROS2 bag)]
    <trial>/truth/truth.json  q.parquet  camera_poses.parquet      # never read by the pipeline

Clocks: frames are rendered at motion-clock times tau (s, 0 at the first frame) with a little
timing jitter and a few dropped frames; the camera clock is t_camera = tau (µs resolution, as
picamera2 writes). Motion capture samples at 120 Hz from ``pre`` seconds before the first
frame to ``post`` seconds after the last, so ``t_mocap = t_camera + offset_s`` with
``offset_s = pre`` (recorded in truth.json, trial.yaml says ``auto``).

Poses: ground truth T_S0_C per frame, S0 the robot base at t0 (after the calibration move).
Motion capture sees a base rigid body (T_Bbase_S0 offset) and a marker ring near each camera
(T_B_C offset), in Motive's Y-up world W, with measurement noise and occlusion gaps.

Each trial is written into a temporary folder and renamed into place, so a failure leaves
nothing behind; trials are independent and deterministic in (study seed, trial), whatever
``jobs`` is.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from softpipe.errors import SimulationError, SoftpipeError
from softpipe.geometry import invert_transform, pose7_from_transform, transform_from_rt
from softpipe.sim.deform import camera_poses_for
from softpipe.sim.presets import GRAVITY_E, T_W_E, TrialPlan, study_plans
from softpipe.sim.render import Renderer
from softpipe.sim.scenes import Scene, cage_scene, room_scene
from softpipe.sources.tables import Column, TableSchema, atomic_path, write_json, write_table

FloatArray = NDArray[np.float64]

MOCAP_RATE_HZ = 120.0
BAG_EPOCH_NS = 1_796_896_800_000_000_000  # 2026-12-10 10:00:00 UTC
POSITION_NOISE_M = 0.00015
ROTATION_NOISE_RAD = math.radians(0.08)

# Truth tables: defined here, not in the shared registry, because only tests and studies read
# them (the pipeline must never see the truth).
TRUTH_Q = TableSchema(
    name="sim_truth_q",
    version=1,
    description="Commanded configuration of every segment at every written video frame (simulation truth).",
    columns=(
        Column("frame", "int64", "0-based index of the frame in the written video"),
        Column("t_camera_ns", "int64", "frame time on the camera clock", "ns"),
        Column("segment", "string", "segment name"),
        Column("dx", "float64", "Delta_x", "m"),
        Column("dy", "float64", "Delta_y", "m"),
        Column("dl", "float64", "elongation delta L", "m"),
    ),
)
TRUTH_POSES = TableSchema(
    name="sim_truth_camera_poses",
    version=1,
    description="True camera poses T_S0_C at every written video frame (simulation truth).",
    frames="S0->C",
    columns=(
        Column("camera", "string", "camera name"),
        Column("frame", "int64", "0-based index of the frame in the written video"),
        Column("t_camera_ns", "int64", "frame time on the camera clock", "ns"),
        *(
            Column(n, "float64", "pose of C in S0", "m" if n.startswith("t") else "")
            for n in ("tx", "ty", "tz", "qw", "qx", "qy", "qz")
        ),
    ),
)


@dataclass(frozen=True)
class SimulateResult:
    """What a study wrote: the trial folders, in plan order."""

    study: str
    trial_dirs: tuple[Path, ...]


@lru_cache(maxsize=4)
def _scene(name: str, seed: int) -> Scene:
    return room_scene(seed) if name == "room" else cage_scene(seed)


def _robot(plan: TrialPlan) -> Any:
    from softpipe.kinematics import Camera, Robot, Segment

    return Robot(
        tuple(Segment(s.name, s.length_m, s.delta_radius_m, s.extensible) for s in plan.segments),
        tuple(Camera(c.name, c.segment, c.arc_length_m) for c in plan.cameras),
    )


def _mount(T: FloatArray) -> dict[str, list[float]]:
    p = pose7_from_transform(T)
    return {
        "translation_m": [round(float(x), 9) for x in p[:3]],
        "rotation_wxyz": [round(float(x), 9) for x in p[3:]],
    }


def _offsets(rng: np.random.Generator, n: int) -> list[FloatArray]:
    """Rigid-body-to-frame offsets as Motive gives them: a marker ring 1-3 cm from the camera,
    its axes wherever the body was defined (random rotation)."""
    out = []
    for _ in range(n):
        t = rng.normal(0.0, 1.0, 3)
        t = t / np.linalg.norm(t) * rng.uniform(0.01, 0.03)
        R = Rotation.from_rotvec(rng.normal(0.0, 0.6, 3)).as_matrix()
        out.append(transform_from_rt(R, t))
    return out


class _Timeline:
    """Frame times (kept frames), mocap times, and the clock offset of one trial."""

    def __init__(self, plan: TrialPlan, rng: np.random.Generator) -> None:
        m = plan.motion
        n = m.n_frames
        tau = m.frame_times() + rng.normal(0.0, 5e-5, n)  # ~50 µs sensor timing jitter
        tau[0] = 0.0
        keep = np.ones(n, bool)
        if plan.dropped_frames and n > 20 + 2 * plan.dropped_frames:
            # Drops never hit the first or last 10 frames (the recording starts and ends clean), nor
            # t0: the trial declares its first frame after the calibration move as the straight
            # start (the contract), so a drop there moves to the last kept frame before it (the
            # robot rests straight there too).
            drops = rng.choice(np.arange(10, n - 10), plan.dropped_frames, replace=False)
            t0 = m.calib_frames
            if m.calib_frames > 0 and t0 in drops:
                earlier = set(range(10, t0)) - set(drops.tolist())
                drops[drops == t0] = (
                    max(earlier) if earlier else min(set(range(t0 + 1, n - 10)) - set(drops.tolist()))
                )
            keep[drops] = False
        self.frame_ids = np.flatnonzero(keep)  # motion frame index of each written frame
        self.t_camera_ns = (np.round(tau[keep] * 1e6) * 1000).astype(np.int64)
        self.tau = self.t_camera_ns / 1e9
        self.pre = float(rng.uniform(0.8, 1.6))
        post = float(rng.uniform(0.5, 1.0))
        n_mocap = math.ceil((self.pre + self.tau[-1] + post) * MOCAP_RATE_HZ)
        self.mocap_t_ns = np.round(np.arange(n_mocap) * 1e9 / MOCAP_RATE_HZ).astype(np.int64)
        self.mocap_tau = self.mocap_t_ns / 1e9 - self.pre


def _poses(plan: TrialPlan, robot: Any, tau: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(q (N, nS, 3), T_S0_base (N, 4, 4), T_S0_C (N, nC, 4, 4)) at motion-clock times tau."""
    q = plan.motion.q(tau)
    off = plan.motion.base_offset(tau)
    T_S0_base = transform_from_rt(np.broadcast_to(np.eye(3), (len(tau), 3, 3)), off)
    g_S0 = plan.T_E_S0[:3, :3].T @ np.asarray(GRAVITY_E)
    T_base_C = camera_poses_for(plan.deformation, q, robot, plan.rod, g_S0)
    return q, T_S0_base, T_S0_base[:, None] @ T_base_C


def _check_geometry(plan: TrialPlan, scene: Scene, T_E_C: FloatArray) -> None:
    """Refuse trials whose cameras leave the free space of the scene (walls, furniture, floor)."""
    p = T_E_C[..., :3, 3].reshape(-1, 3)
    bad = np.flatnonzero(scene.blocked(p))
    if bad.size:
        lo, hi = scene.free_space
        raise SimulationError(
            f"trial {plan.name}: camera position {np.round(p[bad[0]], 3).tolist()} m (scene frame) is "
            f"outside the free space {list(lo)}..{list(hi)} of the {plan.scene} scene or inside its "
            "furniture; expected a robot that fits the scene (shorter segments or another start pose)"
        )


def _noisy_track(
    name: str, t_ns: NDArray[np.int64], T_W_B: FloatArray, rng: np.random.Generator, gaps: int
) -> Any:
    from softpipe.sources.mocap import BodyTrack

    n = len(t_ns)
    dR = Rotation.from_rotvec(rng.normal(0.0, ROTATION_NOISE_RAD, (n, 3))).as_matrix()
    T = T_W_B.copy()
    T[:, :3, :3] = T[:, :3, :3] @ dR
    T[:, :3, 3] += rng.normal(0.0, POSITION_NOISE_M, (n, 3))
    pose = pose7_from_transform(T)
    valid = np.ones(n, bool)
    for _ in range(gaps):
        length = int(rng.integers(3, 30))
        start = int(rng.integers(0, max(1, n - length)))
        valid[start : start + length] = False
    pose[~valid] = np.nan
    return BodyTrack(name, t_ns, pose, valid)


def _name_bag_file(bag: Path) -> None:
    """Give the rosbag2 storage file the bag's own name (``run/run.db3``), reproducibly.

    The bag writer writes into a temporary folder and renames it, and rosbag2 names its .db3
    after the folder it was opened on, in metadata.yaml and in the database's own metadata
    row; the file would keep the random temporary name and the trial's bytes would change from
    run to run. The name is replaced in both places and the database is vacuumed so that no
    trace of the old name is left in its free pages.
    """
    import sqlite3

    meta = bag / "metadata.yaml"
    dbs = sorted(bag.glob("*.db3"))
    if len(dbs) != 1:
        raise SimulationError(
            f"{bag}: expected one .db3 file in the written bag, found {[p.name for p in dbs]}"
        )
    old, want = dbs[0].name, f"{bag.name}.db3"
    if old == want:
        return
    text = meta.read_text(encoding="utf-8")
    if text.count(old) != 2:
        raise SimulationError(
            f"{meta}: expected the storage file name {old} twice (files, relative_file_paths)"
        )
    db = bag / want
    dbs[0].rename(db)
    meta.write_text(text.replace(old, want), encoding="utf-8")
    con = sqlite3.connect(db)
    try:
        with con:
            con.execute("UPDATE metadata SET metadata = replace(metadata, ?, ?)", (old, want))
        con.execute("VACUUM")
    finally:
        con.close()


def _write_map_video(plan: TrialPlan, scene: Scene, T_E_C0: FloatArray, path: Path, seed: int) -> None:
    """Render a scene-mapping video (``plan.map_frames`` frames of map_sweep from T_E_C0) to ``path``."""
    from softpipe.sim.motion import map_sweep
    from softpipe.sources.video import write_video

    T_E_C = T_E_C0 @ map_sweep(plan.map_frames)
    _check_geometry(plan, scene, T_E_C)
    renderer = Renderer(plan.camera, scene, plan.render, seed=seed)

    def frames() -> Iterator[NDArray[np.uint8]]:
        for k in range(len(T_E_C)):
            rgb = renderer.render(T_E_C[k], k, T_E_C[k - 1] if k else None)
            yield np.ascontiguousarray(rgb[:, :, ::-1])  # the writer takes BGR

    t_ns = np.rint(np.arange(len(T_E_C)) * (1e9 / plan.motion.fps)).astype(np.int64)
    write_video(path, frames(), t_ns, fps_nominal=plan.motion.fps, crf=plan.crf)


def _map_seed(plan: TrialPlan, camera: str) -> int:
    # Its own stream: adding a map video changes nothing else the trial draws.
    return int(np.random.default_rng([plan.seed, *f"{plan.name}/{camera}/map".encode()]).integers(2**31))


def _straight_poses(plan: TrialPlan) -> FloatArray:
    """T_E_C of every camera at the trajectory start (the straight robot after the calibration move)."""
    tau0 = np.array([plan.motion.calib_frames / plan.motion.fps])
    _, _, T_S0_C = _poses(plan, _robot(plan), tau0)
    return np.asarray(plan.T_E_S0 @ T_S0_C[0])


def add_map_videos(plan: TrialPlan, trial_dir: Path | str) -> list[Path]:
    """Give an existing trial folder of ``plan`` its map videos (``plan.map_frames`` > 0).

    Renders ``<camera>_map.mp4`` for each camera that has none and names it in trial.yaml
    (rewritten by rename, so a trial folder hard-linked from another keeps that one's file).
    Returns the videos written.
    """
    from softpipe.sources.trial import TrialSpec, dump_trial_yaml, load_trial

    if plan.map_frames <= 0:
        raise SimulationError(f"trial {plan.name}: map_frames={plan.map_frames}; expected > 0")
    root = Path(trial_dir)
    spec = load_trial(root).spec
    scene = _scene(plan.scene, plan.scene_seed)
    T0 = _straight_poses(plan)
    written = []
    for ci, cam in enumerate(plan.cameras):
        path = root / f"{cam.name}_map.mp4"
        if not path.is_file():
            _write_map_video(plan, scene, T0[ci], path, _map_seed(plan, cam.name))  # written atomically
            written.append(path)
    doc = spec.model_dump(mode="json", exclude_none=True)
    for c in doc["cameras"]:
        c["map_video"] = f"{c['name']}_map.mp4"
    with atomic_path(root / "trial.yaml") as tmp:
        tmp.write_text(dump_trial_yaml(TrialSpec.model_validate(doc)), encoding="utf-8")
    return written


def write_trial(plan: TrialPlan, out_dir: Path | str) -> Path:
    """Write one trial folder ``out_dir / plan.name`` (atomically); returns its path."""
    from softpipe.sources.intrinsics import Intrinsics, write_intrinsics
    from softpipe.sources.motive import write_motive_csv
    from softpipe.sources.rosbag import write_rosbag_poses
    from softpipe.sources.trial import TrialSpec, dump_trial_yaml
    from softpipe.sources.video import write_timestamps_file, write_video

    target = Path(out_dir) / plan.name
    rng = np.random.default_rng([plan.seed, *plan.name.encode()])
    robot = _robot(plan)
    tl = _Timeline(plan, rng)
    q, _, T_S0_C = _poses(plan, robot, tl.tau)
    _, T_S0_base_m, T_S0_C_m = _poses(plan, robot, tl.mocap_tau)
    _, _, T_S0_C_prev = _poses(plan, robot, tl.tau - 1.0 / plan.motion.fps)
    T_E_C = plan.T_E_S0 @ T_S0_C
    scene = _scene(plan.scene, plan.scene_seed)
    _check_geometry(plan, scene, T_E_C)
    _check_geometry(plan, scene, plan.T_E_S0 @ T_S0_C_m)
    T_Bbase_S0, *T_B_C = _offsets(rng, 1 + len(plan.cameras))
    T_W_S0 = T_W_E @ plan.T_E_S0
    gaps = [int(rng.integers(1, 4)) for _ in plan.cameras]
    d = {s.name: s.delta_radius_m for s in plan.segments}
    theta_max = plan.motion.theta_max([s.delta_radius_m for s in plan.segments])

    T_map0 = _straight_poses(plan) if plan.map_frames > 0 else None  # where add_map_videos starts them
    with atomic_path(target) as tmp:
        tmp.mkdir(parents=True)
        for ci, cam in enumerate(plan.cameras):
            renderer = Renderer(plan.camera, scene, plan.render, seed=int(rng.integers(2**31)))

            def frames(ci: int = ci, renderer: Renderer = renderer) -> Iterator[NDArray[np.uint8]]:
                for k, fid in enumerate(tl.frame_ids):
                    rgb = renderer.render(T_E_C[k, ci], int(fid), plan.T_E_S0 @ T_S0_C_prev[k, ci])
                    yield np.ascontiguousarray(rgb[:, :, ::-1])  # the writer takes BGR

            write_video(
                tmp / f"{cam.name}.mp4", frames(), tl.t_camera_ns, fps_nominal=plan.motion.fps, crf=plan.crf
            )
            write_timestamps_file(tmp / f"{cam.name}_pts.txt", tl.t_camera_ns)
            if T_map0 is not None:
                path = tmp / f"{cam.name}_map.mp4"
                _write_map_video(plan, scene, T_map0[ci], path, _map_seed(plan, cam.name))
        c = plan.camera
        write_intrinsics(
            tmp / "intrinsics.yaml",
            Intrinsics(c.width, c.height, c.K, c.dist_array, "radtan", "softpipe simulate"),
        )
        # Motion capture: base body and one ring per camera, in W.
        T_W_base = T_W_S0 @ T_S0_base_m @ invert_transform(T_Bbase_S0)
        bodies = {"base": _noisy_track("base", tl.mocap_t_ns, T_W_base, rng, 0)}
        for ci, cam in enumerate(plan.cameras):
            T_W_B = T_W_S0 @ T_S0_C_m[:, ci] @ invert_transform(T_B_C[ci])
            bodies[cam.ring] = _noisy_track(cam.ring, tl.mocap_t_ns, T_W_B, rng, gaps[ci])
        write_motive_csv(
            tmp / "take.csv",
            bodies,
            rate_hz=MOCAP_RATE_HZ,
            length_unit="mm",
            format_version="1.23",
            take_name=plan.name,
            start_time="2026-12-12 10.00.00.000 AM",
        )
        if plan.write_bag:
            # ROS stamps are wall-clock (Unix) times: the bag's mocap clock is the CSV's plus
            # BAG_EPOCH_NS (recorded in truth.json).
            from softpipe.sources.mocap import BodyTrack

            shifted = {
                k: BodyTrack(b.name, b.t_ns + BAG_EPOCH_NS, np.array(b.pose), np.array(b.valid))
                for k, b in bodies.items()
            }
            write_rosbag_poses(tmp / "run", shifted, version="ros2")
            _name_bag_file(tmp / "run")
        calib = plan.motion.calib_frames
        kept_calib = int(np.sum(tl.frame_ids < calib))
        spec = {
            "schema_version": 1,
            "robot": {
                "segments": [
                    {
                        "name": s.name,
                        "length_m": s.length_m,
                        "delta_radius_m": s.delta_radius_m,
                        "extensible": s.extensible,
                    }
                    for s in plan.segments
                ]
            },
            "cameras": [
                {
                    "name": cam.name,
                    "segment": plan.segments[cam.segment].name,
                    "arc_length_m": cam.arc_length_m,
                    "mount": _mount(np.eye(4)),
                    "video": f"{cam.name}.mp4",
                    "timestamps": f"{cam.name}_pts.txt",
                    "intrinsics": "intrinsics.yaml",
                    **({"map_video": f"{cam.name}_map.mp4"} if plan.map_frames > 0 else {}),
                    **(
                        {
                            "calibration": {
                                "first_frame": 0,
                                "last_frame": kept_calib - 1,
                                "baseline_m": plan.motion.baseline_m,
                            }
                        }
                        if kept_calib > 1
                        else {}
                    ),
                }
                for cam in plan.cameras
            ],
            "groundtruth": {
                "file": "take.csv",
                "base": {"rigid_body": "base", "body_to_base": _mount(T_Bbase_S0)},
                "bodies": [
                    {"camera": cam.name, "rigid_body": cam.ring, "body_to_camera": _mount(T_B_C[ci])}
                    for ci, cam in enumerate(plan.cameras)
                ],
            },
            "sync": {"offset_s": "auto"},
            "tags": {
                **dict(plan.tags),
                "study": plan.study,
                "scene": plan.scene,
                "deformation": plan.deformation,
                "d": ",".join(f"{s.delta_radius_m:.6g}" for s in plan.segments),
                "theta_max": round(float(theta_max.max()), 6),
                "simulated": "yes",
            },
        }
        (tmp / "trial.yaml").write_text(dump_trial_yaml(TrialSpec.model_validate(spec)), encoding="utf-8")
        truth = tmp / "truth"
        truth.mkdir()
        write_json(
            truth / "truth.json",
            {
                "study": plan.study,
                "trial": plan.name,
                "seed": plan.seed,
                "clock": {
                    "offset_s": tl.pre,
                    "relation": "t_mocap = t_camera + offset_s",
                    "bag_epoch_ns": BAG_EPOCH_NS if plan.write_bag else None,
                },
                "t0_frame": kept_calib,
                "frames_written": len(tl.frame_ids),
                "dropped_motion_frames": sorted(
                    set(range(plan.motion.n_frames)) - set(tl.frame_ids.tolist())
                ),
                "body_to_camera": {cam.ring: _mount(T_B_C[ci]) for ci, cam in enumerate(plan.cameras)},
                "body_to_base": _mount(T_Bbase_S0),
                "T_W_S0": _mount(T_W_S0),
                "delta_radius_m": d,
                "theta_max_rad": {s.name: round(float(theta_max[i]), 9) for i, s in enumerate(plan.segments)},
                "deformation": plan.deformation,
                "scene": plan.scene,
                "scene_seed": plan.scene_seed,
                "mocap": {
                    "rate_hz": MOCAP_RATE_HZ,
                    "position_noise_m": POSITION_NOISE_M,
                    "rotation_noise_rad": ROTATION_NOISE_RAD,
                },
            },
        )
        nf, nS = len(tl.frame_ids), len(plan.segments)
        write_table(
            truth / "q.parquet",
            TRUTH_Q,
            {
                "frame": np.repeat(np.arange(nf), nS),
                "t_camera_ns": np.repeat(tl.t_camera_ns, nS),
                "segment": [s.name for s in plan.segments] * nf,
                "dx": q[:, :, 0].ravel(),
                "dy": q[:, :, 1].ravel(),
                "dl": q[:, :, 2].ravel(),
            },
        )
        nC = len(plan.cameras)
        p7 = pose7_from_transform(T_S0_C.transpose(1, 0, 2, 3)).reshape(nC * nf, 7)
        write_table(
            truth / "camera_poses.parquet",
            TRUTH_POSES,
            {
                "camera": np.repeat([c.name for c in plan.cameras], nf),
                "frame": np.tile(np.arange(nf), nC),
                "t_camera_ns": np.tile(tl.t_camera_ns, nC),
                **{k: p7[:, i] for i, k in enumerate(("tx", "ty", "tz", "qw", "qx", "qy", "qz"))},
            },
        )
    return target


def run_simulate(
    study: str,
    out_dir: Path | str,
    seed: int = 0,
    jobs: int = 1,
    plans: list[TrialPlan] | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> SimulateResult:
    """Write every trial of ``study`` (or the given ``plans``) under ``out_dir``.

    ``jobs`` > 1 renders trials in worker processes (OpenCV and PyAV hold the GIL for long
    stretches, so threads would not help). ``progress(done, total, trial)`` is called after
    each trial. A failed trial raises SimulationError naming it; finished trials stay.
    """
    if jobs < 1:
        raise SimulationError(f"--jobs: found {jobs}; expected >= 1")
    todo = plans if plans is not None else study_plans(study, seed)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SimulationError(f"--out: {out} exists and is not a folder; expected a folder")
    written: dict[str, Path] = {}
    if jobs == 1:
        for i, plan in enumerate(todo):
            written[plan.name] = _guarded(plan, out)
            if progress:
                progress(i + 1, len(todo), plan.name)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(_guarded, plan, out): plan.name for plan in todo}
            for i, fut in enumerate(as_completed(futures)):
                written[futures[fut]] = fut.result()
                if progress:
                    progress(i + 1, len(todo), futures[fut])
    return SimulateResult(study, tuple(written[p.name] for p in todo))


def _guarded(plan: TrialPlan, out: Path) -> Path:
    try:
        return write_trial(plan, out)
    except SoftpipeError as err:
        if isinstance(err, SimulationError):
            raise
        raise SimulationError(f"trial {plan.name}: {err}") from err


__all__ = ["TRUTH_POSES", "TRUTH_Q", "SimulateResult", "run_simulate", "write_trial"]
