"""Video input and output through PyAV: frame index and exact times, decoding, H.264 writing.

Three jobs, one module:

* :func:`index_video` counts the frames of an MP4 / MKV / MOV file or a raw H.264 stream
  (Raspberry Pi ``raspivid`` / ``rpicam-vid``) by demuxing packets, without decoding them and
  without trusting the container's frame-count metadata, and gives every frame its time on
  the camera clock (``t_camera_ns``, int64 ns), either from the container's presentation
  timestamps (PTS) or from a picamera2 / mkvmerge "timecode format v2" file. Frames are in
  presentation order (PTS sorted, so B-frame reordering is undone). Gaps larger than
  :data:`DROP_GAP_FACTOR` median frame periods count as dropped frames.
* :func:`iter_frames` decodes with PyAV (frame threading) to gray or BGR ``uint8`` arrays,
  optionally resized with ``cv2.INTER_AREA``. Frames come in presentation order, so the n-th
  decoded frame is the n-th entry of the index.
* :func:`write_video` writes H.264 (libx264) MP4 with exact PTS taken from ``t_ns`` (missing
  times appear as PTS gaps, i.e. dropped frames), byte-for-byte deterministic for the same
  input; :func:`write_timestamps_file` writes the matching "timecode format v2" file.

Images stored in a ROS bag (``sensor_msgs/Image``, ``sensor_msgs/CompressedImage``) are an
alternative video source: :func:`index_bag_images` and :func:`iter_bag_frames`.

Times: ``t_camera_ns`` is int64 nanoseconds on the camera clock; PTS are integers in the
stream's time base (a :class:`fractions.Fraction` of a second).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import av
import av.error
import cv2
import numpy as np
from numpy.typing import NDArray

from softpipe.atomic import atomic_path
from softpipe.errors import ArgumentError, RosbagError, VideoError

__all__ = [
    "DROP_GAP_FACTOR",
    "TIMECODE_HEADER",
    "VideoIndex",
    "count_frames",
    "index_bag_images",
    "index_video",
    "iter_bag_frames",
    "iter_frames",
    "pts_from_t_ns",
    "read_timestamps_file",
    "write_timestamps_file",
    "write_video",
]

Int64Array = NDArray[np.int64]
Uint8Array = NDArray[np.uint8]
Scale = float | tuple[int, int] | None

#: A gap between consecutive frames longer than this many median periods holds dropped frames.
DROP_GAP_FACTOR = 1.5
#: First line of a picamera2 / mkvmerge timestamps file (mkvmerge also accepts "timestamp").
TIMECODE_HEADER = "# timecode format v2"
_HEADER_RE = re.compile(r"^#\s*time(code|stamp)\s+format\s+v2\s*$", re.IGNORECASE)
# Container formats in which FFmpeg sees an elementary stream with no timing of its own.
_RAW_FORMATS = frozenset({"h264", "hevc", "mjpeg", "m4v", "mpegvideo"})
_THREAD_TYPES = frozenset({"AUTO", "FRAME", "SLICE", "NONE"})
_CONTAINER_BY_SUFFIX = {".mp4": "mp4", ".m4v": "mp4", ".mov": "mov", ".mkv": "matroska"}
_WRITE_TIME_BASES = (Fraction(1, 90_000), Fraction(1, 1_000_000))
_DEMUX_ONLY_OPTIONS = {"skip_frame": "all", "threads": "1"}
_X264_PRESETS = (
    "ultrafast",
    "superfast",
    "veryfast",
    "faster",
    "fast",
    "medium",
    "slow",
    "slower",
    "veryslow",
    "placebo",
)
_NS = 1_000_000_000


@dataclass(frozen=True, eq=False)
class VideoIndex:
    """Frame index of one video, in presentation order; no pixels.

    Arrays have shape ``(n_frames,)`` and are read-only.

    Attributes:
        path: the video file (or ROS bag).
        codec: FFmpeg codec name (``h264``, ...) or, for bag images, ``ros:<encoding or format>``.
        width, height: frame size in pixels.
        n_frames: number of frames (packets that carry a picture).
        pts: int64 presentation timestamps in ``time_base`` units, sorted; a synthetic
            ``0..N-1`` for raw streams and bags, which have none.
        time_base: seconds per PTS unit, or None where ``pts`` is synthetic.
        t_camera_ns: int64 frame times on the camera clock, ns, strictly increasing.
        timestamps_source: ``"container"`` (the PTS), ``"file"`` (a timecode v2 file),
            ``"bag_header"`` (ROS header stamps) or ``"bag_record"`` (bag record times).
        nominal_fps: the rate the container declares (or FFmpeg infers from its PTS steps), None
            for raw streams and bags.
        dropped_before: int64 number of frames judged missing just before each frame
            (first entry 0), from gaps longer than ``DROP_GAP_FACTOR`` median periods.
        frame_period_ns: median frame period, ns (NaN for a one-frame video).
        warnings: human-readable notes about drops, variable rate or fallbacks.
    """

    path: Path
    codec: str
    width: int
    height: int
    n_frames: int
    pts: Int64Array
    time_base: Fraction | None
    t_camera_ns: Int64Array
    timestamps_source: str
    nominal_fps: float | None
    dropped_before: Int64Array
    frame_period_ns: float
    warnings: tuple[str, ...]

    @property
    def n_dropped(self) -> int:
        """Total number of frames judged dropped."""
        return int(self.dropped_before.sum())

    @property
    def duration_s(self) -> float:
        """Time from the first to the last frame, s (display only)."""
        return float(self.t_camera_ns[-1] - self.t_camera_ns[0]) / 1e9


# ----------------------------------------------------------------------------- helpers


def _readonly(a: NDArray[Any]) -> Int64Array:
    out = np.ascontiguousarray(a, dtype=np.int64)
    out.setflags(write=False)
    return out


def _u8(a: Any) -> Uint8Array:
    return np.asarray(a, dtype=np.uint8)


def _open(path: Path, demux_only: bool = False) -> av.container.InputContainer:
    if not path.is_file():
        raise VideoError(f"{path}: video file not found")
    try:
        # Opening probes the streams by decoding their first frames (30-130 ms at 1080p, most
        # of the cost of indexing). Indexing needs only the sizes, time base and packets, which
        # the headers and the parser give, so the probe decoders skip every frame.
        options = _DEMUX_ONLY_OPTIONS if demux_only else {}
        return av.open(str(path), mode="r", options=options)
    except av.error.FFmpegError as err:
        raise VideoError(f"{path}: cannot be opened as a video: {err}") from err


def _video_stream(path: Path, container: av.container.InputContainer) -> av.VideoStream:
    if not container.streams.video:
        raise VideoError(f"{path}: holds no video stream (found {len(container.streams)} other streams)")
    return container.streams.video[0]


def _pts_to_ns(pts: Int64Array, time_base: Fraction) -> Int64Array:
    """Exact rational PTS -> ns conversion, rounded to the nearest ns.

    Done with Python integers because ``pts * numerator * 1e9`` overflows int64 for long
    recordings in fine time bases (1/1200000 s: about 2 hours).
    """
    num, den = time_base.numerator, time_base.denominator
    return np.array([(int(p) * num * _NS * 2 + den) // (2 * den) for p in pts], dtype=np.int64)


def pts_from_t_ns(t_ns: Iterable[int] | NDArray[np.int64], time_base: Fraction) -> Int64Array:
    """PTS (int64, ``time_base`` units) nearest to the times ``t_ns`` (int64 ns), as written by
    :func:`write_video`."""
    num, den = time_base.numerator, time_base.denominator
    t = np.asarray(t_ns, dtype=np.int64)
    return np.array([(int(x) * den * 2 + num * _NS) // (2 * num * _NS) for x in t], dtype=np.int64)


def _drops(t_ns: Int64Array) -> tuple[Int64Array, float, list[str]]:
    """Dropped-frame counts per frame, the median period (ns) and warnings."""
    n = len(t_ns)
    dropped = np.zeros(n, dtype=np.int64)
    if n < 2:
        return dropped, math.nan, []
    dt = np.diff(t_ns).astype(np.float64)
    period = float(np.median(dt))
    gaps = dt > DROP_GAP_FACTOR * period
    # A gap of k periods holds k-1 missing frames; at least 1 once it passes the threshold.
    dropped[1:][gaps] = np.maximum(np.rint(dt[gaps] / period).astype(np.int64) - 1, 1)
    notes = []
    if gaps.any():
        first = [int(i) + 1 for i in np.flatnonzero(gaps)[:5]]
        notes.append(
            f"{int(dropped.sum())} dropped frame(s) in {int(gaps.sum())} gap(s) longer than "
            f"{DROP_GAP_FACTOR} median periods ({period / 1e6:.3f} ms); first before frame(s) {first}"
        )
    steady = dt[~gaps]
    if steady.size and (steady.max() - steady.min()) > 0.25 * period:
        notes.append(
            f"variable frame rate: periods between {steady.min() / 1e6:.3f} and {steady.max() / 1e6:.3f} ms "
            f"(median {period / 1e6:.3f} ms)"
        )
    return dropped, period, notes


def _check_increasing(where: str, t_ns: Int64Array) -> None:
    bad = np.flatnonzero(np.diff(t_ns) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise VideoError(
            f"{where}: frame times must increase strictly; frame {i} has {int(t_ns[i])} ns after "
            f"{int(t_ns[i - 1])} ns ({bad.size} such frame(s))"
        )


# ----------------------------------------------------------------------------- timestamps file


def _parse_ms(text: str) -> int | None:
    """Decimal milliseconds -> integer ns, exactly (floats lose ns at epoch-sized times)."""
    m = re.fullmatch(r"([+-]?)(\d+)(?:\.(\d*))?", text)
    if m is None:
        return None
    sign, whole, frac = m.group(1), m.group(2), m.group(3) or ""
    frac9 = (frac + "0" * 7)[:7]  # 6 decimals of ms are ns; the 7th rounds
    ns = int(whole) * 1_000_000 + int(frac9[:6]) + (1 if int(frac9[6]) >= 5 else 0)
    return -ns if sign == "-" else ns


def read_timestamps_file(path: Path | str) -> Int64Array:
    """Read a picamera2 / mkvmerge "timecode format v2" file.

    The first line is ``# timecode format v2`` (``timestamp`` is accepted too), then one
    presentation time in milliseconds per line (decimals allowed); blank lines and further
    ``#`` lines are ignored. Returns int64 ns, shape (N,), strictly increasing.
    """
    path = Path(path)
    if not path.is_file():
        raise VideoError(f"{path}: timestamps file not found")
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    if not lines or not _HEADER_RE.match(lines[0].strip()):
        found = lines[0].strip()[:60] if lines else "an empty file"
        raise VideoError(f"{path}, line 1: expected the header '{TIMECODE_HEADER}', found '{found}'")
    times: list[int] = []
    for lineno, raw in enumerate(lines[1:], start=2):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        ns = _parse_ms(s)
        if ns is None:
            raise VideoError(f"{path}, line {lineno}: expected a time in milliseconds, found '{s[:40]}'")
        if times and ns <= times[-1]:
            raise VideoError(
                f"{path}, line {lineno}: times must increase strictly; found {s} ms after "
                f"{times[-1] / 1e6} ms"
            )
        times.append(ns)
    if not times:
        raise VideoError(f"{path}: holds the header but no timestamps")
    return _readonly(np.array(times, dtype=np.int64))


def write_timestamps_file(path: Path | str, t_ns: Iterable[int] | NDArray[np.int64]) -> Path:
    """Write ``t_ns`` (int64 ns, shape (N,), strictly increasing) as a picamera2-style
    "timecode format v2" file, in milliseconds, exactly (up to 6 decimals), atomically."""
    path = Path(path)
    t = np.asarray(t_ns)
    if t.ndim != 1 or t.size == 0 or not np.issubdtype(t.dtype, np.integer):
        raise ArgumentError(f"t_ns: expected a non-empty 1-D integer array of ns, found {t.dtype} {t.shape}")
    t = t.astype(np.int64)
    if np.any(np.diff(t) <= 0):
        raise ArgumentError("t_ns: times must increase strictly")
    rows = [TIMECODE_HEADER]
    for x in t.tolist():
        sign = "-" if x < 0 else ""
        whole, frac = divmod(abs(x), 1_000_000)
        digits = f"{frac:06d}".rstrip("0")
        rows.append(f"{sign}{whole}.{digits.ljust(3, '0')}")  # picamera2 writes 3 decimals
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(rows) + "\n", encoding="utf-8")
    return path


# ----------------------------------------------------------------------------- index


def _demux_pts(
    path: Path, container: av.container.InputContainer, stream: av.VideoStream
) -> list[int | None]:
    """PTS of every packet that carries a picture, in demux (decode) order; None where absent."""
    pts_list: list[int | None] = []
    try:
        for packet in container.demux(stream):
            if packet.size == 0:  # the flush packet at the end of the demuxer
                continue
            pts_list.append(packet.pts)
    except av.error.FFmpegError as err:
        raise VideoError(f"{path}: demuxing failed after {len(pts_list)} packets: {err}") from err
    return pts_list


def count_frames(path: Path | str) -> int:
    """Number of frames of a video (raw streams too), by demuxing packets; no timestamps needed."""
    path = Path(path)
    container = _open(path, demux_only=True)
    try:
        return len(_demux_pts(path, container, _video_stream(path, container)))
    finally:
        container.close()


def index_video(path: Path | str, timestamps: Path | str | None = None) -> VideoIndex:
    """Index a video by demuxing its packets: frame count, PTS and camera-clock times.

    Args:
        path: MP4 / MKV / MOV file, or a raw H.264 / H.265 elementary stream.
        timestamps: optional "timecode format v2" file (picamera2 / mkvmerge), one time per
            frame in presentation order; required for raw streams, which carry no times.
            When given it overrides the container's times.

    Raises:
        VideoError: unreadable file, no video stream, a raw stream without timestamps, a
            timestamps file whose count differs from the stream's, or non-increasing times.
    """
    path = Path(path)
    container = _open(path, demux_only=True)
    try:
        stream = _video_stream(path, container)
        fmt = container.format.name
        raw = fmt.split(",")[0] in _RAW_FORMATS
        codec = stream.codec_context.name
        width, height = int(stream.codec_context.width), int(stream.codec_context.height)
        pts_list = _demux_pts(path, container, stream)
        nominal: float | None = None
        # r_frame_rate (base_rate) is the rate the timestamps are laid out on; average_rate is
        # frames / duration and so falls below it whenever frames were dropped.
        rate = stream.base_rate or stream.guessed_rate or stream.average_rate
        if not raw and rate:
            nominal = float(rate)
        stream_tb = stream.time_base
    finally:
        container.close()

    n = len(pts_list)
    if n == 0:
        raise VideoError(f"{path}: the video stream holds no frames")
    time_base: Fraction | None
    if raw:
        pts = np.arange(n, dtype=np.int64)
        time_base = None
    else:
        missing = sum(p is None for p in pts_list)
        if missing:
            raise VideoError(f"{path}: {missing} of {n} packets have no presentation timestamp")
        pts = np.sort(np.array(pts_list, dtype=np.int64))
        time_base = Fraction(stream_tb) if stream_tb is not None else None
        if time_base is None:
            raise VideoError(f"{path}: the video stream declares no time base")
        if np.any(np.diff(pts) == 0):
            raise VideoError(
                f"{path}: {int(np.sum(np.diff(pts) == 0))} packets share a presentation timestamp"
            )

    warnings: list[str] = []
    if timestamps is not None:
        t_file = read_timestamps_file(timestamps)
        if len(t_file) != n:
            raise VideoError(
                f"{timestamps}: holds {len(t_file)} timestamps but the video {path.name} has {n} frames "
                "(counted by demuxing); expected one timestamp per frame"
            )
        t_ns = np.asarray(t_file, dtype=np.int64)
        source = "file"
    elif raw:
        raise VideoError(
            f"{path}: raw {codec.upper()} stream ({n} frames) carries no timestamps; provide a picamera2 / "
            "mkvmerge 'timecode format v2' file (index_video(..., timestamps=...); trial.yaml "
            "cameras[].timestamps) or remux into MP4/MKV with real times"
        )
    else:
        assert time_base is not None
        t_ns = _pts_to_ns(pts, time_base)
        source = "container"
        _check_increasing(str(path), t_ns)
    dropped, period, notes = _drops(t_ns)
    warnings.extend(notes)
    return VideoIndex(
        path=path,
        codec=codec,
        width=width,
        height=height,
        n_frames=n,
        pts=_readonly(pts),
        time_base=time_base,
        t_camera_ns=_readonly(t_ns),
        timestamps_source=source,
        nominal_fps=nominal,
        dropped_before=_readonly(dropped),
        frame_period_ns=period,
        warnings=tuple(warnings),
    )


# ----------------------------------------------------------------------------- decode


def _target_size(scale: Scale, width: int, height: int) -> tuple[int, int] | None:
    """(width, height) to resize to, or None to keep the decoded size."""
    if scale is None:
        return None
    if isinstance(scale, tuple):
        if len(scale) != 2 or not all(isinstance(v, int | np.integer) and v > 0 for v in scale):
            raise ArgumentError(f"scale: expected (width, height) positive integers, found {scale!r}")
        size = (int(scale[0]), int(scale[1]))
    else:
        if not (isinstance(scale, float | int) and math.isfinite(scale) and scale > 0):
            raise ArgumentError(f"scale: expected a positive factor, found {scale!r}")
        size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return None if size == (width, height) else size


def _check_range(start: int, stop: int | None) -> None:
    if not isinstance(start, int) or start < 0:
        raise ArgumentError(f"start: expected an integer >= 0, found {start!r}")
    if stop is not None and (not isinstance(stop, int) or stop < start):
        raise ArgumentError(f"stop: expected None or an integer >= start ({start}), found {stop!r}")


#: Pixel formats whose first plane is 8-bit luma, one byte a pixel (``_GrayLUT``'s fast path).
_LUMA_FORMATS = frozenset(
    {"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "nv12", "nv21", "gray"}
)


class _GrayLUT:
    """Gray images of a stream's frames, as PyAV's ``to_ndarray(format="gray")`` gives them, faster.

    libswscale's YUV-to-gray conversion maps each luma value on its own (limited-range luma, 16-235,
    is stretched to 0-255), but costs 1.8 ms a 960x540 frame through PyAV's reformat; a lookup table
    over the Y plane, applied by OpenCV, takes 0.16 ms. No library call reads the Y plane through a
    table, hence this class. The table is libswscale's own answer for the 256 luma values, in a
    probe frame of the stream's pixel format and colour range; it is checked against the reformat
    on the stream's first frame, and any mismatch (or another pixel format) keeps the reformat for
    the whole stream.
    """

    def __init__(self) -> None:
        self.key: tuple[str, int] | None = None
        self.lut: Uint8Array | None = None

    def __call__(self, frame: av.VideoFrame) -> Uint8Array:
        color_range = getattr(frame, "color_range", None)  # not in every PyAV release softpipe takes
        key = (frame.format.name, -1 if color_range is None else int(color_range))
        if key != self.key:
            self.key, self.lut = key, None
            reference = _u8(frame.to_ndarray(format="gray"))
            if key[0] in _LUMA_FORMATS and color_range is not None:
                lut = _swscale_gray_table(key[0], key[1])
                if np.array_equal(self._apply(frame, lut), reference):
                    self.lut = lut
            return reference
        if self.lut is None:
            return _u8(frame.to_ndarray(format="gray"))
        return self._apply(frame, self.lut)

    @staticmethod
    def _apply(frame: av.VideoFrame, lut: Uint8Array) -> Uint8Array:
        plane = frame.planes[0]
        rows = np.frombuffer(memoryview(plane), np.uint8, count=frame.height * plane.line_size)
        luma = rows.reshape(frame.height, plane.line_size)[:, : frame.width]
        return _u8(cv2.LUT(luma, lut))


def _swscale_gray_table(pix_fmt: str, color_range: int) -> Uint8Array:
    """(256,) libswscale's gray value for each luma value of ``pix_fmt`` frames in ``color_range``."""
    probe = av.VideoFrame(256, 2, pix_fmt)
    probe.color_range = color_range
    luma = probe.planes[0]
    values = np.zeros((2, luma.line_size), np.uint8)
    values[:, :256] = np.arange(256, dtype=np.uint8)
    luma.update(values.tobytes())
    for chroma in probe.planes[1:]:  # neutral chroma (not read for gray)
        chroma.update(np.full(chroma.buffer_size, 128, np.uint8).tobytes())
    return _u8(np.ascontiguousarray(probe.to_ndarray(format="gray")[0, :256]))


