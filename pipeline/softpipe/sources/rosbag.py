"""ROS1 and ROS2 bags: motion-capture poses and camera images in, poses out, through ``rosbags``.

What opens (all through :class:`rosbags.highlevel.AnyReader`): a ROS1 ``.bag`` file, several
ROS1 files of one split recording (a list, or a folder holding only ``.bag`` files), a ROS2 bag
folder (``metadata.yaml`` with ``.db3`` or ``.mcap`` files, split bags included) and a bare
``.mcap`` file. Bags that store no message definitions (older rosbag2 sqlite3 bags) are read
with rosbags' ROS 2 Humble typestore, and the result says so in ``warnings``.

Pose messages read: geometry_msgs/PoseStamped, PoseWithCovarianceStamped, TransformStamped,
tf2_msgs/TFMessage (one body per child frame) and nav_msgs/Odometry. Times are the header
stamps (int64 ns since the Unix epoch); a zero stamp falls back to the bag's record time and
is reported. Poses are converted to ``(tx, ty, tz, qw, qx, qy, qz)`` in metres (REP 103), unit
quaternion with qw >= 0, in the message's parent frame (``BodyTrack.frame_id``).

A bag whose files yield fewer messages than its metadata promises (a folder whose
``metadata.yaml`` does not match its files) is refused rather than read short.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from softpipe.errors import ArgumentError, RosbagError
from softpipe.sources.mocap import BodyTrack, MocapData
from softpipe.sources.tables import atomic_path

__all__ = [
    "IMAGE_TYPES",
    "POSE_TYPES",
    "list_topics",
    "read_rosbag_images",
    "read_rosbag_poses",
    "write_rosbag_poses",
]

#: message types :func:`read_rosbag_poses` reads (rosbags' ROS2-style names; ROS1 names map onto them).
POSE_TYPES: tuple[str, ...] = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/TransformStamped",
    "tf2_msgs/msg/TFMessage",
    "nav_msgs/msg/Odometry",
)
#: message types :func:`read_rosbag_images` decodes.
IMAGE_TYPES: tuple[str, ...] = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")

BagPath = Path | str | Sequence[Path | str]


def _paths(path: BagPath) -> tuple[list[Path], Path]:
    """The paths to hand to AnyReader, and the one to name in messages."""
    if isinstance(path, str | Path):
        p = Path(path)
        if not p.exists():
            raise RosbagError(
                f"{p}: not found; expected a ROS1 .bag file, a ROS2 bag folder or an .mcap file"
            )
        if p.suffix == ".db3":
            # rosbags opens sqlite3 bags by their folder (metadata.yaml beside the .db3 files).
            if not (p.parent / "metadata.yaml").is_file():
                raise RosbagError(
                    f"{p}: a .db3 file opens with its bag folder's metadata.yaml, found none in {p.parent}"
                )
            return [p.parent], p
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            bags = sorted(p.glob("*.bag"))
            if bags:
                return bags, p
            found = sorted(x.name for x in p.iterdir())[:8]
            raise RosbagError(
                f"{p}: folder has no metadata.yaml and no .bag files (found {found}); expected a "
                "ROS2 bag folder or ROS1 .bag files"
            )
        return [p], p
    ps = [Path(x) for x in path]
    if not ps:
        raise ArgumentError("path: empty list of bag files")
    for p in ps:
        if not p.exists():
            raise RosbagError(f"{p}: not found; expected a ROS1 .bag file")
    return ps, ps[0]


def _default_typestore(paths: list[Path]) -> Any:
    from rosbags.typesys import Stores, get_typestore

    ros1 = all(p.suffix == ".bag" for p in paths)
    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


class _Bag:
    """An opened AnyReader plus what was assumed to open it."""

    def __init__(self, path: BagPath) -> None:
        from rosbags.highlevel import AnyReader, AnyReaderError

        self.paths, self.label = _paths(path)
        self.warnings: list[str] = []
        try:
            self.reader = AnyReader(self.paths)
            self.reader.open()
        except AnyReaderError as err:
            if "no type definitions" not in str(err):
                raise RosbagError(f"{self.label}: rosbags cannot open this bag: {_short(err)}") from err
            self.reader = AnyReader(self.paths, default_typestore=_default_typestore(self.paths))
            try:
                self.reader.open()
            except AnyReaderError as err2:
                raise RosbagError(f"{self.label}: rosbags cannot open this bag: {_short(err2)}") from err2
            self.warnings.append(
                "the bag stores no message definitions; decoded with rosbags' "
                f"{'ROS1 Noetic' if not self.reader.is2 else 'ROS 2 Humble'} typestore"
            )
        except Exception as err:  # rosbags raises several unrelated classes for unreadable files
            raise RosbagError(f"{self.label}: rosbags cannot open this bag: {_short(err)}") from err

    def __enter__(self) -> _Bag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.reader.close()

    @property
    def format(self) -> str:
        return "ros2" if self.reader.is2 else "ros1"

    def format_version(self) -> str:
        if not self.reader.is2:
            return "2.0"  # rosbags reads ROS1 bag format 2.0 only
        meta = self.paths[0] / "metadata.yaml" if self.paths[0].is_dir() else None
        if meta is not None and meta.is_file():
            try:
                info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
                return f"rosbag2 v{info['version']} ({info.get('storage_identifier', '?')})"
            except (yaml.YAMLError, KeyError, TypeError):
                return "rosbag2"
        return "mcap"

    def messages(self, connections: list[Any]) -> Iterator[tuple[Any, int, Any]]:
        """(connection, record time ns, raw) for the connections, checking the metadata's counts."""
        # Connection ids are per file: key on the owning reader too, for multi-file ROS1 recordings.
        counts = {(id(c.owner), c.id): 0 for c in connections}
        try:
            for con, t_rec, raw in self.reader.messages(connections=connections):
                counts[(id(con.owner), con.id)] += 1
                yield con, t_rec, raw
        except Exception as err:
            if isinstance(err, RosbagError):
                raise
            raise RosbagError(f"{self.label}: reading messages failed: {_short(err)}") from err
        short = [
            (c.topic, counts[(id(c.owner), c.id)], c.msgcount)
            for c in connections
            if counts[(id(c.owner), c.id)] != c.msgcount
        ]
        if short:
            topic, got, promised = short[0]
            total_got = sum(counts.values())
            total_promised = sum(c.msgcount for c in connections)
            raise RosbagError(
                f"{self.label}: the bag's metadata promises {total_promised} messages on the topics read "
                f"but its files yield {total_got} (topic {topic}: {got} of {promised}); the metadata does "
                "not match the storage files (open the .mcap/.db3 file directly, or re-index the bag)"
            )

    def deserialize(self, raw: Any, msgtype: str, where: str) -> Any:
        try:
            return self.reader.deserialize(raw, msgtype)
        except Exception as err:
            raise RosbagError(
                f"{self.label}: {where}: cannot decode a {msgtype} message: {_short(err)}"
            ) from err


