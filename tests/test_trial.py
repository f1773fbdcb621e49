"""trial.yaml: validation, error messages, path resolution, round trip and the exported schema."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from softpipe.errors import TrialError
from softpipe.sources.trial import (
    JSON_SCHEMAS,
    Mount,
    TrialSpec,
    dump_trial_yaml,
    load_trial,
    parse_trial_yaml,
    to_robot,
)
from tests.conftest import REPO

TRIAL_YAML = """\
schema_version: 1
robot:
  segments:
    - name: seg1
      length_m: 0.11
      delta_radius_m: 0.021
      extensible: true
    - name: seg2
      length_m: 0.09
      delta_radius_m: 0.018
      extensible: false
cameras:
  - name: mid
    segment: seg1
    mount: {translation_m: [0, 0, 0.01], rotation_wxyz: [0.7071, 0, 0, 0.7071]}
    video: mid.mp4
    intrinsics: intrinsics.yaml
    calibration: {first_frame: 0, last_frame: 89, baseline_m: 0.05}
  - name: tip
    segment: seg2
    arc_length_m: 0.08
    video: tip.mp4
    timestamps: tip_pts.txt
    intrinsics: intrinsics.yaml
groundtruth:
  file: take.csv
  base:
    rigid_body: base
    body_to_base: {translation_m: [0, 0, 0], rotation_wxyz: [1, 0, 0, 0]}
  bodies:
    - camera: mid
      rigid_body: mid_ring
    - camera: tip
      rigid_body: tip_ring
      body_to_camera: {translation_m: [0, 0.005, 0], rotation_wxyz: [1, 0, 0, 0]}
