"""Motive CSV reader/writer and the mocap data model, on real exports and on written files."""

from __future__ import annotations

import csv
import io
import itertools
from datetime import datetime
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError, MotiveCSVError
from softpipe.geometry import rotation_angle
from softpipe.sources.mocap import BodyTrack, MarkerTrack, MocapData, mocap_table
from softpipe.sources.motive import EULER_ORDERS, parse_start_time, read_motive_csv, write_motive_csv
from softpipe.sources.tables import MOCAP, read_table, write_table

CMU = "cmuphyscomp_hmv-s16__sample_optitrack_take_v1.21.csv"
EULER = "rigid-body-motion__optitrack_v1.22_euler_240to60hz.csv"
MARKERS = "ha5dzs_converter__test_markers_enabled_v1.23_360hz.csv"
NOASSETS = "ha5dzs_converter__test_default_v1.23_noassets_360hz.csv"
LEGACY = "olin_mocap__legacy_v1.1.csv"


def motive(shared_data: Path, name: str) -> Path:
    return shared_data / "motive_csv" / name


def raw_rows(path: Path) -> list[list[str]]:
    """The file's cells through the csv module: an independent reading to check the reader against."""
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.reader(fh))


def asset_gap_fraction(rows: list[list[str]], name: str, kind: str) -> float:
    """Fraction of data rows with an empty first Position cell for one asset."""
    col = next(
        j
        for j in range(len(rows[3]))
        if rows[3][j] == name and rows[2][j] == kind and rows[5][j] == "Position"
    )
    data = rows[7:]
    return sum(1 for r in data if r[col].strip() == "") / len(data)


# ------------------------------------------------------------------------------ real exports


def test_cmu_v121_quaternion_metres(shared_data: Path) -> None:
    path = motive(shared_data, CMU)
    data = read_motive_csv(path)
    assert data.format == "motive_csv" and data.format_version == "1.21"
    assert data.rate_hz == 120.0 and data.capture_rate_hz == 120.0 and data.export_rate_hz == 120.0
    assert (data.length_unit, data.length_unit_source, data.rotation_type) == ("m", "header", "Quaternion")
    assert data.start_time == "2016-01-05T15:49:50.755"
    assert list(data.bodies) == ["Rigid Body 1"]
    body = data.bodies["Rigid Body 1"]
    assert len(body) == 250 and data.frames is not None and data.frames[-1] == 249
    # Frame k sits at k / 120 s; the file's Time column (6 decimals) agrees to the microsecond.
    rows = raw_rows(path)
    times = np.array([float(r[1]) for r in rows[7:]])
    np.testing.assert_array_equal(body.t_ns, np.rint(np.arange(250) * 1e9 / 120).astype(np.int64))
    np.testing.assert_allclose(body.t_ns / 1e9, times, atol=1e-6)
    # First row: rotation X,Y,Z,W = (0.000035, 0.000016, -0.000030, -1.0), position
    # (0.060002, 0.019150, 0.076611); the quaternion is flipped to qw >= 0.
    q = np.array([1.0, -0.000035, -0.000016, 0.000030])
    np.testing.assert_allclose(
        body.pose[0], [0.060002, 0.019150, 0.076611, *(q / np.linalg.norm(q))], atol=1e-9
    )
    assert body.mean_marker_error_m is not None and body.mean_marker_error_m[0] == pytest.approx(0.000004)
    kinds = [m.kind for m in data.markers.values()]
    assert kinds.count("rigid_body_marker") == 3 and kinds.count("marker") == 9
    assert data.markers["Rigid Body 1_2"].body == "Rigid Body 1"
    assert data.markers["Rigid Body 1:Marker3"].body == "Rigid Body 1"
    assert data.markers["Unlabeled:108"].body is None
    quality = data.markers["Rigid Body 1_1"].quality
    assert quality is not None and quality[0] == pytest.approx(0.998795)
    for name, m in data.markers.items():
        kind = "Rigid Body Marker" if m.kind == "rigid_body_marker" else "Marker"
        assert m.gap_fraction == pytest.approx(asset_gap_fraction(rows, name, kind))
    # The manifest's figure: 19 % of the data cells (after Frame, Time) are empty.
    cells = [c for r in rows[7:] for c in r[2:]]
    assert sum(c == "" for c in cells) / len(cells) == pytest.approx(0.19, abs=0.01)
    assert data.warnings == ()


def test_cmu_mocap_table_matches_schema(shared_data: Path, tmp_path: Path) -> None:
    data = read_motive_csv(motive(shared_data, CMU))
    df = mocap_table(data)
    assert list(df.columns) == MOCAP.column_names and len(df) == 250
    assert df["sample"].tolist() == list(range(250)) and df["valid"].all()
    out = write_table(tmp_path / "mocap.parquet", MOCAP, df)
    back, meta = read_table(out, MOCAP)
    assert meta["softpipe.frames"] == "W->B"
    np.testing.assert_array_equal(back["tx"].to_numpy(), data.bodies["Rigid Body 1"].pose[:, 0])