def _short(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text[:300]}{'...' if len(text) > 300 else ''}"


def list_topics(path: BagPath) -> dict[str, tuple[str, int]]:
    """Topic -> (message type, message count) of a bag, counting the messages its files really hold.

    Raises :class:`RosbagError` when the bag cannot be opened or when the files hold fewer messages
    than its metadata promises.
    """
    with _Bag(path) as bag:
        conns = list(bag.reader.connections)
        counts: dict[str, int] = {}
        for con, _, _ in bag.messages(conns):
            counts[con.topic] = counts.get(con.topic, 0) + 1
        out: dict[str, tuple[str, int]] = {}
        for c in conns:
            n = counts.get(c.topic, 0)
            out[c.topic] = (c.msgtype, n)
        return out


def _stamp_ns(stamp: Any) -> int:
    sec = getattr(stamp, "sec", None)
    if sec is None:  # ROS1 messages deserialised by older typestores
        sec, nsec = stamp.secs, stamp.nsecs
    else:
        nsec = stamp.nanosec
    return int(sec) * 1_000_000_000 + int(nsec)


def _pose_of(msg: Any, msgtype: str) -> list[tuple[str, str, Any, Any, Any]]:
    """(child frame or "", parent frame, stamp, translation-like, quaternion-like) per pose in a message."""
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return [("", msg.header.frame_id, msg.header.stamp, msg.pose.position, msg.pose.orientation)]
    if msgtype in ("geometry_msgs/msg/PoseWithCovarianceStamped", "nav_msgs/msg/Odometry"):
        return [
            ("", msg.header.frame_id, msg.header.stamp, msg.pose.pose.position, msg.pose.pose.orientation)
        ]
    if msgtype == "geometry_msgs/msg/TransformStamped":
        return [
            (
                msg.child_frame_id,
                msg.header.frame_id,
                msg.header.stamp,
                msg.transform.translation,
                msg.transform.rotation,
            )
        ]
    if msgtype == "tf2_msgs/msg/TFMessage":
        return [
            (
                tf.child_frame_id,
                tf.header.frame_id,
                tf.header.stamp,
                tf.transform.translation,
                tf.transform.rotation,
            )
            for tf in msg.transforms
        ]
    raise AssertionError(msgtype)  # callers filter on POSE_TYPES