sync: {offset_s: auto}
tags: {trajectory: traj3, run: 1, speed: 0.5}
"""


def write_trial(root: Path, text: str = TRIAL_YAML) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    for name in ("mid.mp4", "tip.mp4", "tip_pts.txt", "intrinsics.yaml", "take.csv"):
        (root / name).write_bytes(b"")
    (root / "trial.yaml").write_text(text)
    return root


def bad(old: str, new: str) -> str:
    assert old in TRIAL_YAML, old
    return TRIAL_YAML.replace(old, new, 1)


def test_load_valid_trial_resolves_paths_and_defaults(tmp_path: Path) -> None:
    trial = load_trial(write_trial(tmp_path / "t1"))
    spec = trial.spec
    assert trial.root == (tmp_path / "t1").resolve()
    assert trial.files("tip").video == trial.root / "tip.mp4"
    assert trial.files("tip").timestamps == trial.root / "tip_pts.txt"
    assert trial.files("mid").timestamps is None
    assert trial.groundtruth_file == trial.root / "take.csv"
    # arc length defaults to the segment's length; an explicit one is kept
    assert spec.camera("mid").arc_length_m == pytest.approx(0.11)
    assert spec.camera("tip").arc_length_m == pytest.approx(0.08)
    assert spec.segment_index("tip") == 1
    assert spec.sync.offset_s == "auto"
    assert spec.tags == {"trajectory": "traj3", "run": 1, "speed": 0.5}
    # a 4-digit quaternion is normalised; 90 deg about z
    R = spec.camera("mid").mount.matrix()[:3, :3]
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-9)
    assert spec.body_of("tip").body_to_camera.matrix()[1, 3] == pytest.approx(0.005)


def test_dump_round_trips(tmp_path: Path) -> None:
    spec = parse_trial_yaml(TRIAL_YAML)
    again = parse_trial_yaml(dump_trial_yaml(spec))
    assert again == spec


def test_fixed_base_and_numeric_offset() -> None:
    text = bad(
        "    rigid_body: base\n    body_to_base: {translation_m: [0, 0, 0], rotation_wxyz: [1, 0, 0, 0]}\n",
        "    fixed: {translation_m: [1, 2, 3], rotation_wxyz: [1, 0, 0, 0]}\n",
    ).replace("offset_s: auto", "offset_s: -0.25")
    spec = parse_trial_yaml(text)
    assert spec.groundtruth.base.fixed is not None
    assert spec.groundtruth.base.fixed.matrix()[:3, 3].tolist() == [1, 2, 3]
    assert spec.sync.offset_s == -0.25


def test_mount_from_matrix_round_trip() -> None:
    m = Mount(translation_m=(0.1, -0.2, 0.3), rotation_wxyz=(0.5, 0.5, -0.5, 0.5))
    np.testing.assert_allclose(Mount.from_matrix(m.matrix()).matrix(), m.matrix(), atol=1e-12)


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        (
            "      extensible: true\n",
            "      extensible: true\n      stiffness: 3\n",
            r"line 8: robot\.segments\[0\]\.stiffness: unknown key 'stiffness', expected one of \[",
        ),
        ("  file: take.csv\n", "", r"groundtruth\.file: required field missing"),
        (
            "    segment: seg2\n",
            "    segment: seg9\n",
            r"line 20: cameras\[1\]\.segment: found 'seg9', expected one of \['seg1', 'seg2'\]",
        ),
        (
            "    arc_length_m: 0.08\n",
            "    arc_length_m: 0.10\n",
            r"cameras\[1\]\.arc_length_m: found 0\.1, expected in \(0, 0\.09\]",
        ),
        (
            "    arc_length_m: 0.08\n",
            "    arc_length_m: 0\n",
            r"cameras\[1\]\.arc_length_m: .*greater than 0",
        ),
        (
            "rotation_wxyz: [0.7071, 0, 0, 0.7071]",
            "rotation_wxyz: [1, 0, 0, 1]",
            r"cameras\[0\]\.mount\.rotation_wxyz: .*unit quaternion.*found norm 1\.41",
        ),
        (
            "      length_m: 0.11\n",
            '      length_m: "0.11"\n',
            r"robot\.segments\[0\]\.length_m: .*valid number; found '0\.11'",
        ),
        (
            "    - name: seg2\n",
            "    - name: seg1\n",
            r"robot\.segments\[1\]\.name: found 'seg1' a second time",
        ),
        ("  - name: tip\n", "  - name: mid\n", r"cameras\[1\]\.name: found 'mid' a second time"),
        ("    - camera: tip\n", "    - camera: top\n", r"groundtruth\.bodies\[1\]\.camera: found 'top'"),
        (
            "    - camera: tip\n      rigid_body: tip_ring\n",
            "    - camera: mid\n      rigid_body: tip_ring\n",
            r"groundtruth\.bodies\[1\]\.camera: found 'mid' a second time",
        ),
        (
            "    rigid_body: base\n",
            "    fixed: {}\n    rigid_body: base\n",
            r"exactly one of 'rigid_body'.*found both",
        ),
        (
            "offset_s: auto",
            "offset_s: soon",
            r"sync\.offset_s: expected a finite number of seconds or 'auto'",
        ),
        ("offset_s: auto", "offset_s: true", r"sync\.offset_s: .*found True"),
        ("run: 1", "run: yes", r"tags\.run: found True \(bool\), expected a string or number"),
        ("schema_version: 1", "schema_version: 2", r"schema_version: .*found 2"),
        (
            "last_frame: 89",
            "last_frame: -1",
            r"cameras\[0\]\.calibration\.last_frame: .*greater than or equal",
        ),
        (
            "first_frame: 0, last_frame: 89",
            "first_frame: 50, last_frame: 10",
            r"calibration\.last_frame: found 10, expected >= first_frame \(50\)",
        ),
        (
            "  file: take.csv\n",
            "  file: take.csv\n  file: other.csv\n",
            r"line \d+: groundtruth\.file: key given twice",
        ),
        ("robot:\n", "robot: [\n", r"line \d+: not valid YAML"),
    ],
)
def test_bad_trial_yaml(tmp_path: Path, old: str, new: str, match: str) -> None:
    root = write_trial(tmp_path / "t", bad(old, new))
    with pytest.raises(TrialError, match=match) as info:
        load_trial(root)
    assert str(root / "trial.yaml") in str(info.value)


def test_camera_without_groundtruth_body(tmp_path: Path) -> None:
    text = bad("    - camera: tip\n      rigid_body: tip_ring\n", "").replace(
        "      body_to_camera: {translation_m: [0, 0.005, 0], rotation_wxyz: [1, 0, 0, 0]}\n", ""
    )
    with pytest.raises(TrialError, match=r"cameras\[1\]: camera 'tip' has no ground-truth body"):
        parse_trial_yaml(text)


@pytest.mark.parametrize(
    ("missing", "match"),
    [
        ("tip.mp4", r"cameras\[1\]\.video: file 'tip\.mp4' not found"),
        ("tip_pts.txt", r"cameras\[1\]\.timestamps: file 'tip_pts\.txt' not found"),
        ("intrinsics.yaml", r"cameras\[0\]\.intrinsics: file 'intrinsics\.yaml' not found"),
        ("take.csv", r"groundtruth\.file: file or folder 'take\.csv' not found"),
    ],
)
def test_missing_file_is_named(tmp_path: Path, missing: str, match: str) -> None:
    root = write_trial(tmp_path / "t")
    (root / missing).unlink()
    with pytest.raises(TrialError, match=match):
        load_trial(root)


def test_missing_folder_and_file(tmp_path: Path) -> None:
    with pytest.raises(TrialError, match="trial folder not found"):
        load_trial(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(TrialError, match=r"trial\.yaml not found"):
        load_trial(tmp_path / "empty")
    (tmp_path / "empty" / "trial.yaml").write_text("")
    with pytest.raises(TrialError, match="empty file"):
        load_trial(tmp_path / "empty")
    (tmp_path / "empty" / "trial.yaml").write_text("- 1\n")
    with pytest.raises(TrialError, match="found a list at the top level"):
        load_trial(tmp_path / "empty")


def test_ros2_bag_folder_is_accepted(tmp_path: Path) -> None:
    root = write_trial(tmp_path / "t", bad("file: take.csv", "file: run"))
    (root / "run").mkdir()
    assert load_trial(root).groundtruth_file == root.resolve() / "run"


def test_exported_trial_schema_is_current() -> None:
    path = REPO / "schemas" / "trial.schema.json"
    assert path.is_file(), "run 'softpipe schemas export'"
    assert json.loads(path.read_text()) == JSON_SCHEMAS["trial"]()
    assert JSON_SCHEMAS["trial"]()["additionalProperties"] is False


def test_to_robot() -> None:
    kinematics = pytest.importorskip("softpipe.kinematics")
    robot = to_robot(parse_trial_yaml(TRIAL_YAML))
    assert isinstance(robot, kinematics.Robot)
    assert [s.name for s in robot.segments] == ["seg1", "seg2"]
    assert robot.cameras[1].segment == 1
    assert robot.cameras[0].arc_length_m == pytest.approx(0.11)


def test_spec_is_the_model() -> None:
    assert TrialSpec.model_config["extra"] == "forbid"