def test_euler_v122_inferred_units_and_convention(shared_data: Path) -> None:
    path = motive(shared_data, EULER)
    data = read_motive_csv(path)
    assert data.format_version == "1.22" and data.rate_hz == 60.0 and data.capture_rate_hz == 240.0
    assert (data.length_unit, data.length_unit_source, data.rotation_type) == ("cm", "inferred", "XYZ")
    assert any("'Length Units'" in w and "'cm'" in w for w in data.warnings)
    assert any("'Rotation Type'" in w and "XYZ" in w for w in data.warnings)
    assert list(data.bodies) == ["RigidBody 01", "RigidBody 02"]
    assert all(len(b) == 227 for b in data.bodies.values())
    assert data.bodies["RigidBody 01"].t_ns[1] == round(1e9 / 60)
    np.testing.assert_allclose(
        data.bodies["RigidBody 01"].pose[0, :3], [-0.10650912, 1.55687256, -0.27749178]
    )
    # The Euler convention is right when the body's markers stay fixed in the body frame over the take:
    # p_B = R^T (p_W - t) must be constant. Extrinsic xyz (the other common reading) is far worse.
    body = data.bodies["RigidBody 01"]
    mk = [m for m in data.markers.values() if m.body == "RigidBody 01"]
    assert len(mk) == 4
    R = Rotation.from_quat(body.pose[:, [4, 5, 6, 3]])
    spread = np.mean([np.nanstd(R.inv().apply(m.position - body.pose[:, :3]), axis=0).sum() for m in mk])
    rows = raw_rows(path)
    eul = np.array([[float(c) for c in r[2:5]] for r in rows[7:]])
    R_alt = Rotation.from_euler("xyz", eul, degrees=True)
    spread_alt = np.mean(
        [np.nanstd(R_alt.inv().apply(m.position - body.pose[:, :3]), axis=0).sum() for m in mk]
    )
    assert spread < 1e-4 and spread_alt > 10 * spread
    cells = [c for r in rows[7:] for c in r[2:47]]
    empty = sum(c == "" for c in cells) / len(cells)
    assert empty == pytest.approx(0.07, abs=0.01)
    mine = sum(3 * (~m.valid).sum() for m in data.markers.values()) / len(cells)
    assert mine == pytest.approx(empty)


def test_markers_v123_hungarian_pm_ms_rounded_time(shared_data: Path) -> None:
    data = read_motive_csv(motive(shared_data, MARKERS))
    assert data.format_version == "1.23" and data.rate_hz == 360.0
    assert (data.length_unit, data.length_unit_source) == ("mm", "header")
    assert data.start_time == "2023-11-28T22:27:58.765"  # 10.27.58 DU. (afternoon)
    assert data.bodies == {} and len(data.markers) == 18
    m = data.markers["Unlabeled 1036"]
    assert len(m) == 1353 and m.t_ns[-1] == round(1352 * 1e9 / 360)
    np.testing.assert_allclose(m.position[0], [2.659741943, -0.830793884, -2.862191650])
    valid = np.concatenate([x.valid for x in data.markers.values()])
    assert 1 - valid.mean() == pytest.approx(0.08, abs=0.01)
    assert mocap_table(data).empty and list(mocap_table(data).columns) == MOCAP.column_names


def test_no_assets_refused(shared_data: Path) -> None:
    with pytest.raises(MotiveCSVError, match=r"noassets.*nothing to track.*only Frame and Time"):
        read_motive_csv(motive(shared_data, NOASSETS))


def test_legacy_v11_refused(shared_data: Path) -> None:
    with pytest.raises(MotiveCSVError, match=r"legacy row-typed OptiTrack CSV \('info,version,1\.1'"):
        read_motive_csv(motive(shared_data, LEGACY))


# ------------------------------------------------------------------------------ writer round trips


def make_body(name: str, n: int = 50, rate: float = 120.0, seed: int = 1, gaps: bool = True) -> BodyTrack:
    rng = np.random.default_rng(seed)
    t_ns = np.rint(np.arange(n) * 1e9 / rate).astype(np.int64)
    pos = rng.uniform(-2.0, 2.0, (n, 3))
    q = Rotation.random(n, random_state=seed).as_quat()[:, [3, 0, 1, 2]]
    valid = np.ones(n, bool)
    if gaps:
        valid[[3, 4, 17]] = False
    err = rng.uniform(1e-4, 5e-4, n)
    return BodyTrack(name, t_ns, np.concatenate([pos, q], axis=1), valid, mean_marker_error_m=err)