def _select(bag: _Bag, topics: Sequence[str] | None, allowed: tuple[str, ...], what: str) -> list[Any]:
    conns = list(bag.reader.connections)
    if not conns:
        raise RosbagError(f"{bag.label}: the bag holds no topics; expected {what} messages")
    by_topic: dict[str, list[Any]] = {}
    for c in conns:
        by_topic.setdefault(c.topic, []).append(c)
    available = ", ".join(f"{t} ({v[0].msgtype})" for t, v in sorted(by_topic.items()))
    if topics is None:
        chosen = [c for c in conns if c.msgtype in allowed]
        if not chosen:
            raise RosbagError(
                f"{bag.label}: no {what} topic; found {available}; expected one of {', '.join(allowed)}"
            )
        return chosen
    chosen = []
    for t in topics:
        if t not in by_topic:
            raise RosbagError(f"{bag.label}: topic {t!r} not in the bag; found {available}")
        for c in by_topic[t]:
            if c.msgtype not in allowed:
                raise RosbagError(
                    f"{bag.label}: topic {t!r} carries {c.msgtype}; expected one of {', '.join(allowed)}"
                )
            chosen.append(c)
    return chosen


def read_rosbag_poses(path: BagPath, topics: Sequence[str] | None = None) -> MocapData:
    """Pose tracks from a ROS1/ROS2 bag (all pose topics when ``topics`` is None).

    Body names: the topic for PoseStamped / PoseWithCovarianceStamped / TransformStamped / Odometry,
    and ``topic:child_frame`` for tf2_msgs/TFMessage (one body per child frame). Each track is
    sorted by time; t_ns is the header stamp (ns since the Unix epoch), or the record time where
    the stamp is zero (reported in ``warnings``). A zero or non-finite quaternion, or a non-finite
    translation, makes an invalid sample (NaN row). ``rate_hz`` is the lowest over bodies of
    1 / median stamp step.
    """
    with _Bag(path) as bag:
        conns = _select(bag, topics, POSE_TYPES, "pose")
        rows: dict[str, list[tuple[int, float, float, float, float, float, float, float]]] = {}
        parents: dict[str, set[str]] = {}
        zero_stamps: dict[str, int] = {}
        children: dict[str, set[str]] = {}
        for con, t_rec, raw in bag.messages(conns):
            msg = bag.deserialize(raw, con.msgtype, f"topic {con.topic}")
            for child, parent, stamp, t, q in _pose_of(msg, con.msgtype):
                if con.msgtype == "tf2_msgs/msg/TFMessage":
                    name = f"{con.topic}:{child}"
                else:
                    name = con.topic
                    children.setdefault(con.topic, set()).add(child)
                t_ns = _stamp_ns(stamp)
                if t_ns == 0:
                    zero_stamps[name] = zero_stamps.get(name, 0) + 1
                    t_ns = int(t_rec)
                rows.setdefault(name, []).append((t_ns, t.x, t.y, t.z, q.w, q.x, q.y, q.z))
                parents.setdefault(name, set()).add(parent)
        warnings = list(bag.warnings)
        multi = sorted(t for t, c in children.items() if len(c) > 1)
        if multi:
            warnings.append(
                f"topics {multi} carry several child frames in one track (publish them as "
                "tf2_msgs/TFMessage to get one body per child frame)"
            )
        bodies: dict[str, BodyTrack] = {}
        for name in rows:
            arr = np.array([r[1:] for r in rows[name]], dtype=np.float64).reshape(-1, 7)
            t_ns_arr = np.array([r[0] for r in rows[name]], dtype=np.int64)
            order = np.argsort(t_ns_arr, kind="stable")
            if np.any(order != np.arange(order.size)):
                warnings.append(f"{name}: messages not in stamp order; sorted by header stamp")
            arr, t_ns_arr = arr[order], t_ns_arr[order]
            qn = np.linalg.norm(arr[:, 3:], axis=1)
            ok = np.isfinite(arr).all(axis=1) & (qn > 1e-9)
            if np.any(~ok):
                warnings.append(
                    f"{name}: {int((~ok).sum())} message(s) with a zero or non-finite pose kept as "
                    "invalid samples"
                )
            with np.errstate(invalid="ignore", divide="ignore"):
                arr[:, 3:] /= qn[:, None]
            far = ok & (np.abs(qn - 1.0) > 1e-3)
            if np.any(far):
                warnings.append(
                    f"{name}: {int(far.sum())} quaternion(s) not unit length (|q| up to "
                    f"{float(np.max(np.abs(qn[far] - 1.0))) + 1:.4g}); normalised"
                )
            if name in zero_stamps:
                warnings.append(
                    f"{name}: {zero_stamps[name]} message(s) with a zero header stamp; used the bag's "
                    "record time for them"
                )
            frame_ids = sorted(parents[name])
            if len(frame_ids) > 1:
                warnings.append(f"{name}: poses given in several parent frames {frame_ids}")
            bodies[name] = BodyTrack(
                name=name, t_ns=t_ns_arr, pose=arr, valid=ok, kind="rigid_body", frame_id=",".join(frame_ids)
            )
        if not bodies:
            raise RosbagError(f"{bag.label}: the pose topics {[c.topic for c in conns]} hold no messages")
        rates = []
        for b in bodies.values():
            steps = np.diff(b.t_ns)
            steps = steps[steps > 0]
            if steps.size:
                rates.append(1e9 / float(np.median(steps)))
        # The slowest pose topic bounds the sampling every track has; a faster one (odometry) beside
        # a mocap topic must not make the mocap look denser than it is.
        rate = float(min(rates)) if rates else math.nan
        first = min(int(b.t_ns[0]) for b in bodies.values())
        start = datetime.fromtimestamp(first / 1e9, tz=UTC).isoformat() if first > 0 else None
        return MocapData(
            source=bag.label,
            format=bag.format,
            format_version=bag.format_version(),
            bodies=bodies,
            markers={},
            rate_hz=rate,
            capture_rate_hz=None,
            export_rate_hz=None,
            length_unit="m",
            length_unit_source="header",
            rotation_type="Quaternion",
            start_time=start,
            warnings=tuple(warnings),
        )


