"""Video index, decode and write (softpipe.sources.video) on written videos and a real Pi stream."""

from __future__ import annotations

import shutil
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from softpipe.errors import ArgumentError, RosbagError, VideoError
from softpipe.sources.video import (
    count_frames,
    index_bag_images,
    index_video,
    iter_bag_frames,
    iter_frames,
    pts_from_t_ns,
    read_timestamps_file,
    write_timestamps_file,
    write_video,
)

RASPIVID = "video/thinkier_raspivid-stream__test_raspivid_1080p.h264"
IMAGE_BAG = "rosbag/ros_numpy__test_image_msgtypes.bag"
PERIOD_NS = 33_333_000  # 30 fps on a microsecond clock, as picamera2 reports


def ramp_frames(n: int, w: int = 64, h: int = 48, color: bool = False) -> list[np.ndarray]:
    """Flat frames whose gray level encodes the frame number (8 levels apart)."""
    out = []
    for i in range(n):
        level = (16 + 8 * i) % 240
        out.append(np.full((h, w, 3) if color else (h, w), level, np.uint8))
    return out


def times(n: int, t0: int = 1_500_000_000, period: int = PERIOD_NS) -> np.ndarray:
    return (t0 + np.arange(n, dtype=np.int64) * period).astype(np.int64)


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    path = tmp_path_factory.mktemp("video") / "ramp.mp4"
    t = times(24)
    write_video(path, ramp_frames(24), t, fps_nominal=30.0)
    return path, t


# ----------------------------------------------------------------------------- real Pi stream


def test_raw_h264_without_timestamps_names_what_to_provide(shared_data: Path) -> None:
    with pytest.raises(VideoError, match=r"raw H264 stream \(116 frames\).*timecode format v2"):
        index_video(shared_data / RASPIVID)


def test_raw_h264_with_timestamps_file(shared_data: Path, tmp_path: Path) -> None:
    t = times(116, t0=0)
    ts = write_timestamps_file(tmp_path / "tip_pts.txt", t)
    ix = index_video(shared_data / RASPIVID, timestamps=ts)
    assert (ix.n_frames, ix.width, ix.height, ix.codec) == (116, 1920, 1080, "h264")
    assert ix.timestamps_source == "file" and ix.time_base is None and ix.nominal_fps is None
    np.testing.assert_array_equal(ix.pts, np.arange(116))
    np.testing.assert_array_equal(ix.t_camera_ns, t)
    assert ix.frame_period_ns == PERIOD_NS and ix.n_dropped == 0 and ix.warnings == ()


def test_raw_h264_frame_count_agrees_with_decoding(shared_data: Path) -> None:
    # Known answer computed another way: decode every frame (OpenCV's container guess is wrong here).
    decoded = [(i, img.shape) for i, img in iter_frames(shared_data / RASPIVID, scale=0.25)]
    assert count_frames(shared_data / RASPIVID) == len(decoded) == 116
    assert [i for i, _ in decoded] == list(range(116))
    assert decoded[0][1] == (270, 480)


def test_timestamps_file_with_wrong_count_is_refused(shared_data: Path, tmp_path: Path) -> None:
    ts = write_timestamps_file(tmp_path / "pts.txt", times(115))
    with pytest.raises(VideoError, match=r"holds 115 timestamps but the video .* has 116 frames"):
        index_video(shared_data / RASPIVID, timestamps=ts)


# ----------------------------------------------------------------------------- write + index roundtrip