@pytest.mark.parametrize("unit", ["mm", "cm", "m"])
def test_write_read_roundtrip_quaternion(tmp_path: Path, unit: str) -> None:
    bodies = {"base": make_body("base", seed=1), "tip ring": make_body("tip ring", seed=2)}
    path = write_motive_csv(
        tmp_path / "take.csv",
        bodies,
        rate_hz=120.0,
        length_unit=unit,
        start_time=datetime(2026, 3, 4, 15, 6, 7, 890000),
        take_name="trial 1",
    )
    raw = path.read_bytes()
    assert raw.count(b"\r\n") == raw.count(b"\n")  # CRLF only, as Motive writes
    head = raw.split(b"\r\n")[0].decode()
    assert head.startswith("Format Version,1.23,Take Name,trial 1,Take Notes,,Capture Frame Rate,120.000000,")
    assert "Capture Start Time,2026-03-04 03.06.07.890 PM" in head and "Rotation Type,Quaternion" in head
    data = read_motive_csv(path)
    assert data.length_unit == unit and data.warnings == () and data.start_time == "2026-03-04T15:06:07.890"
    assert list(data.bodies) == ["base", "tip ring"]
    scale = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}[unit]
    for name, src in bodies.items():
        got = data.bodies[name]
        np.testing.assert_array_equal(got.t_ns, src.t_ns)
        np.testing.assert_array_equal(got.valid, src.valid)
        assert np.isnan(got.pose[~got.valid]).all()
        np.testing.assert_allclose(got.pose[got.valid, :3], src.pose[src.valid, :3], atol=0.6e-6 * scale)
        np.testing.assert_allclose(got.pose[got.valid, 3:], src.pose[src.valid, 3:], atol=2e-6)
        assert got.mean_marker_error_m is not None and src.mean_marker_error_m is not None
        np.testing.assert_allclose(
            got.mean_marker_error_m[got.valid], src.mean_marker_error_m[src.valid], atol=0.6e-6 * scale
        )


@pytest.mark.parametrize("order", EULER_ORDERS)
def test_write_read_roundtrip_euler(tmp_path: Path, order: str) -> None:
    body = make_body("b", seed=3)
    path = write_motive_csv(tmp_path / "e.csv", {"b": body}, rotation_type=order, format_version="1.22")
    data = read_motive_csv(path)
    assert data.rotation_type == order and data.format_version == "1.22"
    got = data.bodies["b"]
    Ra = Rotation.from_quat(got.pose[got.valid][:, [4, 5, 6, 3]]).as_matrix()
    Rb = Rotation.from_quat(body.pose[body.valid][:, [4, 5, 6, 3]]).as_matrix()
    # 6 decimals of a degree is 1.7e-8 rad; near gimbal lock the angle error grows, still far below 1e-5.
    assert rotation_angle(np.swapaxes(Ra, 1, 2) @ Rb).max() < 1e-5


def rechunked(table: pa.Table, aligned: bool) -> pa.Table:
    """``table`` in 7-row chunks (50 rows: 8 chunks, the last one short), or, when not ``aligned``,
    with every column cut at its own row counts (the reader then combines the chunks first)."""
    if aligned:
        return pa.Table.from_batches(table.to_batches(max_chunksize=7))
    columns = []
    for j, name in enumerate(table.column_names):
        arr = table.column(name).combine_chunks()
        cuts = [0, *range(3 + j % 5, len(arr), 11 + j % 3), len(arr)]
        columns.append(pa.chunked_array([arr[a:b] for a, b in itertools.pairwise(cuts)]))
    return pa.table(columns, names=table.column_names)


@pytest.mark.parametrize("aligned", [True, False])
@pytest.mark.parametrize("rotation_type", ["Quaternion", "ZYX"])
def test_row_blocks_match_an_independent_reading(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, rotation_type: str, aligned: bool
) -> None:
    """Columns cut into 7-row chunks (aligned) or into chunks of other lengths per column."""
    from softpipe.sources import motive

    bodies = {"a": make_body("a", seed=3), "b": make_body("b", seed=4)}
    path = write_motive_csv(tmp_path / "t.csv", bodies, length_unit="mm", rotation_type=rotation_type)
    whole = read_motive_csv(path)
    read_block = motive._read_block
    monkeypatch.setattr(motive, "_read_block", lambda *a, **k: rechunked(read_block(*a, **k), aligned))
    blocked = read_motive_csv(path)
    rows = raw_rows(path)
    for name in bodies:
        got = blocked.bodies[name]
        np.testing.assert_array_equal(got.pose, whole.bodies[name].pose)
        np.testing.assert_array_equal(got.valid, bodies[name].valid)
        # The cells through float(): the same doubles, in metres, NaN where the cell is empty.
        cols = {
            (rows[5][j], rows[6][j]): j
            for j in range(2, len(rows[3]))
            if rows[3][j] == name and rows[5][j] in ("Position", "Rotation")
        }
        cells = np.array([[float(r[j]) if r[j] else np.nan for j in range(len(r))] for r in rows[7:]])
        position = cells[:, [cols[("Position", ax)] for ax in "XYZ"]] * 1e-3
        np.testing.assert_array_equal(got.pose[:, :3], position)
        if rotation_type == "Quaternion":
            q = cells[:, [cols[("Rotation", ax)] for ax in "WXYZ"]]
            q /= np.linalg.norm(q, axis=1, keepdims=True) * np.where(q[:, :1] < 0, -1.0, 1.0)
            np.testing.assert_allclose(got.pose[:, 3:], q, rtol=0, atol=1e-15)
    if rotation_type == "Quaternion":
        # A bad quaternion in a later block is reported on its own line.
        rows[7 + 30][2:6] = ["0", "0", "0", "0.5"]
        with path.open("w", newline="") as fh:
            csv.writer(fh, lineterminator="\r\n").writerows(rows)
        with pytest.raises(MotiveCSVError, match=r"line 38: rigid body 'a' quaternion has norm 0\.5"):
            read_motive_csv(path)