def _to_array(frame: av.VideoFrame, to_gray: _GrayLUT | None, size: tuple[int, int] | None) -> Uint8Array:
    # Gray through ``to_gray``; BGR (None) by PyAV's reformat (libswscale).
    img = to_gray(frame) if to_gray is not None else _u8(frame.to_ndarray(format="bgr24"))
    return img if size is None else _u8(cv2.resize(img, size, interpolation=cv2.INTER_AREA))


def iter_frames(
    path: Path | str,
    gray: bool = True,
    scale: Scale = None,
    start: int = 0,
    stop: int | None = None,
    threads: str | int = "AUTO",
) -> Iterator[tuple[int, Uint8Array]]:
    """Decode frames ``start <= i < stop`` in presentation order.

    Args:
        path: any video :func:`index_video` reads (raw streams need no timestamps here).
        gray: yield (H, W) gray images; else (H, W, 3) BGR.
        scale: None (decoded size), a factor (0.5 halves both sides) or (width, height);
            resizing uses ``cv2.INTER_AREA``.
        start, stop: frame index range; earlier frames are decoded (H.264 needs them) but not
            converted.
        threads: PyAV thread type ``"AUTO"`` (frame + slice), ``"FRAME"``, ``"SLICE"`` or
            ``"NONE"``, or an int: that many frame threads.

    Yields:
        ``(frame_index, image)`` with image ``uint8``. Frame indices match :func:`index_video`.
    """
    path = Path(path)
    _check_range(start, stop)
    if isinstance(threads, str):
        if threads.upper() not in _THREAD_TYPES:
            raise ArgumentError(
                f"threads: expected one of {sorted(_THREAD_TYPES)} or an int, found {threads!r}"
            )
    elif not isinstance(threads, int) or threads < 1:
        raise ArgumentError(f"threads: expected a thread type or an int >= 1, found {threads!r}")
    container = _open(path)
    try:
        stream = _video_stream(path, container)
        size = _target_size(scale, int(stream.codec_context.width), int(stream.codec_context.height))
    except BaseException:
        container.close()
        raise
    return _decode(path, container, stream, gray, size, start, stop, threads)