_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}


def _decode_image(msg: Any, msgtype: str, label: str) -> NDArray[np.uint8]:
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if msgtype == "sensor_msgs/msg/CompressedImage":
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RosbagError(f"{label}: CompressedImage (format {msg.format!r}) cannot be decoded by OpenCV")
        if img.dtype != np.uint8:
            raise RosbagError(f"{label}: CompressedImage decodes to {img.dtype}; expected 8-bit images")
        if img.ndim == 3 and img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
        return np.ascontiguousarray(img)
    enc = str(msg.encoding)
    if enc not in _CHANNELS:
        raise RosbagError(f"{label}: image encoding {enc!r}; expected one of {', '.join(_CHANNELS)}")
    h, w, ch, step = int(msg.height), int(msg.width), _CHANNELS[enc], int(msg.step)
    if step < w * ch or data.size < h * step:
        raise RosbagError(
            f"{label}: image {w}x{h} {enc} with step {step} needs {h * step} bytes, found {data.size}"
        )
    # Rows may be padded to `step` bytes; slice the padding off.
    rows = data[: h * step].reshape(h, step)[:, : w * ch]
    img = rows.reshape(h, w, ch) if ch > 1 else rows.reshape(h, w)
    if enc == "rgb8":
        img = img[:, :, ::-1]
    return np.ascontiguousarray(img)


def read_rosbag_images(path: BagPath, topic: str) -> Iterator[tuple[int, NDArray[np.uint8]]]:
    """Yield ``(t_ns, image)`` for each sensor_msgs/Image or CompressedImage on ``topic``.

    ``image`` is uint8 in OpenCV's layout: (H, W, 3) BGR for rgb8/bgr8 and colour compressed
    images (rgb8 is reordered to BGR), (H, W) for mono8 and grey compressed images. ``t_ns`` is the
    header stamp, or the bag's record time when the stamp is zero. Raises :class:`RosbagError`
    for an unknown topic, a topic of another type, or an encoding other than rgb8/bgr8/mono8.
    """
    with _Bag(path) as bag:
        conns = _select(bag, [topic], IMAGE_TYPES, "image")
        for con, t_rec, raw in bag.messages(conns):
            msg = bag.deserialize(raw, con.msgtype, f"topic {topic}")
            t_ns = _stamp_ns(msg.header.stamp)
            yield (
                (t_ns if t_ns != 0 else int(t_rec)),
                _decode_image(msg, con.msgtype, f"{bag.label}: topic {topic}"),
            )