def test_euler_column_order_follows_motive_axes(tmp_path: Path) -> None:
    # A 90 degree turn about Y only, in ZYX order, must land in the Y column, not in the first column.
    t = np.array([0], dtype=np.int64)
    q = Rotation.from_euler("y", 90, degrees=True).as_quat()[[3, 0, 1, 2]]
    body = BodyTrack("b", t, np.array([[0.0, 0.0, 0.0, *q]]))
    path = write_motive_csv(tmp_path / "z.csv", {"b": body}, rotation_type="ZYX")
    rows = raw_rows(path)
    assert rows[6][2:5] == ["X", "Y", "Z"]
    np.testing.assert_allclose([float(c) for c in rows[7][2:5]], [0.0, 90.0, 0.0], atol=1e-6)


def test_markers_roundtrip_and_v121_layout(tmp_path: Path) -> None:
    body = make_body("tip", n=20, gaps=False)
    t = body.t_ns
    rng = np.random.default_rng(5)
    pos = rng.uniform(-1, 1, (20, 3))
    pos[2] = np.nan
    markers = {
        "tip_1": MarkerTrack("tip_1", t, pos, kind="rigid_body_marker", quality=np.linspace(0.9, 1.0, 20)),
        "Unlabeled 7": MarkerTrack("Unlabeled 7", t, pos + 1.0),
    }
    path = write_motive_csv(tmp_path / "m.csv", {"tip": body}, markers=markers, format_version="1.21")
    rows = raw_rows(path)
    assert rows[6][:2] == ["Frame", "Time"] and rows[2][:2] == ["", ""]
    assert rows[5][9] == "Error Per Marker" and rows[5][13] == "Marker Quality"
    data = read_motive_csv(path)
    m = data.markers["tip_1"]
    assert m.kind == "rigid_body_marker" and m.body == "tip" and not m.valid[2]
    np.testing.assert_allclose(m.position[m.valid], pos[m.valid], atol=1e-6)
    assert m.quality is not None and m.quality[0] == pytest.approx(0.9)
    assert data.markers["Unlabeled 7"].kind == "marker" and data.markers["Unlabeled 7"].body is None


def test_spreadsheet_resave_quoted_and_padded(tmp_path: Path) -> None:
    path = write_motive_csv(tmp_path / "a.csv", {"b": make_body("b")})
    rows = raw_rows(path)
    buf = io.StringIO()
    w = csv.writer(buf, quoting=csv.QUOTE_ALL, lineterminator="\n")
    width = max(len(r) for r in rows) + 3
    for r in rows:
        w.writerow(r + [""] * (width - len(r)))
    resaved = tmp_path / "resaved.csv"
    resaved.write_text(buf.getvalue(), encoding="utf-8")
    a, b = read_motive_csv(path), read_motive_csv(resaved)
    np.testing.assert_array_equal(a.bodies["b"].pose, b.bodies["b"].pose)
    np.testing.assert_array_equal(a.bodies["b"].valid, b.bodies["b"].valid)


def test_quotes_below_the_header_scan(tmp_path: Path) -> None:
    # Quotes that first appear far below the header (a hand-edited cell, a quoted untyped column) are
    # read exactly as an unquoted file: the quote-free first pass fails and the block is re-read.
    path = write_motive_csv(tmp_path / "a.csv", {"b": make_body("b", n=60)})
    rows = raw_rows(path)
    plain = read_motive_csv(path)
    quoted_rows = [list(r) for r in rows]
    k = 7 + 40  # data row 40, well below the lines read for the header
    quoted_rows[k][3] = '"' + quoted_rows[k][3] + '"'
    text = "".join(",".join(r) + "\r\n" for r in quoted_rows)
    (tmp_path / "q.csv").write_text(text, encoding="utf-8")
    data = read_motive_csv(tmp_path / "q.csv")
    np.testing.assert_array_equal(data.bodies["b"].pose, plain.bodies["b"].pose)
    # An untyped column whose late cell holds a quoted comma: the field count only fits with quoting.
    for i, r in enumerate(rows):
        if i >= 2:
            r.append("Notes" if i == 6 else ("a, b" if i == k else ""))
    with (tmp_path / "n.csv").open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\r\n").writerows(rows)
    data = read_motive_csv(tmp_path / "n.csv")
    np.testing.assert_array_equal(data.bodies["b"].pose, plain.bodies["b"].pose)
    assert any("'Notes'" in w for w in data.warnings)