def _decode(
    path: Path,
    container: av.container.InputContainer,
    stream: av.VideoStream,
    gray: bool,
    size: tuple[int, int] | None,
    start: int,
    stop: int | None,
    threads: str | int,
) -> Iterator[tuple[int, Uint8Array]]:
    try:
        if isinstance(threads, int):
            stream.thread_type = "FRAME"
            stream.thread_count = threads
        else:
            stream.thread_type = threads.upper()
        i = 0
        to_gray = _GrayLUT() if gray else None
        try:
            for frame in container.decode(stream):
                if stop is not None and i >= stop:
                    break
                if i >= start:
                    yield i, _to_array(frame, to_gray, size)
                i += 1
        except av.error.FFmpegError as err:
            raise VideoError(f"{path}: decoding failed at frame {i}: {err}") from err
    finally:
        container.close()


# ----------------------------------------------------------------------------- write


def write_video(
    path: Path | str,
    frames: Iterable[Uint8Array],
    t_ns: Iterable[int] | NDArray[np.int64],
    fps_nominal: float = 30.0,
    crf: int = 18,
    preset: str = "veryfast",
    gop: int | None = None,
    time_base: Fraction = Fraction(1, 1_000_000),
    threads: int = 1,
) -> Path:
    """Write H.264 (libx264, yuv420p) with each frame's PTS taken from ``t_ns``, atomically.

    Args:
        path: ``.mp4`` (or ``.mov`` / ``.mkv``) file to write.
        frames: N images, all the same shape: (H, W) gray or (H, W, 3) BGR, ``uint8``; H and W even.
        t_ns: int64 (N,) frame times, ns, strictly increasing; PTS = nearest multiple of
            ``time_base`` (see :func:`pts_from_t_ns`). Leave a time out to record a dropped frame.
        fps_nominal: the nominal rate declared to the encoder and container (rate control only).
        crf, preset: libx264 quality and speed.
        gop: keyframe interval in frames; default one keyframe per nominal second.
        time_base: 1/90000 or 1/1000000 s (default: µs, as picamera2 timestamps).
        threads: libx264 frame threads. x264 is deterministic for a fixed thread count, but
            the bytes differ between counts; keep the default 1 where files must match
            across machines with different core counts.

    The same input (and thread count) gives the same bytes: the thread count is pinned and the
    muxer and encoder run in bit-exact mode (no library version strings or creation times).
    """
    path = Path(path)
    fmt = _CONTAINER_BY_SUFFIX.get(path.suffix.lower())
    if fmt is None:
        raise ArgumentError(f"path: expected a {sorted(_CONTAINER_BY_SUFFIX)} file, found '{path.name}'")
    if time_base not in _WRITE_TIME_BASES:
        raise ArgumentError(f"time_base: expected 1/90000 or 1/1000000, found {time_base}")
    if not (math.isfinite(fps_nominal) and fps_nominal > 0):
        raise ArgumentError(f"fps_nominal: expected a positive rate, found {fps_nominal}")
    if not isinstance(threads, int) or threads < 1:
        raise ArgumentError(f"threads: expected an integer >= 1, found {threads!r}")
    if preset not in _X264_PRESETS:
        raise ArgumentError(f"preset: expected one of {', '.join(_X264_PRESETS)}, found {preset!r}")
    if not 0 <= crf <= 51:
        raise ArgumentError(f"crf: expected 0..51, found {crf}")
    t = np.asarray(t_ns)
    if t.ndim != 1 or t.size == 0 or not np.issubdtype(t.dtype, np.integer):
        raise ArgumentError(f"t_ns: expected a non-empty 1-D integer array of ns, found {t.dtype} {t.shape}")
    pts = pts_from_t_ns(t, time_base)
    bad = np.flatnonzero(np.diff(pts) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ArgumentError(
            f"t_ns: frame {i} ({int(t[i])} ns) does not come after frame {i - 1} ({int(t[i - 1])} ns) "
            f"in time base {time_base}; expected strictly increasing times"
        )
    rate = Fraction(fps_nominal).limit_denominator(1001)
    keyint = gop if gop is not None else max(1, round(fps_nominal))
    if keyint < 1:
        raise ArgumentError(f"gop: expected a keyframe interval >= 1, found {gop}")

    with atomic_path(path, suffix=path.suffix) as tmp:
        container = av.open(str(tmp), mode="w", format=fmt, options={"fflags": "+bitexact"})
        try:
            n = _encode_all(container, frames, pts, rate, time_base, crf, preset, keyint, threads)
        finally:
            container.close()
        if n != len(pts):
            raise ArgumentError(
                f"frames: got {n} frames for {len(pts)} times in t_ns; expected one frame per time"
            )
    return path


def _encode_all(
    container: av.container.OutputContainer,
    frames: Iterable[Uint8Array],
    pts: Int64Array,
    rate: Fraction,
    time_base: Fraction,
    crf: int,
    preset: str,
    keyint: int,
    threads: int,
) -> int:
    """Encode and mux; returns how many frames were consumed (stops one past len(pts))."""
    stream: av.VideoStream | None = None
    shape: tuple[int, ...] | None = None
    n = 0
    for img in frames:
        if n >= len(pts):
            return n + 1
        a = np.asarray(img)
        if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
            raise ArgumentError(
                f"frames[{n}]: expected uint8 (H, W) or (H, W, 3) BGR, found {a.dtype} {a.shape}"
            )
        if stream is None:
            h, w = a.shape[:2]
            if h % 2 or w % 2:
                raise ArgumentError(f"frames[0]: H.264 yuv420p needs even width and height, found {w}x{h}")
            shape = a.shape
            stream = container.add_stream("libx264", rate=rate)
            stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
            stream.time_base = time_base
            stream.codec_context.time_base = time_base
            stream.codec_context.framerate = rate
            # Pinned, never "auto": the bitstream depends on the thread count (not on timing).
            stream.thread_count = threads
            stream.options = {
                "crf": str(crf),
                "preset": preset,
                "g": str(keyint),
                "threads": str(threads),
                "flags": "+bitexact",
            }
        elif a.shape != shape:
            raise ArgumentError(f"frames[{n}]: shape {a.shape} differs from the first frame's {shape}")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(a), format="gray" if a.ndim == 2 else "bgr24")
        frame.pts = int(pts[n])
        frame.time_base = time_base
        try:
            for packet in stream.encode(frame):
                container.mux(packet)
        except av.error.FFmpegError as err:
            raise VideoError(f"encoding frame {n} failed: {err}") from err
        n += 1
    if stream is not None:
        for packet in stream.encode():
            container.mux(packet)
    return n