def test_written_mp4_roundtrips_frame_count_and_pts(written: tuple[Path, np.ndarray]) -> None:
    path, t = written
    ix = index_video(path)
    assert ix.n_frames == 24 and (ix.width, ix.height) == (64, 48) and ix.codec == "h264"
    assert ix.time_base == Fraction(1, 1_000_000) and ix.timestamps_source == "container"
    np.testing.assert_array_equal(ix.pts, t // 1000)
    np.testing.assert_array_equal(ix.t_camera_ns, t)  # microsecond-aligned times survive exactly
    assert ix.nominal_fps == pytest.approx(30.0, rel=1e-3)  # FFmpeg infers it from 33.333 ms steps
    assert ix.frame_period_ns == PERIOD_NS and ix.n_dropped == 0


def test_index_sorts_reordered_b_frames(written: tuple[Path, np.ndarray]) -> None:
    path, _ = written
    with av.open(str(path)) as c:
        demux_order = [int(p.pts) for p in c.demux(video=0) if p.size and p.pts is not None]
    assert demux_order != sorted(demux_order)  # libx264 wrote B-frames: decode order != display order
    np.testing.assert_array_equal(index_video(path).pts, sorted(demux_order))


def test_90khz_time_base_pts_exact_and_times_within_half_tick(tmp_path: Path) -> None:
    t = times(10)
    tb = Fraction(1, 90_000)
    path = write_video(tmp_path / "v.mp4", ramp_frames(10), t, time_base=tb)
    ix = index_video(path)
    assert ix.time_base == tb
    np.testing.assert_array_equal(ix.pts, pts_from_t_ns(t, tb))
    assert np.abs(ix.t_camera_ns - t).max() <= 1e9 / 90_000 / 2


@pytest.mark.parametrize("threads", [1, 2])
def test_write_video_is_deterministic(tmp_path: Path, threads: int) -> None:
    t = times(12)
    frames = [np.roll(f, 3 * i, axis=1) for i, f in enumerate(ramp_frames(12, w=128, h=96, color=True))]
    frames = [f + np.arange(128, dtype=np.uint8)[None, :, None] for f in frames]  # some texture
    a = write_video(tmp_path / "a.mp4", frames, t, threads=threads)
    b = write_video(tmp_path / "b.mp4", frames, t, threads=threads)
    assert a.read_bytes() == b.read_bytes()


def test_dropped_frames_are_reported(tmp_path: Path) -> None:
    t = np.delete(times(30), [10, 20, 21, 22])  # one frame missing before index 10, three before 17
    ix = index_video(write_video(tmp_path / "d.mp4", ramp_frames(26), t))
    assert ix.n_frames == 26 and ix.n_dropped == 4
    expected = np.zeros(26, np.int64)
    expected[10], expected[19] = 1, 3
    np.testing.assert_array_equal(ix.dropped_before, expected)
    assert any("4 dropped frame(s) in 2 gap(s)" in w for w in ix.warnings)


def test_variable_frame_rate_is_accepted(tmp_path: Path) -> None:
    jitter = np.array([0, 9000, -7000, 12000, -3000, 0, 8000, -11000, 4000, 0] * 2, np.int64) * 1000
    t = times(20) + jitter
    ix = index_video(write_video(tmp_path / "vfr.mp4", ramp_frames(20), t))
    np.testing.assert_array_equal(ix.t_camera_ns, t)
    assert ix.n_dropped == 0 and any("variable frame rate" in w for w in ix.warnings)


def test_timestamps_file_overrides_container(written: tuple[Path, np.ndarray], tmp_path: Path) -> None:
    path, t = written
    other = times(24, t0=7, period=40_000_000)
    ix = index_video(path, timestamps=write_timestamps_file(tmp_path / "pts.txt", other))
    assert ix.timestamps_source == "file"
    np.testing.assert_array_equal(ix.t_camera_ns, other)
    np.testing.assert_array_equal(ix.pts, t // 1000)  # PTS stay those of the container


def test_mkv_roundtrips_at_millisecond_resolution(tmp_path: Path) -> None:
    t = times(10)
    ix = index_video(write_video(tmp_path / "v.mkv", ramp_frames(10), t))
    assert ix.time_base == Fraction(1, 1000) and ix.n_frames == 10
    assert np.abs(ix.t_camera_ns - t).max() <= 500_000


# ----------------------------------------------------------------------------- decode


def test_iter_frames_gray_content_and_index(written: tuple[Path, np.ndarray]) -> None:
    path, _ = written
    frames = list(iter_frames(path))
    assert [i for i, _ in frames] == list(range(24))
    for (_, img), src in zip(frames, ramp_frames(24), strict=True):
        assert img.dtype == np.uint8 and img.shape == (48, 64)
        assert abs(float(img.mean()) - float(src.mean())) < 2.0  # lossy, but levels are 8 apart


def _noise_video(path: Path, pix_fmt: str, n: int = 6) -> Path:
    """H.264 frames of noise over the whole 0-255 range, encoded in ``pix_fmt``."""
    rng = np.random.default_rng(5)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = 96, 64, pix_fmt
        for _ in range(n):
            rgb = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)
            out.mux(stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format=pix_fmt)))
        out.mux(stream.encode(None))
    return path