def test_plain_block_parsed_once_without_quote_handling(
    good_csv: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import pyarrow.csv as pacsv

    calls: list[object] = []
    real = pacsv.read_csv

    def spy(*args: object, **kwargs: object) -> object:
        calls.append(kwargs["parse_options"].quote_char)  # type: ignore[attr-defined]
        return real(*args, **kwargs)

    monkeypatch.setattr(pacsv, "read_csv", spy)
    read_motive_csv(good_csv)
    assert calls == [False]
    calls.clear()
    # A quote among the lines read for the header: one pass, with quote handling.
    edit(good_csv, "\n3,", '\n"3",')
    assert len(read_motive_csv(good_csv).bodies["b"]) == 10
    assert calls == ['"']
    calls.clear()
    # A bad quoted cell far below: the quote-free pass fails, the quoted pass names its line.
    long_csv = write_motive_csv(good_csv.parent / "long.csv", {"b": make_body("b", n=60, gaps=False)})
    edit(long_csv, "\n40,", '\n"40x",')
    with pytest.raises(MotiveCSVError, match=r"line 48, column 1: found '40x'; expected an integer"):
        read_motive_csv(long_csv)
    assert calls == [False, '"']


@pytest.mark.parametrize("encoding", ["utf-8-sig", "cp1252"])
def test_name_encodings(tmp_path: Path, encoding: str) -> None:
    path = write_motive_csv(tmp_path / "a.csv", {"Körper": make_body("Körper", n=5, gaps=False)})
    other = tmp_path / "b.csv"
    other.write_bytes(path.read_bytes().decode("utf-8").encode(encoding))
    data = read_motive_csv(other)
    assert list(data.bodies) == ["Körper"]
    np.testing.assert_array_equal(data.bodies["Körper"].pose, read_motive_csv(path).bodies["Körper"].pose)


def test_multiline_take_notes(good_csv: Path) -> None:
    # A quoted Take Notes cell may hold line breaks: rows and lines differ from there on.
    edit(good_csv, "Take Notes,,", 'Take Notes,"first line\r\nsecond line",')
    data = read_motive_csv(good_csv)
    assert data.header["Take Notes"] == "first line\r\nsecond line" and len(data.bodies["b"]) == 10
    rows = raw_rows(good_csv)
    rows[8][4] = "abc"  # second data row, now on line 10
    with good_csv.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\r\n").writerows(rows)
    with pytest.raises(MotiveCSVError, match=r"line 10, column 5: found 'abc'"):
        read_motive_csv(good_csv)


def test_untyped_extra_column_ignored_with_warning(tmp_path: Path) -> None:
    path = write_motive_csv(tmp_path / "a.csv", {"b": make_body("b", n=5, gaps=False)})
    rows = raw_rows(path)
    for i, r in enumerate(rows):
        if i >= 2:
            r.insert(2, "TimeCode" if i == 6 else (f"00:00:00:0{i - 7}" if i >= 7 else ""))
    out = tmp_path / "tc.csv"
    with out.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\r\n").writerows(rows)
    data = read_motive_csv(out)
    assert len(data.bodies["b"]) == 5
    assert any("TimeCode" in w and "ignored" in w for w in data.warnings)
    # Error positions count the skipped column: the bad cell is reported where it is in the file.
    rows[9][7] = "abc"
    with out.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\r\n").writerows(rows)
    with pytest.raises(MotiveCSVError, match=r"line 10, column 8: found 'abc'"):
        read_motive_csv(out)


def test_frame_column_counting_capture_frames(tmp_path: Path) -> None:
    # A 240 -> 60 Hz export that kept capture frame numbers 0, 4, 8, ...: times follow the capture rate.
    t = np.rint(np.arange(0, 40, 4) * 1e9 / 240).astype(np.int64)
    body = BodyTrack("b", t, np.tile([0.1, 0.2, 0.3, 1, 0, 0, 0], (10, 1)))
    path = write_motive_csv(tmp_path / "c.csv", {"b": body}, rate_hz=240.0)
    edit(path, "Export Frame Rate,240.000000", "Export Frame Rate,60.000000")
    data = read_motive_csv(path)
    assert data.rate_hz == 60.0 and data.capture_rate_hz == 240.0
    np.testing.assert_array_equal(data.bodies["b"].t_ns, t)
    assert any("counts capture frames" in w for w in data.warnings)


@pytest.mark.parametrize("unit", ["mm", "cm", "m"])
def test_length_unit_inferred_when_header_lacks_it(tmp_path: Path, unit: str) -> None:
    body = make_body("tip", n=30, gaps=False)
    centre = body.pose[:, :3] * 0.3
    offsets = np.array([[0.03, 0, 0], [0, 0.04, 0], [0, 0, 0.05]])
    markers = {
        f"tip_{k + 1}": MarkerTrack(f"tip_{k + 1}", body.t_ns, centre + o, kind="rigid_body_marker")
        for k, o in enumerate(offsets)
    }
    path = write_motive_csv(tmp_path / "u.csv", {"tip": body}, markers=markers, length_unit=unit)
    text = path.read_text().replace(",Length Units,", ",Other Key,", 1)
    path.write_text(text)
    data = read_motive_csv(path)
    assert data.length_unit == unit and data.length_unit_source == "inferred"
    np.testing.assert_allclose(data.markers["tip_2"].position, centre + offsets[1], atol=1e-6)


@pytest.mark.parametrize(
    ("text", "iso"),
    [
        ("2016-01-05 03.49.50.755 PM", "2016-01-05T15:49:50.755"),
        ("2016-01-05 12.01.02.003 AM", "2016-01-05T00:01:02.003"),
        ("2016-01-05 12.01.02.003 PM", "2016-01-05T12:01:02.003"),
        ("2023-11-28 10.27.58.765 DU.", "2023-11-28T22:27:58.765"),
        ("2023-11-28 10.27.58.765 DE.", "2023-11-28T10:27:58.765"),
        ("2023-11-28 07.00.00.000 nachm.", "2023-11-28T19:00:00.000"),
        ("2023-11-28 19.00.00.000", "2023-11-28T19:00:00.000"),
        ("2023-11-28 07.00.00.000 下午", "2023-11-28T19:00:00.000"),
        ("2023-11-28 07.00.00.000 XY", None),
        ("28/11/2023 07:00", None),
    ],
)
def test_parse_start_time(text: str, iso: str | None) -> None:
    assert parse_start_time(text) == iso


def test_unknown_am_pm_marker_warns(tmp_path: Path) -> None:
    path = write_motive_csv(
        tmp_path / "a.csv", {"b": make_body("b")}, start_time="2023-11-28 07.00.00.000 XY"
    )
    data = read_motive_csv(path)
    assert data.start_time is None and any("Capture Start Time" in w for w in data.warnings)


def test_frame_offset_and_unrounded_time(tmp_path: Path) -> None:
    # An export of a sub-range starts at a frame > 0: t_ns follows the frame numbers.
    n = 10
    t = np.rint((np.arange(n) + 100) * 1e9 / 240).astype(np.int64)
    body = BodyTrack("b", t, np.tile([0.1, 0.2, 0.3, 1, 0, 0, 0], (n, 1)))
    data = read_motive_csv(write_motive_csv(tmp_path / "o.csv", {"b": body}, rate_hz=240.0))
    assert data.frames is not None and data.frames[0] == 100
    np.testing.assert_array_equal(data.bodies["b"].t_ns, t)


# ------------------------------------------------------------------------------ bad input


@pytest.fixture
def good_csv(tmp_path: Path) -> Path:
    return write_motive_csv(tmp_path / "good.csv", {"b": make_body("b", n=10, gaps=False)})


def edit(path: Path, old: str, new: str, count: int = 1) -> Path:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, count))
    return path


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(MotiveCSVError, match=r"nope\.csv: file not found"):
        read_motive_csv(tmp_path / "nope.csv")


