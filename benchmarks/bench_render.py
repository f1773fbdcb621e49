"""Renderer throughput on one core: prints one JSON object of frames/s per resolution.

Usage: python benchmarks/bench_render.py [--frames N] [--scene room|cage]

The camera sweeps the room scene (or looks down into the cage) with the default realism
switches (noise, motion blur, exposure drift, distortion), as the simulate stage renders.
OpenCV is pinned to one thread so that the figure is per core.
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from softpipe.geometry import transform_from_rt
from softpipe.sim.camera import PinholeCamera
from softpipe.sim.render import Renderer, RenderOptions
from softpipe.sim.scenes import cage_scene, room_scene

SIZES = ((640, 480), (960, 540), (1920, 1080))


def _poses(scene: str, n: int) -> list[np.ndarray]:
    out = []
    for k in range(n + 1):
        s = k / max(n, 1)
        if scene == "room":
            R0 = np.column_stack([[0.0, -1, 0], [0, 0, -1], [1.0, 0, 0]])  # optical z along +x_E
            R = Rotation.from_euler("z", 0.6 * np.sin(2 * np.pi * s)).as_matrix() @ R0
            t = np.array([-1.5, 0.3 * s, 1.3])
        else:
            R = Rotation.from_euler("x", np.pi + 0.2 * np.sin(2 * np.pi * s)).as_matrix()
            t = np.array([0.05 * s, 0.0, 0.64])
        out.append(transform_from_rt(R, t))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--scene", choices=("room", "cage"), default="room")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    scene = room_scene(0) if args.scene == "room" else cage_scene(0)
    poses = _poses(args.scene, args.frames)
    result: dict[str, object] = {"scene": args.scene, "frames": args.frames, "threads": 1}
    for w, h in SIZES:
        cam = PinholeCamera.from_fov(w, h, 62.2, (-0.12, 0.05, 0.0005, -0.0003, 0.0))
        r = Renderer(cam, scene, RenderOptions(), seed=0)
        r.render(poses[0], 0)  # warm-up
        t0 = time.perf_counter()
        for k in range(1, len(poses)):
            r.render(poses[k], k, poses[k - 1])
        dt = time.perf_counter() - t0
        result[f"{w}x{h}_fps"] = round(args.frames / dt, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