def _reformatted_gray(path: Path) -> list[np.ndarray]:
    """Gray frames by PyAV's reformat (libswscale), frame by frame."""
    with av.open(str(path)) as container:
        return [f.to_ndarray(format="gray") for f in container.decode(video=0)]


@pytest.mark.parametrize("pix_fmt", ["yuv420p", "yuvj420p", "yuv444p"])
def test_gray_frames_equal_libswscale_gray(tmp_path: Path, pix_fmt: str) -> None:
    path = _noise_video(tmp_path / f"{pix_fmt}.mp4", pix_fmt)
    got = [img for _, img in iter_frames(path)]
    want = _reformatted_gray(path)
    assert len(got) == len(want) == 6
    assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))
    with av.open(str(path)) as container:
        frame = next(container.decode(video=0))
        plane = frame.planes[0]
        rows = np.frombuffer(plane, np.uint8, count=frame.height * plane.line_size)
        luma = rows.reshape(frame.height, plane.line_size)[:, : frame.width]
    # Limited-range luma (16-235) is stretched to 0-255; full range (yuvj) is the Y plane itself.
    assert np.array_equal(luma, want[0]) == (pix_fmt == "yuvj420p")


def test_gray_frames_of_the_pi_stream_equal_libswscale_gray(shared_data: Path) -> None:
    path = shared_data / RASPIVID
    got = [img for _, img in iter_frames(path, stop=12)]
    want = _reformatted_gray(path)[:12]
    assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))


def test_gray_table_that_disagrees_with_libswscale_is_not_used(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from softpipe.sources import video

    path = _noise_video(tmp_path / "limited.mp4", "yuv420p")
    monkeypatch.setattr(video, "_swscale_gray_table", lambda fmt, rng: np.arange(256, dtype=np.uint8))
    got = [img for _, img in iter_frames(path)]
    assert all(np.array_equal(a, b) for a, b in zip(got, _reformatted_gray(path), strict=True))


def test_iter_frames_bgr_scale_and_range(written: tuple[Path, np.ndarray]) -> None:
    path, _ = written
    got = list(iter_frames(path, gray=False, scale=(32, 24), start=5, stop=9, threads=2))
    assert [i for i, _ in got] == [5, 6, 7, 8]
    assert all(img.shape == (24, 32, 3) for _, img in got)
    src = cv2.resize(ramp_frames(24, color=True)[5], (32, 24), interpolation=cv2.INTER_AREA)
    assert np.abs(got[0][1].astype(int) - src).max() <= 3
    assert next(iter_frames(path, scale=0.5))[1].shape == (24, 32)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"scale": -1.0}, "scale: expected a positive factor"),
        ({"scale": (0, 10)}, r"scale: expected \(width, height\)"),
        ({"start": -1}, "start: expected an integer >= 0"),
        ({"start": 5, "stop": 2}, r"stop: expected None or an integer >= start \(5\)"),
        ({"threads": "MANY"}, "threads: expected one of"),
        ({"threads": 0}, "threads: expected a thread type or an int >= 1"),
    ],
)
def test_iter_frames_bad_arguments(written: tuple[Path, np.ndarray], kwargs: dict, match: str) -> None:
    with pytest.raises(ArgumentError, match=match):
        iter_frames(written[0], **kwargs)


