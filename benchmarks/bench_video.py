"""Video I/O throughput: indexing (demux only), decoding to gray, and H.264 writing.

Writes test videos with :func:`softpipe.sources.video.write_video` into a temporary folder
(a textured scene panning across the frame, so the encoder and decoder do real work), then
prints one JSON object:

* ``index_1080p``: :func:`index_video` frames/s on a 1920x1080 MP4 (target >= 2000);
* ``index_raspivid_1080p``: the same on the real Pi raw H.264 stream with a timestamps file
  (when ``../shared/data`` is present);
* ``decode_gray_960x540`` / ``decode_gray_640x480``: :func:`iter_frames` (gray) frames/s;
* ``decode_gray_1080p_scaled_960x540``: 1080p decoded to gray and resized (INTER_AREA);
* ``write_640x480``: :func:`write_video` frames/s (libx264 veryfast, CRF 18, one thread;
  ``_threads2``: two encoder threads); ``write_<size>_once``: the first write of each video.

Each figure is the best of ``--repeat`` runs. Usage:
``python benchmarks/bench_video.py [--frames N] [--repeat K]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import av
import cv2
import numpy as np

from softpipe.sources.video import index_video, iter_frames, write_timestamps_file, write_video

REPO = Path(__file__).resolve().parents[1]
RASPIVID = REPO.parent / "shared" / "data" / "video" / "thinkier_raspivid-stream__test_raspivid_1080p.h264"


def scene_frames(n: int, width: int, height: int, seed: int = 0) -> Iterator[np.ndarray]:
    """BGR frames of a smooth random texture panning 3 px/frame with a little sensor noise."""
    rng = np.random.default_rng(seed)
    big = cv2.resize(
        rng.integers(0, 256, (height // 8 + 8, width // 8 + 8 + n // 2, 3), dtype=np.uint8),
        None,
        fx=8,
        fy=8,
        interpolation=cv2.INTER_CUBIC,
    )
    for i in range(n):
        x = 3 * i
        crop = big[:height, x : x + width]
        noise = rng.integers(-4, 5, crop.shape, dtype=np.int16)
        yield np.clip(crop.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def best_of(repeat: int, fn: Callable[[], int]) -> tuple[float, int]:
    """Smallest wall time of ``repeat`` calls of fn (which returns a frame count)."""
    best, count = float("inf"), 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        count = fn()
        best = min(best, time.perf_counter() - t0)
    return best, count


def rate(seconds: float, frames: int) -> dict[str, float | int]:
    return {"frames": frames, "seconds": round(seconds, 4), "frames_per_s": round(frames / seconds, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=240, help="frames per test video")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    n, rep = args.frames, args.repeat
    t_ns = np.arange(n, dtype=np.int64) * 33_333_000
    out: dict[str, object] = {
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "av": av.__version__,
        "ffmpeg": av.library_versions.get("libavcodec"),
        "note": "shared 2-core machine: provisional figures",
    }
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        videos = {}
        for w, h in ((1920, 1080), (960, 540), (640, 480)):
            path = d / f"v{w}x{h}.mp4"
            t0 = time.perf_counter()
            write_video(path, scene_frames(n, w, h), t_ns)
            out[f"write_{w}x{h}_once"] = rate(time.perf_counter() - t0, n)
            videos[(w, h)] = path
        out["index_1080p"] = rate(*best_of(rep, lambda: index_video(videos[(1920, 1080)]).n_frames))
        if RASPIVID.is_file():
            ts = write_timestamps_file(d / "pts.txt", np.arange(116, dtype=np.int64) * 33_333_000)
            out["index_raspivid_1080p"] = rate(*best_of(rep, lambda: index_video(RASPIVID, ts).n_frames))
        for w, h in ((960, 540), (640, 480)):
            path = videos[(w, h)]
            out[f"decode_gray_{w}x{h}"] = rate(*best_of(rep, lambda p=path: sum(1 for _ in iter_frames(p))))
        big = videos[(1920, 1080)]
        out["decode_gray_1080p_scaled_960x540"] = rate(
            *best_of(rep, lambda: sum(1 for _ in iter_frames(big, scale=(960, 540))))
        )
        out["decode_bgr_640x480"] = rate(
            *best_of(rep, lambda: sum(1 for _ in iter_frames(videos[(640, 480)], gray=False)))
        )
        frames640 = list(scene_frames(n, 640, 480))
        out["write_640x480"] = rate(*best_of(rep, lambda: write_video(d / "w.mp4", frames640, t_ns) and n))
        out["write_640x480_threads2"] = rate(
            *best_of(rep, lambda: write_video(d / "w.mp4", frames640, t_ns, threads=2) and n)
        )
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