def write_rosbag_poses(
    path: Path | str,
    bodies: Mapping[str, BodyTrack],
    version: Literal["ros2", "ros1"] = "ros2",
    topic_fmt: str = "/vrpn_client_node/{name}/pose",
    frame_id: str = "world",
    storage: Literal["sqlite3", "mcap"] = "sqlite3",
) -> Path:
    """Write each body as a geometry_msgs/PoseStamped topic (as vrpn_client_ros publishes them).

    One message per valid sample (untracked samples are not published), header stamp and record
    time both ``t_ns``, ``header.frame_id = frame_id``. ``version="ros2"`` writes a rosbag2 folder
    at ``path`` with ``storage`` sqlite3 or mcap files (types from rosbags' ROS 2 Humble store),
    ``"ros1"`` a ROS1 ``.bag`` file (Noetic types). Topic names come from
    ``topic_fmt.format(name=...)``. Written atomically.
    """
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if version not in ("ros1", "ros2"):
        raise ArgumentError(f"version: expected 'ros1' or 'ros2', found {version!r}")
    if storage not in ("sqlite3", "mcap"):
        raise ArgumentError(f"storage: expected 'sqlite3' or 'mcap', found {storage!r}")
    if not bodies:
        raise ArgumentError("bodies: nothing to write; expected at least one body")
    if path.exists():
        raise ArgumentError(f"path: {path} exists; expected a new bag path")
    topics = {name: topic_fmt.format(name=name) for name in bodies}
    if len(set(topics.values())) != len(topics):
        raise ArgumentError(f"topic_fmt: {topic_fmt!r} maps several bodies to one topic")
    for name, topic in topics.items():
        if not topic.startswith("/") or " " in topic:
            raise ArgumentError(
                f"topic_fmt: body {name!r} gives topic {topic!r}; expected a ROS name ('/...' without spaces)"
            )
    store = get_typestore(Stores.ROS2_HUMBLE if version == "ros2" else Stores.ROS1_NOETIC)
    PoseStamped = store.types["geometry_msgs/msg/PoseStamped"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    Pose = store.types["geometry_msgs/msg/Pose"]
    Point = store.types["geometry_msgs/msg/Point"]
    Quaternion = store.types["geometry_msgs/msg/Quaternion"]
    msgtype = "geometry_msgs/msg/PoseStamped"
    events: list[tuple[int, str, int]] = []
    for name, body in bodies.items():
        if np.any(body.t_ns[body.valid] <= 0):
            raise ArgumentError(
                f"bodies['{name}']: t_ns must be positive for a bag (record times), "
                f"found {int(body.t_ns[body.valid].min())}"
            )
        events += [(int(body.t_ns[i]), name, int(i)) for i in np.flatnonzero(body.valid)]
    events.sort()

    def header_kw(t: int, seq: int) -> dict[str, Any]:
        kw: dict[str, Any] = {
            "stamp": Time(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000),
            "frame_id": frame_id,
        }
        if version == "ros1":
            kw["seq"] = seq
        return kw

    suffix = ".bag" if version == "ros1" else ""
    with atomic_path(path, suffix=suffix) as tmp:

        def pose_msg(seq: int, t: int, name: str, i: int) -> Any:
            p = bodies[name].pose[i]
            return PoseStamped(
                header=Header(**header_kw(t, seq)),
                pose=Pose(
                    position=Point(x=p[0], y=p[1], z=p[2]),
                    orientation=Quaternion(x=p[4], y=p[5], z=p[6], w=p[3]),
                ),
            )

        if version == "ros2":
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            writer2 = Writer2(tmp, version=8, storage_plugin=plugin)
            with writer2:
                conns = {n: writer2.add_connection(topics[n], msgtype, typestore=store) for n in bodies}
                for seq, (t, name, i) in enumerate(events):
                    writer2.write(conns[name], t, store.serialize_cdr(pose_msg(seq, t, name, i), msgtype))
        else:
            from rosbags.rosbag1 import Writer as Writer1

            writer1 = Writer1(tmp)
            with writer1:
                conns = {n: writer1.add_connection(topics[n], msgtype, typestore=store) for n in bodies}
                for seq, (t, name, i) in enumerate(events):
                    writer1.write(conns[name], t, store.serialize_ros1(pose_msg(seq, t, name, i), msgtype))
    return path