def test_missing_and_non_video_files(tmp_path: Path) -> None:
    with pytest.raises(VideoError, match="video file not found"):
        index_video(tmp_path / "nope.mp4")
    with pytest.raises(VideoError, match="video file not found"):
        iter_frames(tmp_path / "nope.mp4")
    text = tmp_path / "notes.mp4"
    text.write_text("not a video\n")
    with pytest.raises(VideoError, match="cannot be opened as a video"):
        index_video(text)


def test_file_without_video_stream(tmp_path: Path) -> None:
    path = tmp_path / "audio.mkv"
    with av.open(str(path), "w") as c:
        stream = c.add_stream("pcm_s16le", rate=8000)
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 800), np.int16), format="s16", layout="mono")
        frame.sample_rate, frame.pts = 8000, 0
        for packet in [*stream.encode(frame), *stream.encode()]:
            c.mux(packet)
    with pytest.raises(VideoError, match=r"audio.mkv: holds no video stream \(found 1 other streams\)"):
        index_video(path)


# ----------------------------------------------------------------------------- timestamps file


def test_timestamps_file_roundtrip_is_exact(tmp_path: Path) -> None:
    t = np.array([0, 33_333_333, 66_666_667, 1_765_000_000_123_456_789, 1_765_000_000_156_790_000], np.int64)
    path = write_timestamps_file(tmp_path / "pts.txt", t)
    lines = path.read_text().splitlines()
    assert lines[0] == "# timecode format v2" and lines[1] == "0.000" and lines[2] == "33.333333"
    np.testing.assert_array_equal(read_timestamps_file(path), t)


def test_reads_picamera2_style_file(tmp_path: Path) -> None:
    path = tmp_path / "pts.txt"
    path.write_text("# timecode format v2\n0.000\n33.271\n66.604\n\n")
    np.testing.assert_array_equal(read_timestamps_file(path), [0, 33_271_000, 66_604_000])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("0.000\n33.3\n", r"line 1: expected the header '# timecode format v2', found '0.000'"),
        ("", "line 1: expected the header .* found 'an empty file'"),
        ("# timecode format v2\n0.0\n0.0\n", "line 3: times must increase strictly"),
        ("# timecode format v2\n0.0\n3e4\n", r"line 3: expected a time in milliseconds, found '3e4'"),
        ("# timecode format v2\n", "holds the header but no timestamps"),
    ],
)
def test_bad_timestamps_files(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "pts.txt"
    path.write_text(text)
    with pytest.raises(VideoError, match=match):
        read_timestamps_file(path)


def test_timestamps_file_missing(tmp_path: Path) -> None:
    with pytest.raises(VideoError, match="timestamps file not found"):
        read_timestamps_file(tmp_path / "none.txt")


def test_write_timestamps_file_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ArgumentError, match="t_ns: times must increase strictly"):
        write_timestamps_file(tmp_path / "p.txt", np.array([5, 5], np.int64))
    with pytest.raises(ArgumentError, match="t_ns: expected a non-empty 1-D integer array"):
        write_timestamps_file(tmp_path / "p.txt", np.array([0.5, 1.5]))


# ----------------------------------------------------------------------------- write errors