def test_empty_file(tmp_path: Path) -> None:
    (tmp_path / "e.csv").write_text("")
    with pytest.raises(MotiveCSVError, match=r"e\.csv:line 1: file is empty"):
        read_motive_csv(tmp_path / "e.csv")


def test_not_a_motive_file(tmp_path: Path) -> None:
    (tmp_path / "x.csv").write_text("a,b,c\n1,2,3\n")
    with pytest.raises(MotiveCSVError, match=r"line 1: starts with 'a'; expected 'Format Version'"):
        read_motive_csv(tmp_path / "x.csv")


def test_unsupported_version(good_csv: Path) -> None:
    edit(good_csv, "Format Version,1.23", "Format Version,2.0")
    with pytest.raises(MotiveCSVError, match=r"'Format Version' is '2\.0'; expected 1\.2x"):
        read_motive_csv(good_csv)


def test_truncated_mid_row(good_csv: Path) -> None:
    raw = good_csv.read_bytes()
    good_csv.write_bytes(raw[: raw.rstrip().rfind(b",") - 3])
    with pytest.raises(
        MotiveCSVError, match=r"line 17: row has \d+ fields, expected 10 \(truncated file\?\)"
    ):
        read_motive_csv(good_csv)


def test_truncated_at_row_end(good_csv: Path) -> None:
    lines = good_csv.read_bytes().split(b"\r\n")
    good_csv.write_bytes(b"\r\n".join(lines[:-3]) + b"\r\n")
    with pytest.raises(
        MotiveCSVError, match=r"holds 8 data rows but its header promises 'Total Exported Frames' 10"
    ):
        read_motive_csv(good_csv)


def test_unknown_rotation_type(good_csv: Path) -> None:
    edit(good_csv, "Rotation Type,Quaternion", "Rotation Type,Axis-Angle")
    with pytest.raises(
        MotiveCSVError, match=r"line 1: unknown 'Rotation Type' 'Axis-Angle'; expected Quaternion"
    ):
        read_motive_csv(good_csv)


def test_unknown_length_unit(good_csv: Path) -> None:
    edit(good_csv, "Length Units,Millimeters", "Length Units,Inches")
    with pytest.raises(MotiveCSVError, match=r"unknown 'Length Units' 'Inches'; expected Meters"):
        read_motive_csv(good_csv)


@pytest.mark.parametrize("cell", ["abc", "NULL", "#N/A", "NA"])
def test_non_numeric_cell(good_csv: Path, cell: str) -> None:
    """Only empty cells and NaN are missing samples; null spellings such as NULL are not guessed at."""
    rows = raw_rows(good_csv)
    rows[9][4] = cell  # third data row, Rotation Z
    with good_csv.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\r\n").writerows(rows)
    with pytest.raises(
        MotiveCSVError, match=rf"line 10, column 5: found '{cell}'; expected a number or an empty cell"
    ):
        read_motive_csv(good_csv)


