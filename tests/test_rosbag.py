"""ROS bag readers and writer, on the real ROS1/ROS2 bags and on bags written here."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from softpipe.errors import ArgumentError, RosbagError
from softpipe.sources.mocap import BodyTrack, mocap_table
from softpipe.sources.rosbag import list_topics, read_rosbag_images, read_rosbag_poses, write_rosbag_poses
from softpipe.sources.tables import MOCAP

ROVIO = "ethz-asl_trajectory_toolkit__example_rovio.bag"
RBM = "rigid-body-motion__test.bag"
IMAGES = "ros_numpy__test_image_msgtypes.bag"
ROS2 = "ros2_rosbag2_testbags"

CopyBag = Callable[[str], Path]


@pytest.fixture
def bag(shared_data: Path, tmp_path: Path) -> CopyBag:
    """Copy a real bag (file or folder) into tmp_path: opening a sqlite3 bag in place writes beside it."""

    def copy(rel: str) -> Path:
        src = shared_data / "rosbag" / rel
        dst = tmp_path / src.name
        if src.is_dir():
            shutil.copytree(src, dst)
        else:
            shutil.copy(src, dst)
        return dst

    return copy


def direct_poses(path: Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Header stamps and (t, q_wxyz) of a TransformStamped topic, decoded with rosbags alone."""
    stamps, poses = [], []
    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for con, _, raw in r.messages(connections=conns):
            m: Any = r.deserialize(raw, con.msgtype)
            stamps.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
            tr, q = m.transform.translation, m.transform.rotation
            qv = np.array([q.w, q.x, q.y, q.z]) / np.linalg.norm([q.w, q.x, q.y, q.z])
            poses.append([tr.x, tr.y, tr.z, *(qv if qv[0] >= 0 else -qv)])
    return np.array(stamps, dtype=np.int64), np.array(poses)


# ------------------------------------------------------------------------------ real bags


def test_rovio_ros1_transform_stamped(bag: CopyBag) -> None:
    path = bag(ROVIO)
    assert list_topics(path) == {"/rovio/transform": ("geometry_msgs/msg/TransformStamped", 2130)}
    data = read_rosbag_poses(path)
    assert (data.format, data.format_version, data.length_unit) == ("ros1", "2.0", "m")
    body = data.bodies["/rovio/transform"]
    assert len(body) == 2130 and body.frame_id == "/world" and body.valid.all()
    assert body.t_ns[0] == 1403715886589058161  # header stamp (2014), not the 2015 record time
    assert data.start_time is not None and data.start_time.startswith("2014-06-25")
    assert data.rate_hz == pytest.approx(20.0, rel=1e-3)
    stamps, poses = direct_poses(path, "/rovio/transform")
    np.testing.assert_array_equal(body.t_ns, stamps)
    np.testing.assert_allclose(body.pose, poses, atol=1e-12)
    df = mocap_table(data)
    assert list(df.columns) == MOCAP.column_names and len(df) == 2130


def test_rbm_ros1_vicon_header_stamps(bag: CopyBag) -> None:
    path = bag(RBM)
    topics = list_topics(path)
    assert topics["/vicon/t265_tracker/t265_tracker"] == ("geometry_msgs/msg/TransformStamped", 57)
    assert topics["/camera/odom/sample"] == ("nav_msgs/msg/Odometry", 228)
    assert sum(n for _, n in topics.values()) == 590
    data = read_rosbag_poses(path)
    assert sorted(data.bodies) == ["/camera/odom/sample", "/vicon/t265_tracker/t265_tracker"]
    assert data.rate_hz == pytest.approx(50.0, rel=0.02)  # the slower (vicon) topic
    vicon = data.bodies["/vicon/t265_tracker/t265_tracker"]
    assert len(vicon) == 57 and vicon.t_ns[0] == 1594684035573823800
    with AnyReader([path]) as r:
        conn = [c for c in r.connections if c.topic == "/vicon/t265_tracker/t265_tracker"]
        record = np.array([t for _, t, _ in r.messages(connections=conn)])
    lag = (record - vicon.t_ns) / 1e9
    assert 0.2 < np.median(lag) < 0.4  # receive time trails the stamp by ~0.3 s: stamps were used
    only = read_rosbag_poses(path, topics=["/vicon/t265_tracker/t265_tracker"])
    assert list(only.bodies) == ["/vicon/t265_tracker/t265_tracker"]
    np.testing.assert_array_equal(only.bodies["/vicon/t265_tracker/t265_tracker"].pose, vicon.pose)
    odom = data.bodies["/camera/odom/sample"]
    assert len(odom) == 228 and odom.frame_id == "camera_odom_frame"