@pytest.mark.parametrize(
    ("frames", "t", "kwargs", "match"),
    [
        (ramp_frames(3, w=63), times(3), {}, "needs even width and height, found 63x48"),
        (ramp_frames(3), times(4), {}, "got 3 frames for 4 times"),
        (ramp_frames(5), times(4), {}, "got 5 frames for 4 times"),
        (ramp_frames(3), times(3)[::-1].copy(), {}, "frame 1 .* does not come after frame 0"),
        ([np.zeros((48, 64), np.float32)], times(1), {}, r"frames\[0\]: expected uint8"),
        ([np.zeros((48, 64), np.uint8), np.zeros((48, 66), np.uint8)], times(2), {}, r"frames\[1\]: shape"),
        (ramp_frames(2), times(2), {"time_base": Fraction(1, 1000)}, "time_base: expected 1/90000"),
        (ramp_frames(2), times(2), {"crf": 60}, "crf: expected 0..51"),
        (ramp_frames(2), times(2), {"threads": 0}, "threads: expected an integer >= 1"),
        (
            ramp_frames(2),
            times(2),
            {"preset": "quick"},
            "preset: expected one of ultrafast, .* found 'quick'",
        ),
        (ramp_frames(2), times(2), {"gop": 0}, "gop: expected a keyframe interval >= 1, found 0"),
        (ramp_frames(2), np.array([0.0, 1.0]), {}, "t_ns: expected a non-empty 1-D integer array"),
    ],
)
def test_write_video_bad_input_leaves_no_file(
    tmp_path: Path, frames: list, t: np.ndarray, kwargs: dict, match: str
) -> None:
    target = tmp_path / "bad.mp4"
    with pytest.raises(ArgumentError, match=match):
        write_video(target, frames, t, **kwargs)
    assert not target.exists() and list(tmp_path.iterdir()) == []


def test_write_video_refuses_unknown_suffix(tmp_path: Path) -> None:
    with pytest.raises(ArgumentError, match=r"path: expected a .* file, found 'v.avi'"):
        write_video(tmp_path / "v.avi", ramp_frames(2), times(2))


# ----------------------------------------------------------------------------- ROS bag images


@pytest.fixture
def image_bag(shared_data: Path, tmp_path: Path) -> Path:
    return Path(shutil.copy(shared_data / IMAGE_BAG, tmp_path / "images.bag"))


def _raw_messages(bag: Path, topic: str) -> list:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]


def test_bag_raw_image_index_falls_back_to_record_time(image_bag: Path) -> None:
    ix = index_bag_images(image_bag, "/image")
    assert (ix.n_frames, ix.width, ix.height, ix.codec) == (1, 360, 240, "ros:Image")
    assert ix.timestamps_source == "bag_record" and ix.t_camera_ns[0] == 1_519_728_624_724_574_089
    assert any("header stamps are zero" in w for w in ix.warnings)


def test_bag_raw_image_decodes_rgb8_to_bgr(image_bag: Path) -> None:
    (msg,) = _raw_messages(image_bag, "/image")
    expected_bgr = np.asarray(msg.data, np.uint8).reshape(240, 360, 3)[:, :, ::-1]
    ((i, bgr),) = list(iter_bag_frames(image_bag, "/image", gray=False))
    assert i == 0
    np.testing.assert_array_equal(bgr, expected_bgr)
    ((_, gray),) = list(iter_bag_frames(image_bag, "/image", scale=0.5))
    assert gray.shape == (120, 180)


def test_bag_compressed_image_decodes(image_bag: Path) -> None:
    (msg,) = _raw_messages(image_bag, "/compressedimage")
    expected = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
    assert expected is not None
    ((_, bgr),) = list(iter_bag_frames(image_bag, "/compressedimage", gray=False))
    np.testing.assert_array_equal(bgr, expected)
    ix = index_bag_images(image_bag, "/compressedimage")
    assert (ix.width, ix.height) == (expected.shape[1], expected.shape[0])


def test_bag_wrong_topics(image_bag: Path) -> None:
    with pytest.raises(RosbagError, match=r"no topic '/camera'; the bag has \[.*'/image'"):
        index_bag_images(image_bag, "/camera")
    with pytest.raises(RosbagError, match="topic '/pose' is geometry_msgs/msg/Pose; expected sensor_msgs"):
        list(iter_bag_frames(image_bag, "/pose"))
    with pytest.raises(RosbagError, match="bag not found"):
        index_bag_images(image_bag.with_name("none.bag"), "/image")