# ----------------------------------------------------------------------------- ROS bag images


@dataclass(frozen=True)
class _BagImage:
    kind: Literal["raw", "compressed"]
    msgtype: str


def _bag_reader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise RosbagError(f"{path}: bag not found")
    # Bags without stored message definitions (some ROS2 bags) need a default typestore.
    return AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))


def _image_connections(path: Path, reader: Any, topic: str) -> tuple[list[Any], _BagImage]:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        topics = sorted({c.topic for c in reader.connections})
        raise RosbagError(f"{path}: no topic '{topic}'; the bag has {topics}")
    msgtype = conns[0].msgtype
    if msgtype == "sensor_msgs/msg/Image":
        kind: Literal["raw", "compressed"] = "raw"
    elif msgtype == "sensor_msgs/msg/CompressedImage":
        kind = "compressed"
    else:
        raise RosbagError(
            f"{path}: topic '{topic}' is {msgtype}; expected sensor_msgs/msg/Image or CompressedImage"
        )
    return conns, _BagImage(kind, msgtype)


def _decode_image(path: Path, topic: str, i: int, msg: Any, kind: str, gray: bool) -> Uint8Array:
    if kind == "compressed":
        buf = np.frombuffer(bytes(msg.data), dtype=np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
        if img is None:
            raise VideoError(f"{path}: topic '{topic}' message {i}: cannot decode the '{msg.format}' image")
        return np.asarray(img, dtype=np.uint8)
    enc = str(msg.encoding).lower()
    channels = {"mono8": 1, "8uc1": 1, "rgb8": 3, "bgr8": 3, "8uc3": 3}.get(enc)
    if channels is None:
        raise VideoError(
            f"{path}: topic '{topic}' message {i}: image encoding '{msg.encoding}' is not supported; "
            "expected mono8, rgb8 or bgr8"
        )
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < w * channels or data.size < h * step:
        raise VideoError(
            f"{path}: topic '{topic}' message {i}: {data.size} bytes with step {step} do not hold a "
            f"{w}x{h} {enc} image"
        )
    rows = data[: h * step].reshape(h, step)[:, : w * channels]  # drop row padding
    img = rows.reshape(h, w, channels) if channels == 3 else rows.reshape(h, w)
    if channels == 1:
        return _u8(np.ascontiguousarray(img) if gray else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    if gray:
        return _u8(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY if enc == "rgb8" else cv2.COLOR_BGR2GRAY))
    return _u8(cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if enc == "rgb8" else np.ascontiguousarray(img))


def index_bag_images(path: Path | str, topic: str) -> VideoIndex:
    """Index the images on ``topic`` of a ROS1 / ROS2 bag as a video (record order).

    Times are the header stamps; where they are zero or not strictly increasing (publishers
    that never set them) the bag record times are used instead, with a warning. The first
    image is decoded to learn the frame size. ``pts`` is a synthetic ``0..N-1``.
    """
    path = Path(path)
    stamps: list[int] = []
    record: list[int] = []
    first: Uint8Array | None = None
    try:
        with _bag_reader(path) as reader:
            conns, info = _image_connections(path, reader, topic)
            for i, (conn, t_rec, raw) in enumerate(reader.messages(connections=conns)):
                msg = reader.deserialize(raw, conn.msgtype)
                stamps.append(int(msg.header.stamp.sec) * _NS + int(msg.header.stamp.nanosec))
                record.append(int(t_rec))
                if first is None:
                    first = _decode_image(path, topic, i, msg, info.kind, gray=True)
    except (VideoError, RosbagError):
        raise
    except Exception as err:  # rosbags raises its own reader errors; name the bag and topic
        raise RosbagError(f"{path}: cannot read topic '{topic}': {err}") from err
    if first is None:
        raise RosbagError(f"{path}: topic '{topic}' holds no messages")
    n = len(stamps)
    warnings: list[str] = []
    header = np.array(stamps, dtype=np.int64)
    if np.all(header > 0) and np.all(np.diff(header) > 0):
        t_ns, source = header, "bag_header"
    else:
        t_ns, source = np.array(record, dtype=np.int64), "bag_record"
        warnings.append(
            f"topic '{topic}': header stamps are zero or not increasing; using bag record times instead"
        )
        if np.any(np.diff(t_ns) <= 0):
            raise VideoError(f"{path}: topic '{topic}': record times do not increase strictly either")
    dropped, period, notes = _drops(t_ns)
    warnings.extend(notes)
    return VideoIndex(
        path=path,
        codec=f"ros:{info.msgtype.rsplit('/', 1)[-1]}",
        width=int(first.shape[1]),
        height=int(first.shape[0]),
        n_frames=n,
        pts=_readonly(np.arange(n)),
        time_base=None,
        t_camera_ns=_readonly(t_ns),
        timestamps_source=source,
        nominal_fps=None,
        dropped_before=_readonly(dropped),
        frame_period_ns=period,
        warnings=tuple(warnings),
    )


def iter_bag_frames(
    path: Path | str,
    topic: str,
    gray: bool = True,
    scale: Scale = None,
    start: int = 0,
    stop: int | None = None,
) -> Iterator[tuple[int, Uint8Array]]:
    """Decode the images on ``topic`` of a bag, like :func:`iter_frames` (record order).

    Raw ``sensor_msgs/Image`` (mono8 / rgb8 / bgr8) are reshaped (row padding dropped);
    ``CompressedImage`` (jpeg / png) go through ``cv2.imdecode``.
    """
    path = Path(path)
    _check_range(start, stop)
    if scale is not None:
        _target_size(scale, 2, 2)  # validate now, before the generator starts
    return _bag_frames(path, topic, gray, scale, start, stop)


def _bag_frames(
    path: Path, topic: str, gray: bool, scale: Scale, start: int, stop: int | None
) -> Iterator[tuple[int, Uint8Array]]:
    with _bag_reader(path) as reader:
        conns, info = _image_connections(path, reader, topic)
        for i, (conn, _t, raw) in enumerate(reader.messages(connections=conns)):
            if stop is not None and i >= stop:
                break
            if i < start:
                continue
            img = _decode_image(path, topic, i, reader.deserialize(raw, conn.msgtype), info.kind, gray)
            size = _target_size(scale, int(img.shape[1]), int(img.shape[0]))
            yield i, img if size is None else _u8(cv2.resize(img, size, interpolation=cv2.INTER_AREA))