@pytest.mark.parametrize("cell", ["", "NaN", "nan"])
def test_empty_and_nan_cells_are_missing_samples(good_csv: Path, cell: str) -> None:
    before = read_motive_csv(good_csv).bodies["b"]
    assert before.valid[2]
    rows = raw_rows(good_csv)
    rows[9][4] = cell
    with good_csv.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\r\n").writerows(rows)
    after = read_motive_csv(good_csv)
    body = after.bodies["b"]
    assert not body.valid[2] and np.isnan(body.pose[2]).all()
    np.testing.assert_array_equal(np.delete(body.valid, 2), np.delete(before.valid, 2))
    assert any("some pose cells empty" in w for w in after.warnings)


def test_non_integer_frame(good_csv: Path) -> None:
    rows = raw_rows(good_csv)
    rows[8][0] = "1.5"
    with good_csv.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\r\n").writerows(rows)
    with pytest.raises(
        MotiveCSVError, match=r"line 9, column 1: found '1\.5'; expected an integer frame number"
    ):
        read_motive_csv(good_csv)


def test_missing_frame_column(good_csv: Path) -> None:
    edit(good_csv, "Frame,Time (Seconds)", "Index,Time (Seconds)")
    with pytest.raises(
        MotiveCSVError,
        match=r"line 7: the column header row starts with .*expected the first "
        r"column to be 'Frame'",
    ):
        read_motive_csv(good_csv)


def test_frames_not_increasing(good_csv: Path) -> None:
    rows = raw_rows(good_csv)
    rows[10][0] = "1"
    with good_csv.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\r\n").writerows(rows)
    with pytest.raises(MotiveCSVError, match=r"line 11: Frame 1 follows 2; expected increasing"):
        read_motive_csv(good_csv)


def test_time_disagrees_with_rate(good_csv: Path) -> None:
    edit(
        good_csv,
        "Capture Frame Rate,120.000000,Export Frame Rate,120.000000",
        "Capture Frame Rate,100.000000,Export Frame Rate,100.000000",
    )
    with pytest.raises(
        MotiveCSVError,
        match=r"line 9: Time 0\.008333 s disagrees with Frame 1 at the export rate "
        r"100 Hz",
    ):
        read_motive_csv(good_csv)


def test_bad_rate_value(good_csv: Path) -> None:
    edit(good_csv, "Export Frame Rate,120.000000", "Export Frame Rate,fast")
    with pytest.raises(MotiveCSVError, match=r"'Export Frame Rate' is 'fast'; expected a frame rate"):
        read_motive_csv(good_csv)


def test_non_unit_quaternion(good_csv: Path) -> None:
    rows = raw_rows(good_csv)
    rows[7][2:6] = ["0", "0", "0", "0.5"]
    with good_csv.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\r\n").writerows(rows)
    with pytest.raises(
        MotiveCSVError, match=r"line 8: rigid body 'b' quaternion has norm 0\.5; expected a unit"
    ):
        read_motive_csv(good_csv)


def test_bodies_in_threads_as_one_by_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Bodies turned into tracks in a thread pool give what one thread gives; the first bad body
    in the file's order is the one reported, whichever thread finished first."""
    from softpipe.sources import motive

    bodies = {name: make_body(name, n=80, seed=s) for s, name in enumerate("abcde", start=5)}
    path = write_motive_csv(tmp_path / "t.csv", bodies, length_unit="cm")
    pooled = read_motive_csv(path)
    monkeypatch.setattr(motive, "_BODY_THREADS", 1)
    single = read_motive_csv(path)
    for name, body in bodies.items():
        np.testing.assert_array_equal(pooled.bodies[name].pose, single.bodies[name].pose)
        np.testing.assert_array_equal(pooled.bodies[name].valid, body.valid)
        np.testing.assert_allclose(
            pooled.bodies[name].pose[body.valid, :3], body.pose[body.valid, :3], atol=1e-8
        )
        np.testing.assert_array_equal(
            pooled.bodies[name].mean_marker_error_m, single.bodies[name].mean_marker_error_m
        )
    monkeypatch.undo()
    rows = raw_rows(path)
    rot = {rows[3][j]: j for j in range(2, len(rows[3])) if rows[5][j] == "Rotation" and rows[6][j] == "X"}
    rows[7 + 2][rot["e"] : rot["e"] + 4] = ["0", "0", "0", "0.5"]  # the last body, early
    rows[7 + 60][rot["b"] : rot["b"] + 4] = ["0", "0", "0", "2"]  # the second body, late
    with path.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\r\n").writerows(rows)
    with pytest.raises(
        MotiveCSVError, match=r"line 68: rigid body 'b' quaternion has norm 2; expected a unit"
    ):
        read_motive_csv(path)


def test_infinite_cell(good_csv: Path) -> None:
    rows = raw_rows(good_csv)
    rows[9][7] = "inf"  # a position cell of the first body, third data row
    with good_csv.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\r\n").writerows(rows)
    with pytest.raises(
        MotiveCSVError, match=r"line 10: rigid body '\w+' holds a non-finite value; expected finite"
    ):
        read_motive_csv(good_csv)


def test_partly_empty_pose_rows_untracked_with_warning(good_csv: Path) -> None:
    rows = raw_rows(good_csv)
    body = rows[3][2]
    rows[8][2] = ""  # one rotation cell of the first body, second data row
    rows[11][2:9] = [""] * 7  # a whole pose of it, fifth data row: occluded, no warning for it
    with good_csv.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\r\n").writerows(rows)
    track = read_motive_csv(good_csv).bodies[body]
    assert not track.valid[1] and not track.valid[4] and track.valid[[0, 2, 3]].all()
    assert np.isnan(track.pose[[1, 4]]).all()
    warnings = read_motive_csv(good_csv).warnings
    assert any(f"rigid body '{body}': 1 row(s) with some pose cells empty" in w for w in warnings)