def test_images_zero_stamps_use_record_time(bag: CopyBag) -> None:
    path = bag(IMAGES)
    with AnyReader([path]) as r:
        raw: dict[str, tuple[int, Any]] = {}
        for con, t, data in r.messages():
            raw[con.topic] = (t, r.deserialize(data, con.msgtype))
    frames = list(read_rosbag_images(path, "/image"))
    assert len(frames) == 1
    t, img = frames[0]
    rec_t, msg = raw["/image"]
    assert msg.header.stamp.sec == 0 and t == rec_t
    assert img.shape == (240, 360, 3) and img.dtype == np.uint8
    rgb = np.frombuffer(bytes(msg.data), np.uint8).reshape(240, msg.step)[:, : 360 * 3].reshape(240, 360, 3)
    np.testing.assert_array_equal(img, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    ((t2, comp),) = list(read_rosbag_images(path, "/compressedimage"))
    rec_t2, cmsg = raw["/compressedimage"]
    assert t2 == rec_t2 and cmsg.format.lower().startswith("png")
    ref = cv2.imdecode(np.frombuffer(bytes(cmsg.data), np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(comp, ref)
    with pytest.raises(
        RosbagError,
        match=r"topic '/pose' carries geometry_msgs/msg/Pose; expected one of "
        r"sensor_msgs/msg/Image",
    ):
        next(read_rosbag_images(path, "/pose"))
    with pytest.raises(
        RosbagError, match=r"no pose topic; found .*/transform \(geometry_msgs/msg/Transform\)"
    ):
        read_rosbag_poses(path)


@pytest.mark.parametrize("name", ["cdr_test_mcap", "cdr_test_sqlite3"])
def test_ros2_cdr_fixtures(bag: CopyBag, name: str) -> None:
    path = bag(f"{ROS2}/{name}")
    assert list_topics(path) == {
        "/array_topic": ("test_msgs/msg/Arrays", 4),
        "/test_topic": ("test_msgs/msg/BasicTypes", 3),
    }
    with pytest.raises(RosbagError, match=r"no pose topic; found /array_topic \(test_msgs/msg/Arrays\)"):
        read_rosbag_poses(path)


def test_db3_file_opens_its_folder(bag: CopyBag, tmp_path: Path) -> None:
    path = bag(f"{ROS2}/cdr_test_sqlite3")
    assert list_topics(path / "cdr_test_0.db3") == list_topics(path)
    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copy(path / "cdr_test_0.db3", lone)
    with pytest.raises(
        RosbagError, match=r"cdr_test_0\.db3: a \.db3 file opens with its bag folder's metadata"
    ):
        list_topics(lone / "cdr_test_0.db3")


def test_ros2_split_bag_without_type_definitions(bag: CopyBag) -> None:
    path = bag(f"{ROS2}/wbag_split5_sqlite3")
    assert len(list(path.glob("*.db3"))) == 5
    topics = list_topics(path)
    assert sorted(topics) == ["AAA", "BBB", "CCC", "DDD", "EEE", "FFF", "GGG", "HHH"]
    assert topics["AAA"] == ("std_msgs/msg/String", 804) and topics["HHH"] == ("std_msgs/msg/String", 726)
    assert sum(n for _, n in topics.values()) == 6074
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        assert r.message_count == 6074


def test_ros2_empty_bag(bag: CopyBag) -> None:
    path = bag(f"{ROS2}/empty_bag_sqlite3")
    assert all(n == 0 for _, n in list_topics(path).values())
    with pytest.raises(RosbagError, match=r"no pose topic; found /parameter_events"):
        read_rosbag_poses(path)


def test_talker_folder_metadata_mismatch_refused(bag: CopyBag) -> None:
    path = bag(f"{ROS2}/talker_mcap")
    with pytest.raises(RosbagError, match=r"metadata promises 20 messages .* files yield 0 .*does not match"):
        list_topics(path)
    file_topics = list_topics(path / "talker.mcap")
    assert file_topics["/topic"] == ("std_msgs/msg/String", 10)
    assert file_topics["/rosout"] == ("rcl_interfaces/msg/Log", 10)


def test_service_event_bag_refused(bag: CopyBag) -> None:
    path = bag(f"{ROS2}/topics_and_service_events_mcap")
    with pytest.raises(
        RosbagError,
        match=r"topics_and_service_events_mcap: rosbags cannot open this bag: "
        r"AnyReaderError",
    ):
        list_topics(path)
    with pytest.raises(RosbagError, match=r"rosbags cannot open this bag"):
        read_rosbag_poses(path)


def test_unknown_topic(bag: CopyBag) -> None:
    with pytest.raises(RosbagError, match=r"topic '/mocap/tip' not in the bag; found /rovio/transform"):
        read_rosbag_poses(bag(ROVIO), topics=["/mocap/tip"])


def test_wrong_message_type_topic(bag: CopyBag) -> None:
    with pytest.raises(
        RosbagError, match=r"topic '/camera/gyro/sample' carries sensor_msgs/msg/Imu; expected one"
    ):
        read_rosbag_poses(bag(RBM), topics=["/camera/gyro/sample"])


# ------------------------------------------------------------------------------ written bags


def make_body(name: str, n: int = 40, seed: int = 0, t0: int = 1_700_000_000 * 10**9) -> BodyTrack:
    rng = np.random.default_rng(seed)
    t = t0 + np.rint(np.arange(n) * 1e9 / 100).astype(np.int64)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pose = np.concatenate([rng.uniform(-1, 1, (n, 3)), q], axis=1)
    valid = np.ones(n, bool)
    valid[[5, 6, n - 10]] = False
    return BodyTrack(name, t, pose, valid)


@pytest.mark.parametrize(("version", "storage"), [("ros2", "sqlite3"), ("ros2", "mcap"), ("ros1", "sqlite3")])
def test_write_read_roundtrip(tmp_path: Path, version: str, storage: str) -> None:
    bodies = {"tip": make_body("tip", seed=1), "base": make_body("base", seed=2)}
    path = tmp_path / ("run.bag" if version == "ros1" else "run")
    write_rosbag_poses(path, bodies, version=version, storage=storage)  # type: ignore[arg-type]
    if version == "ros2":
        assert len(list(path.glob("*.mcap" if storage == "mcap" else "*.db3"))) == 1
    assert list_topics(path) == {
        "/vrpn_client_node/tip/pose": ("geometry_msgs/msg/PoseStamped", 37),
        "/vrpn_client_node/base/pose": ("geometry_msgs/msg/PoseStamped", 37),
    }
    data = read_rosbag_poses(path)
    assert data.format == version and data.rate_hz == pytest.approx(100.0)
    for name, src in bodies.items():
        got = data.bodies[f"/vrpn_client_node/{name}/pose"]
        assert got.frame_id == "world" and got.valid.all()
        np.testing.assert_array_equal(got.t_ns, src.t_ns[src.valid])
        np.testing.assert_allclose(got.pose, src.pose[src.valid], atol=1e-12)


def test_ros1_split_recording(tmp_path: Path) -> None:
    a = make_body("a", n=20, seed=3)
    b = make_body("a", n=20, seed=4, t0=int(a.t_ns[-1]) + 10_000_000)
    folder = tmp_path / "split"
    folder.mkdir()
    write_rosbag_poses(folder / "run_0.bag", {"a": a}, version="ros1")
    write_rosbag_poses(folder / "run_1.bag", {"a": b}, version="ros1")
    for source in (folder, [folder / "run_0.bag", folder / "run_1.bag"]):
        body = read_rosbag_poses(source).bodies["/vrpn_client_node/a/pose"]
        assert len(body) == 34  # 2 x (20 - 3 gaps)
        np.testing.assert_array_equal(body.t_ns, np.concatenate([a.t_ns[a.valid], b.t_ns[b.valid]]))


def write_mixed_ros2(path: Path) -> None:
    """A ROS2 bag with TF (two child frames), Odometry and a PoseStamped whose stamps are zero."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Vec, Quat, Point = (
        T["geometry_msgs/msg/Vector3"],
        T["geometry_msgs/msg/Quaternion"],
        T["geometry_msgs/msg/Point"],
    )
    Pose, Tf = T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/Transform"]
    with Writer2(path, version=8) as w:
        c_tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
        c_odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        c_pose = w.add_connection("/cam/pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        for k in range(5):
            stamp = Time(sec=100 + k, nanosec=0)
            tfs = [
                T["geometry_msgs/msg/TransformStamped"](
                    header=Header(stamp=stamp, frame_id="world"),
                    child_frame_id=child,
                    transform=Tf(
                        translation=Vec(x=float(k), y=off, z=0.0), rotation=Quat(x=0.0, y=0.0, z=0.0, w=1.0)
                    ),
                )
                for child, off in (("base", 0.0), ("tip", 1.0))
            ]
            w.write(
                c_tf,
                (200 + k) * 10**9,
                ts.serialize_cdr(T["tf2_msgs/msg/TFMessage"](transforms=tfs), "tf2_msgs/msg/TFMessage"),
            )
            pwc = T["geometry_msgs/msg/PoseWithCovariance"](
                pose=Pose(
                    position=Point(x=0.0, y=0.0, z=float(k)), orientation=Quat(x=0.0, y=0.0, z=0.0, w=-2.0)
                ),
                covariance=np.zeros(36),
            )
            twc = T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=Vec(x=0.0, y=0.0, z=0.0), angular=Vec(x=0.0, y=0.0, z=0.0)
                ),
                covariance=np.zeros(36),
            )
            odom = T["nav_msgs/msg/Odometry"](
                header=Header(stamp=stamp, frame_id="odom"), child_frame_id="robot", pose=pwc, twist=twc
            )
            w.write(c_odom, (200 + k) * 10**9, ts.serialize_cdr(odom, "nav_msgs/msg/Odometry"))
            ps = T["geometry_msgs/msg/PoseStamped"](
                header=Header(stamp=Time(sec=0, nanosec=0), frame_id="world"),
                pose=Pose(position=Point(x=1.0, y=2.0, z=3.0), orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0)),
            )
            w.write(c_pose, (300 + k) * 10**9, ts.serialize_cdr(ps, "geometry_msgs/msg/PoseStamped"))


def test_tf_odometry_and_zero_stamps(tmp_path: Path) -> None:
    path = tmp_path / "mixed"
    write_mixed_ros2(path)
    data = read_rosbag_poses(path)
    assert set(data.bodies) == {"/tf:base", "/tf:tip", "/odom", "/cam/pose"}
    tip = data.bodies["/tf:tip"]
    np.testing.assert_array_equal(tip.t_ns, (100 + np.arange(5)) * 10**9)
    np.testing.assert_allclose(tip.pose[:, :3], np.column_stack([np.arange(5), np.ones(5), np.zeros(5)]))
    odom = data.bodies["/odom"]
    np.testing.assert_allclose(odom.pose[:, 3:], np.tile([1.0, 0, 0, 0], (5, 1)))  # w=-2 normalised, flipped
    assert any("/odom" in w and "normalised" in w for w in data.warnings)
    cam = data.bodies["/cam/pose"]
    np.testing.assert_array_equal(cam.t_ns, (300 + np.arange(5)) * 10**9)
    assert any("/cam/pose: 5 message(s) with a zero header stamp" in w for w in data.warnings)


def test_writer_rejects_bad_arguments(tmp_path: Path) -> None:
    body = make_body("a")
    with pytest.raises(ArgumentError, match=r"version: expected 'ros1' or 'ros2', found 'ros3'"):
        write_rosbag_poses(tmp_path / "x", {"a": body}, version="ros3")  # type: ignore[arg-type]
    with pytest.raises(ArgumentError, match=r"storage: expected 'sqlite3' or 'mcap', found 'bag'"):
        write_rosbag_poses(tmp_path / "x", {"a": body}, storage="bag")  # type: ignore[arg-type]
    (tmp_path / "exists").mkdir()
    with pytest.raises(ArgumentError, match=r"exists; expected a new bag path"):
        write_rosbag_poses(tmp_path / "exists", {"a": body})
    with pytest.raises(ArgumentError, match=r"maps several bodies to one topic"):
        write_rosbag_poses(tmp_path / "y", {"a": body, "b": body}, topic_fmt="/mocap/pose")
    with pytest.raises(ArgumentError, match=r"gives topic 'mocap a'; expected a ROS name"):
        write_rosbag_poses(tmp_path / "y", {"a": body}, topic_fmt="mocap {name}")
    zero = BodyTrack("z", np.arange(3, dtype=np.int64), np.tile([0.0, 0, 0, 1, 0, 0, 0], (3, 1)))
    with pytest.raises(ArgumentError, match=r"t_ns must be positive"):
        write_rosbag_poses(tmp_path / "z", {"z": zero})
    assert not (tmp_path / "y").exists() and not (tmp_path / "z").exists()


def test_missing_and_foreign_paths(tmp_path: Path) -> None:
    with pytest.raises(RosbagError, match=r"nothing\.bag: not found"):
        read_rosbag_poses(tmp_path / "nothing.bag")
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "notes.txt").write_text("x")
    with pytest.raises(RosbagError, match=r"no metadata\.yaml and no \.bag files \(found \['notes\.txt'\]\)"):
        list_topics(tmp_path / "folder")
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all")
    with pytest.raises(RosbagError, match=r"junk\.bag: rosbags cannot open this bag"):
        read_rosbag_poses(tmp_path / "junk.bag")


def test_image_bad_encoding(tmp_path: Path) -> None:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    img = T["sensor_msgs/msg/Image"](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=5, nanosec=0), frame_id="cam"
        ),
        height=2,
        width=2,
        encoding="mono16",
        is_bigendian=0,
        step=4,
        data=np.zeros(8, np.uint8),
    )
    path = tmp_path / "img"
    with Writer2(path, version=8) as w:
        c = w.add_connection("/cam/image", "sensor_msgs/msg/Image", typestore=ts)
        w.write(c, 5 * 10**9, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
    with pytest.raises(RosbagError, match=r"topic /cam/image: image encoding 'mono16'; expected one of rgb8"):
        list(read_rosbag_images(path, "/cam/image"))