def test_missing_rotation_column(good_csv: Path) -> None:
    edit(good_csv, "X,Y,Z,W,X,Y,Z", "X,Y,Z,Q,X,Y,Z")
    with pytest.raises(MotiveCSVError, match=r"Rigid Body 'b' lacks the columns \['Rotation W'\]"):
        read_motive_csv(good_csv)


def test_no_data_rows(good_csv: Path) -> None:
    lines = good_csv.read_bytes().split(b"\r\n")
    good_csv.write_bytes(b"\r\n".join(lines[:7]) + b"\r\n")
    with pytest.raises(MotiveCSVError, match=r"line 8: no data rows"):
        read_motive_csv(good_csv)


def test_writer_rejects_bad_arguments(tmp_path: Path) -> None:
    body = make_body("b")
    with pytest.raises(ArgumentError, match=r"length_unit: expected one of"):
        write_motive_csv(tmp_path / "a.csv", {"b": body}, length_unit="in")
    with pytest.raises(ArgumentError, match=r"rotation_type: expected Quaternion or one of"):
        write_motive_csv(tmp_path / "a.csv", {"b": body}, rotation_type="XYX")
    with pytest.raises(ArgumentError, match=r"t_ns\[1\] = .* off the 100 Hz frame grid"):
        write_motive_csv(tmp_path / "a.csv", {"b": body}, rate_hz=100.0)
    other = make_body("c", n=40)
    with pytest.raises(ArgumentError, match=r"track 'c': t_ns differs from track 'b'"):
        write_motive_csv(tmp_path / "a.csv", {"b": body, "c": other})
    with pytest.raises(ArgumentError, match=r"bodies: nothing to write"):
        write_motive_csv(tmp_path / "a.csv", {})
    assert not (tmp_path / "a.csv").exists()


# ------------------------------------------------------------------------------ data model


def test_body_track_normalises_and_blanks_invalid() -> None:
    t = np.arange(3, dtype=np.int64)
    pose = np.array([[1, 2, 3, -1, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0], [1, 1, 1, 0, 0, 0, 1]], dtype=float)
    b = BodyTrack("b", t, pose, np.array([True, False, True]))
    np.testing.assert_array_equal(b.pose[0], [1, 2, 3, 1, 0, 0, 0])  # qw >= 0
    assert np.isnan(b.pose[1]).all()  # never zeros for an invalid sample
    assert b.gap_fraction == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="read-only"):
        b.pose[0, 0] = 5.0


def test_body_track_rejects_bad_input() -> None:
    t = np.arange(2, dtype=np.int64)
    good = np.tile([0.0, 0, 0, 1, 0, 0, 0], (2, 1))
    with pytest.raises(ArgumentError, match=r"pose must have shape \(2, 7\), found \(2, 6\)"):
        BodyTrack("b", t, good[:, :6])
    with pytest.raises(ArgumentError, match=r"sample 1 is marked valid but holds non-finite values"):
        BodyTrack("b", t, np.array([good[0], [np.nan] * 7]), np.array([True, True]))
    with pytest.raises(ArgumentError, match=r"quaternions must be unit length"):
        BodyTrack("b", t, good * np.array([1, 1, 1, 2, 1, 1, 1]))
    with pytest.raises(ArgumentError, match=r"t_ns must be integer nanoseconds"):
        BodyTrack("b", t.astype(float), good)
    with pytest.raises(ArgumentError, match=r"kind must be one of"):
        BodyTrack("b", t, good, kind="skeleton")  # type: ignore[arg-type]
    with pytest.raises(ArgumentError, match=r"position must have shape \(2, 3\)"):
        MarkerTrack("m", t, good)


def test_huge_page_advice_is_off_during_a_read_and_restored_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """numpy's MADV_HUGEPAGE advice: off while the reader runs, as it was afterwards (also on an error)."""
    from softpipe.sources import motive

    toggle = getattr(getattr(np, "_core", np).multiarray, "_set_madvise_hugepage", None)
    if toggle is None:
        pytest.skip("this numpy has no _set_madvise_hugepage")
    path = write_motive_csv(tmp_path / "t.csv", {"a": make_body("a", seed=1)}, length_unit="mm")
    seen: list[bool] = []
    inner = motive._read_motive_csv

    def spy(p: Path) -> MocapData:
        state = toggle(False)  # returns the state it replaces
        toggle(state)
        seen.append(state)
        return inner(p)

    monkeypatch.setattr(motive, "_read_motive_csv", spy)
    before = toggle(True)
    try:
        read_motive_csv(path)
        assert seen == [False]
        assert toggle(True) is True
        with pytest.raises(MotiveCSVError, match="file not found"):
            read_motive_csv(tmp_path / "missing.csv")
        assert seen == [False, False]
        assert toggle(True) is True
    finally:
        toggle(before)
