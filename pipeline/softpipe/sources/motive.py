"""OptiTrack Motive "Export Tracking Data" CSV files (format versions 1.2x): reader and writer.

Layout of a 1.2x export (docs/mocap-formats.md has the details and the list of assumptions)::

    line 1   Format Version,1.23,Take Name,...,Export Frame Rate,360.000000,...   key/value header
    line 2   (empty, or only commas after a spreadsheet re-save)
    line 3   [,Type]   asset type per column: Rigid Body, Rigid Body Marker, Marker, ...
    line 4   [,Name]   asset name per column
    line 5   [,ID]     asset id per column
    line 6   ,,        quantity per column: Rotation, Position, Mean Marker Error, Marker Quality, ...
    line 7   Frame,Time (Seconds),X,Y,Z,W,...   axis per column
    line 8-  numbers; an empty cell is an untracked sample

The numeric block is parsed by ``pyarrow.csv`` (multi-threaded C++); Python only touches the
seven header lines. Sample times come from the frame numbers and the export frame rate, not
from the Time column (Motive 3 rounds it to milliseconds). Lengths are converted to metres;
poses stay in the Motive world W (Y-up by default). Euler angles are converted with the
convention checked against a real export: Motive's ``XYZ`` is the intrinsic rotation
``R = Rx(x) Ry(y) Rz(z)`` (scipy ``"XYZ"``), angles in degrees.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import re
import warnings as pywarnings
from collections.abc import Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError, MotiveCSVError
from softpipe.sources.mocap import BodyTrack, MarkerKind, MarkerTrack, MocapData
from softpipe.sources.tables import atomic_path

__all__ = ["EULER_ORDERS", "LENGTH_UNITS", "read_motive_csv", "write_motive_csv"]

#: Motive "Rotation Type" values meaning Euler angles (degrees); the order names the axes of
#: the intrinsic rotation sequence, first to last.
EULER_ORDERS: tuple[str, ...] = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")

#: Motive "Length Units" header values -> (short unit, metres per unit).
LENGTH_UNITS: dict[str, tuple[str, float]] = {
    "meters": ("m", 1.0),
    "centimeters": ("cm", 0.01),
    "millimeters": ("mm", 0.001),
}
_SHORT_UNITS = {short: (short, scale) for short, scale in LENGTH_UNITS.values()}
_UNIT_WORDS = {short: word.capitalize() for word, (short, _) in LENGTH_UNITS.items()}

_KNOWN_VERSIONS = ("1.2", "1.21", "1.22", "1.23", "1.24")
_HEADER_SCAN_LINES = 24
_RIGID_BODY = "Rigid Body"
_RB_MARKER = "Rigid Body Marker"
_MARKER = "Marker"
_ERROR_QUANTITIES = ("Mean Marker Error", "Error Per Marker")
# AM/PM markers in the languages Windows writes them in (Motive uses the system locale);
# keys are lower-cased with spaces and dots removed.
_AM = {"am", "de", "vorm", "上午", "午前", "오전", "πμ", "fm", "ap", "sa"}
_PM = {"pm", "du", "nachm", "下午", "午後", "오후", "μμ", "em", "ip", "ch"}


@dataclass
class _Asset:
    kind: str  # Motive type string
    name: str
    asset_id: str
    columns: dict[tuple[str, str], int]  # (quantity, axis) -> column index


def _err(path: Path, where: str, msg: str) -> MotiveCSVError:
    return MotiveCSVError(f"{path}{':' + where if where else ''}: {msg}")


def _read_head(path: Path) -> tuple[list[list[str]], list[int], list[int], str, bytes]:
    """The first rows as CSV cells, the 1-based line each row ends on, the byte offset after each
    line, the text encoding and the raw bytes of those lines. Rows and lines differ only when a
    quoted cell (Take Notes) holds line breaks."""
    raw = bytearray()
    offsets: list[int] = []
    with path.open("rb") as fh:
        for _ in range(_HEADER_SCAN_LINES):
            line = fh.readline()
            if not line:
                break
            raw += line
            offsets.append(len(raw))
    encoding = "utf-8-sig"
    try:
        text = bytes(raw).decode(encoding)
    except UnicodeDecodeError:
        # Motive on Windows may write names in the ANSI code page.
        encoding = "cp1252"
        text = bytes(raw).decode(encoding, errors="replace")
    reader = csv.reader(io.StringIO(text, newline=""))
    rows: list[list[str]] = []
    row_end: list[int] = []
    for r in reader:
        rows.append([c.strip() for c in r])
        row_end.append(reader.line_num)
    return rows, row_end, offsets, encoding, bytes(raw)


def _legacy_version(rows: list[list[str]]) -> str | None:
    for r in rows[:_HEADER_SCAN_LINES]:
        if len(r) >= 3 and r[0].lower() == "info" and r[1].lower() == "version":
            return r[2]
    if rows and rows[0] and rows[0][0].lower() == "comment":
        return "unknown"
    return None


def _legacy_version_full(path: Path) -> str | None:
    # The row-typed format opens with dozens of comment rows; its version row comes after them.
    with path.open("r", encoding="utf-8", errors="replace", newline="") as fh:
        for i, r in enumerate(csv.reader(fh)):
            if i > 400:
                break
            if len(r) >= 3 and r[0].strip().lower() == "info" and r[1].strip().lower() == "version":
                return r[2].strip()
    return None


def _parse_rate(path: Path, header: Mapping[str, str], key: str) -> float | None:
    if key not in header or header[key] == "":
        return None
    try:
        rate = float(header[key])
    except ValueError:
        raise _err(path, "line 1", f"'{key}' is {header[key]!r}; expected a frame rate in Hz") from None
    if not math.isfinite(rate) or rate <= 0:
        raise _err(path, "line 1", f"'{key}' is {header[key]!r}; expected a positive frame rate in Hz")
    return rate


def parse_start_time(text: str) -> str | None:
    """Motive's ``Capture Start Time`` (``2023-11-28 10.27.58.765 DU.``) as ISO 8601 local time.

    The AM/PM marker follows the recording PC's locale (English ``AM``/``PM``, Hungarian
    ``DE.``/``DU.``, German ``vorm.``/``nachm.``, Chinese, Japanese, Korean, Greek, ...); no marker
    means a 24-hour clock. Returns None when the text does not have that shape.
    """
    m = re.fullmatch(
        r"(\d{4})-(\d{2})-(\d{2})[ T](\d{1,2})[.:](\d{2})[.:](\d{2})(?:[.,](\d{1,9}))?\s*(.*)", text.strip()
    )
    if m is None:
        return None
    year, month, day, hour, minute, second = (int(m.group(i)) for i in range(1, 7))
    frac = m.group(7) or ""
    marker = re.sub(r"[\s.]", "", m.group(8)).lower()
    if marker:
        if not 1 <= hour <= 12:
            return None
        if marker in _AM:
            hour = 0 if hour == 12 else hour
        elif marker in _PM:
            hour = 12 if hour == 12 else hour + 12
        else:
            return None
    try:
        stamp = datetime(year, month, day, hour, minute, second)
    except ValueError:
        return None
    return stamp.isoformat() + (f".{frac}" if frac else "")


def _find_axis_row(path: Path, rows: list[list[str]]) -> int:
    for i, r in enumerate(rows):
        if r and r[0] == "Frame":
            return i
    for i, r in enumerate(rows[1:], start=1):
        if any(c.startswith("Time") for c in r[:3]):
            raise _err(
                path,
                f"line {i + 1}",
                f"the column header row starts with {r[:2]}; expected the first column to be 'Frame'",
            )
    raise _err(
        path,
        "",
        f"no 'Frame,Time (Seconds),...' column header row in the first {len(rows)} lines; "
        "expected a Motive 1.2x tracking-data export",
    )


def _collect_assets(path: Path, table_rows: list[list[str]], line0: int, warnings: list[str]) -> list[_Asset]:
    types, names, ids, quantities, axes = table_rows
    assets: dict[tuple[str, str, str], _Asset] = {}
    ignored: dict[str, int] = {}
    for j in range(2, len(axes)):
        kind, name, asset_id, quantity, axis = types[j], names[j], ids[j], quantities[j], axes[j]
        if not (kind or name or quantity or axis):
            continue  # empty trailing column (spreadsheet re-save)
        if kind not in (_RIGID_BODY, _RB_MARKER, _MARKER):
            label = kind or f"untyped column '{axis or quantity}'"
            ignored[label] = ignored.get(label, 0) + 1
            continue
        if not name:
            raise _err(
                path,
                f"line {line0 + 2}, column {j + 1}",
                f"{kind} column has an empty name; expected the asset name",
            )
        key = (kind, name, asset_id)
        asset = assets.setdefault(key, _Asset(kind, name, asset_id, {}))
        slot = (quantity, axis)
        if slot in asset.columns:
            raise _err(
                path,
                f"line {line0 + 5}, column {j + 1}",
                f"{kind} '{name}' has two '{quantity} {axis}' columns; expected one",
            )
        asset.columns[slot] = j
    for label, n in ignored.items():
        warnings.append(f"ignored {n} column(s) of type {label!r} (only rigid bodies and markers are read)")
    # Two assets with one name (different IDs) would collide in the name-keyed result.
    seen: dict[tuple[str, str], int] = {}
    for a in assets.values():
        seen[(a.kind, a.name)] = seen.get((a.kind, a.name), 0) + 1
    for (kind, name), n in seen.items():
        if n > 1:
            raise _err(
                path,
                f"line {line0 + 2}",
                f"{n} {kind} assets are named '{name}' (different IDs); expected unique names",
            )
    return list(assets.values())


def _rotation_type(path: Path, header: Mapping[str, str], rigid: list[_Asset], warnings: list[str]) -> str:
    declared = header.get("Rotation Type", "")
    if declared:
        if declared.lower() == "quaternion":
            return "Quaternion"
        if declared.upper() in EULER_ORDERS:
            return declared.upper()
        raise _err(
            path,
            "line 1",
            f"unknown 'Rotation Type' {declared!r}; expected Quaternion or one of {', '.join(EULER_ORDERS)}",
        )
    if not rigid:
        return "Quaternion"
    has_w = any(("Rotation", "W") in a.columns for a in rigid)
    if has_w:
        warnings.append(
            "no 'Rotation Type' in the header; four rotation columns (X, Y, Z, W) read as a quaternion"
        )
        return "Quaternion"
    warnings.append(
        "no 'Rotation Type' in the header; three rotation columns read as Euler angles in "
        "degrees with Motive's default order XYZ (intrinsic, R = Rx Ry Rz)"
    )
    return "XYZ"


def _column_lists(path: Path, assets: list[_Asset], rotation_type: str, line0: int) -> None:
    """Check every asset has the columns its type needs (raises MotiveCSVError)."""
    rot_axes = ("X", "Y", "Z", "W") if rotation_type == "Quaternion" else ("X", "Y", "Z")
    for a in assets:
        missing = [f"Position {ax}" for ax in "XYZ" if ("Position", ax) not in a.columns]
        if a.kind == _RIGID_BODY:
            missing += [f"Rotation {ax}" for ax in rot_axes if ("Rotation", ax) not in a.columns]
            if rotation_type != "Quaternion" and ("Rotation", "W") in a.columns:
                raise _err(
                    path,
                    f"lines {line0 + 4}-{line0 + 5}",
                    f"rigid body '{a.name}' has a 'Rotation W' "
                    f"column but 'Rotation Type' is {rotation_type}; expected three Euler columns",
                )
        if missing:
            raise _err(
                path,
                f"lines {line0 + 4}-{line0 + 5}",
                f"{a.kind} '{a.name}' lacks the columns "
                f"{missing}; found {sorted(f'{q} {x}'.strip() for q, x in a.columns)}",
            )


def _locate_line(
    path: Path,
    encoding: str,
    first_data_line: int,
    predicate_text: str | None,
    column: int | None,
    first_bad_value: str | None,
) -> int | None:
    """Physical line number (1-based) of a bad data row, found by rescanning the file (error path only)."""
    with path.open("r", encoding=encoding, errors="replace", newline="") as fh:
        reader = csv.reader(fh)
        for row in reader:
            lineno = reader.line_num  # physical line, also after a multi-line quoted header cell
            if lineno < first_data_line:
                continue
            if predicate_text is not None and ",".join(row) == predicate_text:
                return lineno
            if column is not None and first_bad_value is not None and len(row) > column:
                if row[column].strip() == first_bad_value:
                    return lineno
    return None


def _memory_pool() -> pa.MemoryPool:
    """The pool for the parsed block: jemalloc where pyarrow has it, else the system allocator.

    Not pyarrow's default (mimalloc in its Linux wheels): in a fresh process, as ``softpipe
    ingest`` runs, the first parse of the 165 MB benchmark file took 0.35-1.12 s with mimalloc
    (median of 8 fresh processes 0.72 s) against 0.36-0.43 s with jemalloc and 0.35-0.42 s with
    the system allocator; warm, all three take 0.33 s.
    """
    if "jemalloc" in pa.supported_memory_backends():  # not in every build (e.g. Windows wheels)
        return pa.jemalloc_memory_pool()
    return pa.system_memory_pool()


#: The cells read as a missing sample: Motive leaves an occluded sample's cells empty, and other
#: writers put NaN there. Not pyarrow's default list (17 spellings, "NULL", "#N/A", "NA" among them),
#: which every numeric cell is checked against: with it the benchmark file's bare parse took
#: 0.311 s against 0.285-0.290 s (best of 7), and a cell such as "NULL" in a number column is
#: then refused by name rather than read as an occlusion.
NULL_CELLS = ["", "NaN", "nan", "-NaN", "-nan"]


def _read_block(
    path: Path,
    offset: int,
    width: int,
    include: list[int],
    frame_col: int,
    time_col: int,
    encoding: str,
    first_data_line: int,
    quoted: bool = True,
) -> pa.Table:
    """The numeric block from byte ``offset`` on, as a table of columns ``c<j>`` (j: 0-based file column).

    Only the Frame (int64), Time and ``include`` (float64) columns are converted; empty cells are
    nulls. ``quoted=False`` says the header rows hold no quote character: the block is then first
    tokenised without quote handling (about a tenth cheaper), and parsed again with it when that
    fails, so a quoted cell anywhere still gives the same table or the same error.
    """
    names = [f"c{j}" for j in range(width)]
    types: dict[str, pa.DataType] = {names[j]: pa.float64() for j in include}
    types[names[frame_col]] = pa.int64()
    types[names[time_col]] = pa.float64()
    bad_rows: list[tuple[int, int, str]] = []

    def on_invalid(row: pacsv.InvalidRow) -> str:
        bad_rows.append((row.expected_columns, row.actual_columns, row.text))
        return "skip"

    # Column names given (no header row to read, no type inference: every converted column has its
    # type). Blocks of 1 MiB (pyarrow's default, kept explicit) were among the fastest on the benchmark
    # file on a loaded 2-core machine: 256 KiB took more wall time, 4 MiB about the same, 16 MiB more CPU.
    read_opts = pacsv.ReadOptions(
        column_names=names,
        encoding="utf8" if encoding.startswith("utf") else encoding,
        use_threads=True,
        block_size=1 << 20,
    )
    keep = [names[j] for j in [frame_col, time_col, *include]]
    conv_opts = pacsv.ConvertOptions(column_types=types, include_columns=keep, null_values=NULL_CELLS)
    table: pa.Table | None = None
    failure = ""
    # Without quote handling a quoted number cannot convert to a number and a quoted comma or line
    # break changes the row's field count: either way the attempt fails and is redone with quoting.
    for quote_char in [False, '"'] if not quoted else ['"']:
        bad_rows.clear()
        parse_opts = pacsv.ParseOptions(
            quote_char=quote_char, double_quote=quote_char is not False, invalid_row_handler=on_invalid
        )
        table, failure = None, ""
        with pa.memory_map(str(path)) as source:
            source.seek(offset)
            try:
                table = pacsv.read_csv(
                    source,
                    read_options=read_opts,
                    parse_options=parse_opts,
                    convert_options=conv_opts,
                    memory_pool=_memory_pool(),
                )
            except pa.ArrowInvalid as err:
                failure = str(err)
        if table is not None and not bad_rows:
            break
    if bad_rows:
        expected, actual, text = bad_rows[0]
        line = _locate_line(path, encoding, first_data_line, text, None, None)
        where = f"line {line}" if line else "data block"
        hint = " (truncated file?)" if actual < expected else ""
        raise _err(path, where, f"row has {actual} fields, expected {expected}{hint}: {text[:80]!r}")
    if table is None and "Empty CSV" in failure:
        raise _err(
            path,
            f"line {first_data_line}",
            "no data rows after the column header; expected one row per frame",
        )
    if table is None:
        m = re.search(r"column #(\d+).*invalid value '([^']*)'", failure)
        if m is None:
            raise _err(path, "data block", f"numeric block cannot be parsed: {failure}")
        # pyarrow numbers columns as they are in the file (excluded columns count too).
        file_col = int(m.group(1))
        line = _locate_line(path, encoding, first_data_line, None, file_col, m.group(2))
        where = f"line {line}, column {file_col + 1}" if line else f"column {file_col + 1}"
        want = "an integer frame number" if file_col == frame_col else "a number or an empty cell"
        raise _err(path, where, f"found {m.group(2)!r}; expected {want}")
    return table


def _col(table: pa.Table, j: int) -> NDArray[np.float64]:
    # to_numpy turns nulls (empty cells) of float columns into NaN.
    return np.asarray(table.column(f"c{j}").to_numpy(), dtype=np.float64)


def _all_finite(columns: list[NDArray[np.float64]]) -> NDArray[np.bool_]:
    """(N,) True where every one of the (N,) columns is finite (an empty cell is NaN)."""
    ok = np.isfinite(columns[0])
    for values in columns[1:]:
        ok &= np.isfinite(values)
    return ok


def _fill(out: NDArray[np.float64], column: pa.ChunkedArray, scale: float | None = None) -> None:
    """Copy a float64 column's values into ``out`` (N,), times ``scale`` when given.

    The values under empty cells are whatever pyarrow's buffers hold: callers mask them. Copying
    from zero-copy views of each chunk's buffer writes every value once (then scales it in place);
    ``to_numpy`` would first build a NaN-filled array of its own.
    """
    views = [
        np.frombuffer(chunk.buffers()[1], dtype=np.float64, count=len(chunk), offset=chunk.offset * 8)
        for chunk in column.chunks
    ]
    # One copy call over every chunk (a 1 MiB parse block holds a few thousand rows, so a long take
    # has hundreds of chunks): 0.4-0.55 ms a benchmark column against 0.6-0.7 ms chunk by chunk.
    np.concatenate(views, out=out)
    if scale is not None:
        np.multiply(out, scale, out=out)


def _filled_rows(columns: list[pa.ChunkedArray]) -> tuple[NDArray[np.bool_] | None, int]:
    """Rows with every cell of ``columns`` filled (None: all of them), and rows with some but not all.

    Computed on pyarrow's validity bitmaps (eight rows a byte) rather than on unpacked masks.
    """
    with_nulls = [col for col in columns if col.null_count]
    if not with_nulls:
        return None, 0
    valid = [col.is_valid() for col in with_nulls]
    every = valid[0]
    for v in valid[1:]:
        every = pc.and_(every, v)
    filled = int(pc.sum(every).as_py() or 0)
    if len(with_nulls) < len(columns):  # a column without empty cells fills every row
        partial = len(every) - filled
    else:
        some = valid[0]
        for v in valid[1:]:
            some = pc.or_(some, v)
        partial = int(pc.sum(some).as_py() or 0) - filled
    return np.asarray(every.to_numpy(zero_copy_only=False), dtype=np.bool_), partial


class _PoseBlock(NamedTuple):
    pose: NDArray[np.float64]  # (N, 7) metres and unit quaternions with qw >= 0, NaN rows where untracked
    present: NDArray[np.bool_]  # (N,) rows with every pose cell filled
    partial: int  # rows with some but not all pose cells filled (untracked)
    bad_row: int | None  # first present row with a non-unit quaternion or a non-finite cell
    bad_norm: float  # |q| of that row (NaN when a cell is not finite)


def _rigid_pose(table: pa.Table, asset: _Asset, rotation_type: str, scale: float) -> _PoseBlock:
    """The pose block of one rigid body, with what is needed to report its bad rows.

    Positions are scaled to metres; quaternions are divided by ``+-|q|`` (unit length, ``qw >= 0``)
    after |q| is checked to be within 1e-3 of 1; rows with an empty pose cell are NaN. For Euler
    exports the rotation part is NaN here and left to the caller.

    The block is built as the transpose of a (7, N) array, one contiguous row per quantity: each
    column of the file is then one sequential copy, and the check and normalisation run on whole
    contiguous rows (an (N, 7) row-major block needs strided writes and row-wise reductions: about
    twice the time on the benchmark file). Row-wise checks of this kind are no library call.
    """
    quaternion = rotation_type == "Quaternion"
    names = [f"c{asset.columns[('Position', ax)]}" for ax in "XYZ"]
    names += [f"c{asset.columns[('Rotation', ax)]}" for ax in ("WXYZ" if quaternion else rotation_type)]
    columns = [table.column(name) for name in names]
    n = table.num_rows
    rows = np.empty((7, n))
    for c, column in enumerate(columns):
        _fill(rows[c], column, scale if c < 3 else None)
    if not quaternion:
        rows[6] = 0.0  # Euler angles are checked in rows 3-5 with the positions, then blanked
    present, partial = _filled_rows(columns)
    if present is None:
        present = np.ones(n, dtype=np.bool_)
    else:
        rows[:, ~present] = np.nan
    with np.errstate(invalid="ignore", over="ignore"):
        # NaN exactly where a cell of the row is inf or NaN (or the row is empty), else 0.
        nonfinite = np.add.reduce(rows, axis=0)
        nonfinite *= 0.0
    if quaternion:
        quat = rows[3:]
        check = np.einsum("ij,ij->j", quat, quat)
        np.sqrt(check, out=check)
        np.copysign(check, quat[0], out=check)  # divide by -|q| where qw < 0: qw >= 0 afterwards
        with np.errstate(invalid="ignore", divide="ignore"):  # empty rows are NaN already
            np.divide(quat, check, out=quat)
        np.abs(check, out=check)
        check -= 1.0  # |q| - 1
        check += nonfinite
    else:
        rows[3:] = np.nan
        check = nonfinite
    with np.errstate(invalid="ignore"):
        off = ~(np.abs(check) <= 1e-3)  # also True where check is NaN
    off &= present
    bad_row, bad_norm = None, math.nan
    if np.any(off):
        bad_row = int(np.flatnonzero(off)[0])
        bad_norm = float(check[bad_row] + 1.0) if quaternion else math.nan
    return _PoseBlock(rows.T, present, partial, bad_row, bad_norm)


def _mean_marker_error(table: pa.Table, asset: _Asset, scale: float) -> NDArray[np.float64] | None:
    """The body's mean marker error column in metres (None: not exported, or empty throughout)."""
    col = next((asset.columns[(q, "")] for q in _ERROR_QUANTITIES if (q, "") in asset.columns), None)
    if col is None:
        return None
    err = _col(table, col)
    if not np.any(np.isfinite(err)):
        return None
    return np.multiply(err, scale, out=err) if err.flags.writeable else err * scale


#: Threads that turn the parsed columns into the rigid bodies' blocks. numpy releases the GIL in
#: the copies and ufuncs that do it, so on the benchmark file (5 bodies, 400,000 rows, 2 cores) two
#: threads took the whole read from 0.45 to 0.40 s (best of 7), where the parse alone takes 0.31.
_BODY_THREADS = 2


def _body_blocks(
    table: pa.Table, rigid: list[_Asset], rotation_type: str, scale: float
) -> list[tuple[_Asset, _PoseBlock, NDArray[np.float64] | None]]:
    """Each rigid body's pose block and mean marker error, in the order of ``rigid``."""

    def one(asset: _Asset) -> tuple[_Asset, _PoseBlock, NDArray[np.float64] | None]:
        return asset, _rigid_pose(table, asset, rotation_type, scale), _mean_marker_error(table, asset, scale)

    if len(rigid) < 2:
        return [one(x) for x in rigid]
    with ThreadPoolExecutor(min(_BODY_THREADS, len(rigid)), thread_name_prefix="motive") as pool:
        return list(pool.map(one, rigid))


def _infer_unit_from_table(
    table: pa.Table, assets: list[_Asset], rigid_names: set[str]
) -> tuple[str, float, str]:
    """:func:`_infer_unit` on the (N, 3) file-unit positions of every asset in ``table``."""
    positions: list[NDArray[np.float64]] = []
    owned: dict[str, list[NDArray[np.float64]]] = {}
    for x in assets:
        pos = np.column_stack([_col(table, x.columns[("Position", ax)]) for ax in "XYZ"])
        positions.append(pos)
        owner = _body_prefix(x.name, x.kind, rigid_names) if x.kind != _RIGID_BODY else None
        if owner is not None:
            owned.setdefault(owner, []).append(pos)
    groups = [np.stack(v, axis=1) for v in owned.values() if len(v) > 1]
    return _infer_unit(groups, positions)


def _infer_unit(
    rigid_markers: list[NDArray[np.float64]], positions: list[NDArray[np.float64]]
) -> tuple[str, float, str]:
    """Guess the length unit of an export whose header does not declare it.

    Two physical scales decide: the closest pair of markers on one rigid body (markers are at
    least a marker diameter apart and rarely more than a few centimetres from their nearest
    neighbour: ~3 cm) and the size of the capture volume (~2 m from the origin). The unit whose
    metres put both closest to those scales (in log10) wins.
    """
    nn: list[float] = []
    for m in rigid_markers:  # (N, k, 3) positions of one body's k markers
        d = np.linalg.norm(m[:, :, None, :] - m[:, None, :, :], axis=-1)
        k = m.shape[1]
        d[:, np.arange(k), np.arange(k)] = np.nan
        with np.errstate(all="ignore"):
            closest = np.nanmedian(np.nanmin(d, axis=2), axis=0) if k > 1 else np.full(1, np.nan)
        if np.any(np.isfinite(closest)):
            nn.append(float(np.nanmin(closest)))
    stacked = np.concatenate([p.reshape(-1, 3) for p in positions]) if positions else np.zeros((0, 3))
    radius = np.linalg.norm(stacked, axis=1)
    radius = radius[np.isfinite(radius)]
    extent = float(np.percentile(radius, 95)) if radius.size else math.nan
    scores = {}
    for short, scale in _SHORT_UNITS.values():
        score = 0.0
        if nn and min(nn) > 0:
            score += abs(math.log10(min(nn) * scale / 0.03))
        if math.isfinite(extent) and extent > 0:
            score += abs(math.log10(extent * scale / 2.0))
        scores[short] = score
    if not nn and not (math.isfinite(extent) and extent > 0):
        return "m", 1.0, "no positions to infer the length unit from; assumed metres"
    best = min(scores, key=lambda u: scores[u])
    facts = []
    if nn:
        facts.append(f"closest rigid-body marker pair {min(nn):.4g}")
    if math.isfinite(extent):
        facts.append(f"95th-percentile distance from the origin {extent:.4g}")
    return (
        best,
        _SHORT_UNITS[best][1],
        (f"no 'Length Units' in the header; inferred '{best}' from the data ({', '.join(facts)} file units)"),
    )


def _body_prefix(name: str, kind: str, rigid_names: set[str]) -> str | None:
    if ":" in name:
        head = name.rsplit(":", 1)[0]
        return head if head in rigid_names else None
    if kind == _RB_MARKER and "_" in name:
        head = name.rsplit("_", 1)[0]
        return head if head in rigid_names else None
    return None


@contextlib.contextmanager
def _no_hugepage_advice() -> Iterator[None]:
    """numpy's MADV_HUGEPAGE advice for new arrays off inside the block (restored after it).

    With the advice, the kernel compacts memory to find 2 MiB pages when a large new array is
    first written (transparent huge pages in ``madvise`` mode, the usual default): on this 2-core
    machine the first read of a 400,000-row file took 1.6-2.3 s against 0.56 s without it, and
    later reads no less. numpy offers no public switch within a process (only the
    ``NUMPY_MADVISE_HUGEPAGE`` variable at import), hence its private one, where it exists.
    """
    toggle = getattr(getattr(np, "_core", np).multiarray, "_set_madvise_hugepage", None)
    if toggle is None:
        yield
        return
    before = toggle(False)
    try:
        yield
    finally:
        toggle(before)


def read_motive_csv(path: Path | str) -> MocapData:
    """Read a Motive 1.2x "Export Tracking Data" CSV into SI units.

    Returns rigid-body pose tracks (``bodies``, T_W_B in metres, quaternion qw >= 0, NaN where
    untracked) and marker position tracks (``markers``: rigid-body markers and reconstructed
    markers, metres). ``t_ns = round(frame * 1e9 / export rate)``: sample times come from the
    frame numbers, the Time column is only checked against them (to 0.5 ms, as Motive 3 rounds it
    to milliseconds). Raises :class:`MotiveCSVError` naming the file, line and what was found for
    anything that is not a readable 1.2x export, including legacy row-typed 1.1 exports and
    exports with nothing to track.
    """
    with _no_hugepage_advice():
        return _read_motive_csv(Path(path))


def _read_motive_csv(path: Path) -> MocapData:
    if not path.is_file():
        raise _err(path, "", "file not found; expected a Motive CSV export")
    rows, row_end, offsets, encoding, head_bytes = _read_head(path)
    if not rows or not any(rows[0]):
        raise _err(path, "line 1", "file is empty; expected a Motive CSV export")
    legacy = _legacy_version(rows)
    if legacy is not None:
        version = _legacy_version_full(path) or legacy
        raise _err(
            path,
            "line 1",
            f"legacy row-typed OptiTrack CSV ('info,version,{version}' rows, format "
            f"{version}); expected a Motive 1.2x 'Format Version' export: re-export the take from "
            "Motive 2 or 3",
        )
    first = rows[0]
    if first[0] != "Format Version":
        raise _err(
            path,
            "line 1",
            f"starts with {first[0][:40]!r}; expected 'Format Version' (a Motive tracking-data CSV export)",
        )
    header = {k: v for k, v in zip(first[0::2], first[1::2], strict=False) if k}
    version = header.get("Format Version", "")
    try:
        major, minor = version.split(".")[:2]
        supported = int(major) == 1 and minor.startswith("2")
    except ValueError:
        supported = False
    if not supported:
        raise _err(path, "line 1", f"'Format Version' is {version!r}; expected 1.2x (1.2 to 1.24)")
    warnings: list[str] = []
    if version not in _KNOWN_VERSIONS:
        warnings.append(
            f"format version {version} is newer than the versions checked ({', '.join(_KNOWN_VERSIONS)})"
        )

    a = _find_axis_row(path, rows)
    axis_line = row_end[a]  # 1-based line of the 'Frame,Time (Seconds),...' row
    data_line = axis_line + 1  # 1-based line of the first data row
    if a < 5:
        raise _err(
            path,
            f"line {axis_line}",
            f"column header row is line {axis_line}; expected the Type, Name, ID and "
            "quantity rows above it (line 7 in a 1.2x export)",
        )
    table_rows = [list(r) for r in rows[a - 4 : a + 1]]
    first_data = rows[a + 1] if len(rows) > a + 1 else []
    width = max(max(len(r) for r in table_rows), len(first_data))
    for r in table_rows:
        r.extend([""] * (width - len(r)))
    line0 = row_end[a - 4]  # 1-based line number of the Type row
    labels = [r[1] for r in table_rows[:3]]
    if any(lab and lab != want for lab, want in zip(labels, ("Type", "Name", "ID"), strict=True)):
        raise _err(path, f"lines {line0}-{line0 + 2}", f"row labels are {labels}; expected Type, Name, ID")
    time_label = table_rows[4][1]
    if not time_label.startswith("Time"):
        raise _err(path, f"line {axis_line}, column 2", f"found {time_label!r}; expected 'Time (Seconds)'")

    assets = _collect_assets(path, table_rows, line0, warnings)
    if not assets:
        raise _err(
            path,
            f"line {line0}",
            "nothing to track: the export holds only Frame and Time columns "
            "(no rigid bodies or markers); expected at least one rigid body or marker (enable them "
            "in Motive's export dialog)",
        )
    rigid = [x for x in assets if x.kind == _RIGID_BODY]
    rotation_type = _rotation_type(path, header, rigid, warnings)
    _column_lists(path, assets, rotation_type, line0)

    capture_rate = _parse_rate(path, header, "Capture Frame Rate")
    export_rate = _parse_rate(path, header, "Export Frame Rate")

    include = sorted({j for x in assets for j in x.columns.values()})
    offset = offsets[axis_line - 1]
    # A quote in the column rows or the first data rows (a spreadsheet re-save) means the block needs
    # quote handling; the Take Notes cell of line 1 does not count.
    quoted = b'"' in head_bytes[offsets[line0 - 2] :]
    table = _read_block(path, offset, width, include, 0, 1, encoding, data_line, quoted)
    n = table.num_rows
    if n == 0:
        raise _err(
            path, f"line {data_line}", "no data rows after the column header; expected one row per frame"
        )
    total = header.get("Total Exported Frames", "")
    if total.isdigit() and int(total) != n:
        raise _err(
            path,
            "",
            f"holds {n} data rows but its header promises 'Total Exported Frames' {total}"
            f"{' (truncated file?)' if n < int(total) else ''}",
        )

    frame_arr = table.column("c0")
    if frame_arr.null_count:
        k = int(np.flatnonzero(np.asarray(frame_arr.is_null().to_numpy(zero_copy_only=False)))[0])
        raise _err(path, f"line {data_line + k}", "empty Frame cell; expected an integer frame number")
    frames = np.asarray(frame_arr.to_numpy(), dtype=np.int64)
    steps = np.diff(frames)
    if np.any(steps <= 0):
        k = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise _err(
            path,
            f"line {data_line + k}",
            f"Frame {frames[k]} follows {frames[k - 1]}; expected increasing frame numbers",
        )
    times = _col(table, 1)
    if export_rate is None:
        export_rate = capture_rate
        if export_rate is not None:
            warnings.append("no 'Export Frame Rate' in the header; used the capture frame rate")
    if export_rate is None:
        dt = np.diff(times) / np.diff(frames) if n > 1 else np.array([])
        if not dt.size or not np.all(np.isfinite(dt)) or np.median(dt) <= 0:
            raise _err(
                path,
                "line 1",
                "no frame rate in the header and none derivable from the Time column; "
                "expected 'Export Frame Rate'",
            )
        export_rate = float(1.0 / np.median(dt))
        warnings.append(f"no frame rate in the header; derived {export_rate:.6g} Hz from the Time column")
    frame_rate = export_rate  # the rate the Frame column counts at
    if np.all(np.isfinite(times)):
        # Motive 3 rounds Time to the millisecond, so two rows may disagree with the rate by up to
        # 1 ms; anything further off means the rate is wrong. Measured from the first row so that a
        # sub-range export (Time not starting at 0) is accepted.
        tolerance = 1.0e-3 + 1e-6

        def deviation(rate: float) -> NDArray[np.float64]:
            return np.asarray(np.abs((times - times[0]) - (frames - frames[0]) / rate))

        dev = deviation(export_rate)
        if dev.max(initial=0.0) > tolerance:
            if (
                capture_rate is not None
                and capture_rate != export_rate
                and deviation(capture_rate).max(initial=0.0) <= tolerance
            ):
                # A down-sampled export that kept the capture frame numbers (0, 4, 8, ... for 240 -> 60 Hz).
                frame_rate = capture_rate
                warnings.append(
                    f"the Frame column counts capture frames ({capture_rate:g} Hz) in a {export_rate:g} Hz "
                    "export; sample times are frame / capture rate"
                )
            else:
                k = int(np.flatnonzero(dev > tolerance)[0])
                raise _err(
                    path,
                    f"line {data_line + k}",
                    f"Time {times[k]:.6f} s disagrees with Frame {frames[k]} at the export rate "
                    f"{export_rate:g} Hz by {dev[k] * 1e3:.2f} ms (relative to the first row); expected at "
                    "most 1 ms (millisecond rounding)",
                )
    else:
        warnings.append("the Time column has empty cells; sample times come from the Frame column only")
    t_ns = np.rint(frames * (1e9 / frame_rate)).astype(np.int64)

    rigid_names = {x.name for x in rigid}
    declared_unit = header.get("Length Units", "")
    if declared_unit:
        if declared_unit.lower() not in LENGTH_UNITS:
            raise _err(
                path,
                "line 1",
                f"unknown 'Length Units' {declared_unit!r}; expected Meters, Centimeters or Millimeters",
            )
        unit, scale = LENGTH_UNITS[declared_unit.lower()]
        unit_source: Literal["header", "inferred"] = "header"
    else:
        unit, scale, note = _infer_unit_from_table(table, assets, rigid_names)
        warnings.append(note)
        unit_source = "inferred"

    bodies: dict[str, BodyTrack] = {}
    quaternion = rotation_type == "Quaternion"
    for x, block, mme in _body_blocks(table, rigid, rotation_type, scale):
        pose, present, partial, bad_row, bad_norm = block
        if partial:
            warnings.append(
                f"rigid body '{x.name}': {partial} row(s) with some pose cells empty treated as untracked"
            )
        if bad_row is not None:
            off_unit = math.isfinite(bad_norm)
            found = f"quaternion has norm {bad_norm:.6g}" if off_unit else "holds a non-finite value"
            want = "a unit quaternion" if off_unit else "finite numbers or empty cells"
            raise _err(path, f"line {data_line + bad_row}", f"rigid body '{x.name}' {found}; expected {want}")
        if not quaternion and np.any(present):
            angles = np.column_stack(
                [_col(table, x.columns[("Rotation", ax)])[present] for ax in rotation_type]
            )
            quat = Rotation.from_euler(rotation_type, angles, degrees=True).as_quat()[:, [3, 0, 1, 2]]
            quat *= np.where(quat[:, :1] < 0.0, -1.0, 1.0)
            pose[present, 3:] = quat
        bodies[x.name] = BodyTrack.from_checked(x.name, t_ns, pose, present, mean_marker_error_m=mme)
    markers: dict[str, MarkerTrack] = {}
    position_buf: NDArray[np.float64] | None = None  # reused like pose_buf
    for x in assets:
        if x.kind == _RIGID_BODY:
            continue
        kind: MarkerKind = "rigid_body_marker" if x.kind == _RB_MARKER else "marker"
        key = x.name if x.name not in markers else f"{x.name} ({kind})"
        pos_cols = [_col(table, x.columns[("Position", ax)]) for ax in "XYZ"]
        position = position_buf = np.empty((n, 3)) if position_buf is None else position_buf
        for c, values in enumerate(pos_cols):
            np.multiply(values, scale, out=position[:, c])
        quality_col = x.columns.get(("Marker Quality", ""))
        marker = MarkerTrack(
            name=x.name,
            t_ns=t_ns,
            position=position,
            valid=_all_finite(pos_cols),
            kind=kind,
            body=_body_prefix(x.name, x.kind, rigid_names),
            quality=_col(table, quality_col) if quality_col is not None else None,
        )
        if np.may_share_memory(marker.position, position):
            position_buf = None
        markers[key] = marker

    start_raw = header.get("Capture Start Time", "")
    start_time = parse_start_time(start_raw) if start_raw else None
    if start_raw and start_time is None:
        warnings.append(
            f"'Capture Start Time' {start_raw!r} not understood (unknown AM/PM marker or layout); "
            "start_time left empty"
        )
    space = header.get("Coordinate Space", "")
    if space and space.lower() != "global":
        warnings.append(f"'Coordinate Space' is {space!r}: marker positions are not in the world frame W")
    return MocapData(
        source=path,
        format="motive_csv",
        format_version=version,
        bodies=bodies,
        markers=markers,
        rate_hz=float(export_rate),
        capture_rate_hz=capture_rate,
        export_rate_hz=_parse_rate(path, header, "Export Frame Rate"),
        length_unit=unit,
        length_unit_source=unit_source,
        rotation_type=rotation_type,
        start_time=start_time,
        warnings=tuple(warnings),
        header=dict(header),
        frames=frames,
    )


# ------------------------------------------------------------------------------------------ writer


def _motive_time_text(start_time: datetime | str | None) -> str:
    if isinstance(start_time, str):
        return start_time
    stamp = start_time or datetime(1970, 1, 1)
    hour12 = stamp.hour % 12 or 12
    return (
        f"{stamp:%Y-%m-%d} {hour12:02d}.{stamp:%M.%S}.{stamp.microsecond // 1000:03d} "
        f"{'AM' if stamp.hour < 12 else 'PM'}"
    )


def _frame_numbers(label: str, t_ns: NDArray[np.int64], rate_hz: float) -> NDArray[np.int64]:
    frames = np.rint(t_ns * (rate_hz / 1e9)).astype(np.int64)
    off = np.abs(t_ns - frames * (1e9 / rate_hz))
    if off.size and off.max() > 1000.0:
        k = int(np.flatnonzero(off > 1000.0)[0])
        raise ArgumentError(
            f"{label}: t_ns[{k}] = {t_ns[k]} is {off[k]:.0f} ns off the {rate_hz:g} Hz frame grid; "
            "expected t_ns = frame * 1e9 / rate_hz"
        )
    if frames.size and (frames[0] < 0 or np.any(np.diff(frames) <= 0)):
        raise ArgumentError(f"{label}: frame numbers from t_ns must be non-negative and increasing")
    return frames


def write_motive_csv(
    path: Path | str,
    bodies: Mapping[str, BodyTrack],
    rate_hz: float = 120.0,
    length_unit: str = "mm",
    format_version: str = "1.23",
    take_name: str = "Take",
    start_time: datetime | str | None = None,
    markers: Mapping[str, MarkerTrack] | None = None,
    rotation_type: str = "Quaternion",
    capture_rate_hz: float | None = None,
    precision: int = 6,
) -> Path:
    """Write rigid bodies (and optional markers) as a Motive 1.2x tracking-data CSV export.

    The file has Motive 3's header keys (1.23; 1.21/1.22 omit Take Notes and Capture Start Frame),
    the Type/Name/ID/quantity/axis rows, ``Frame`` and ``Time (Seconds)`` columns, empty cells for
    untracked samples and CRLF line ends. Every track must share one time base
    ``t_ns = frame * 1e9 / rate_hz``. Poses (T_W_B, metres) are written in ``length_unit``
    (``m``, ``cm`` or ``mm``) with ``precision`` decimals; rotations as quaternions (X, Y, Z, W) or
    Euler angles in degrees for ``rotation_type`` one of :data:`EULER_ORDERS`. ``start_time``: a
    datetime (written as ``YYYY-MM-DD hh.mm.ss.fff AM``), the literal Motive text, or None (the Unix
    epoch). Written atomically; returns ``path``.
    """
    path = Path(path)
    if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
        raise ArgumentError(f"rate_hz: expected a positive frame rate, found {rate_hz!r}")
    if length_unit not in _SHORT_UNITS:
        raise ArgumentError(f"length_unit: expected one of {sorted(_SHORT_UNITS)}, found {length_unit!r}")
    rot_type = "Quaternion" if rotation_type.lower() == "quaternion" else rotation_type.upper()
    if rot_type != "Quaternion" and rot_type not in EULER_ORDERS:
        raise ArgumentError(
            f"rotation_type: expected Quaternion or one of {EULER_ORDERS}, found {rotation_type!r}"
        )
    if format_version not in _KNOWN_VERSIONS:
        raise ArgumentError(f"format_version: expected one of {_KNOWN_VERSIONS}, found {format_version!r}")
    markers = dict(markers or {})
    if not bodies and not markers:
        raise ArgumentError("bodies: nothing to write; expected at least one rigid body or marker")
    tracks: list[BodyTrack | MarkerTrack] = [*bodies.values(), *markers.values()]
    t_ns = tracks[0].t_ns
    for tr in tracks[1:]:
        if tr.t_ns.shape != t_ns.shape or not np.array_equal(tr.t_ns, t_ns):
            raise ArgumentError(
                f"track '{tr.name}': t_ns differs from track '{tracks[0].name}'; expected one "
                "shared time base"
            )
    frames = _frame_numbers(f"track '{tracks[0].name}'", t_ns, float(rate_hz))
    scale = 1.0 / _SHORT_UNITS[length_unit][1]
    n = int(t_ns.size)

    types, names, ids, quantities, axes = ["", ""], ["", ""], ["", ""], ["", ""], ["Frame", "Time (Seconds)"]
    if format_version == "1.23":
        types[1], names[1], ids[1] = "Type", "Name", "ID"
    if format_version in ("1.2", "1.21"):
        axes[1] = "Time"
    columns: list[NDArray[np.float64]] = []
    error_label = "Mean Marker Error" if format_version in ("1.23", "1.24") else "Error Per Marker"

    def add(
        kind: str, name: str, asset_id: str, quantity: str, axis: str, values: NDArray[np.float64]
    ) -> None:
        types.append(kind)
        names.append(name)
        ids.append(asset_id)
        quantities.append(quantity)
        axes.append(axis)
        columns.append(values)

    for i, (key, body) in enumerate(bodies.items(), start=1):
        if body.kind != "rigid_body":
            raise ArgumentError(
                f"bodies['{key}']: kind is {body.kind!r}; expected 'rigid_body' (pass position-only "
                "tracks as markers)"
            )
        ok = body.valid
        if rot_type == "Quaternion":
            rot = body.pose[:, [4, 5, 6, 3]]
            rot_axes = "XYZW"
        else:
            rot = np.full((n, 3), np.nan)
            if np.any(ok):
                with pywarnings.catch_warnings():
                    # At gimbal lock scipy picks one of the equivalent angle triples and warns; any of
                    # them is a faithful rotation, which is all the file has to hold.
                    pywarnings.filterwarnings("ignore", message="Gimbal lock detected")
                    seq = Rotation.from_quat(body.pose[ok][:, [4, 5, 6, 3]]).as_euler(rot_type, degrees=True)
                for s, axis_name in enumerate(rot_type):
                    rot[ok, "XYZ".index(axis_name)] = seq[:, s]
            rot_axes = "XYZ"
        for c, axis_name in enumerate(rot_axes):
            add(_RIGID_BODY, key, str(i), "Rotation", axis_name, rot[:, c])
        for c, axis_name in enumerate("XYZ"):
            add(_RIGID_BODY, key, str(i), "Position", axis_name, body.pose[:, c] * scale)
        mme = body.mean_marker_error_m if body.mean_marker_error_m is not None else np.full(n, np.nan)
        add(_RIGID_BODY, key, str(i), error_label, "", np.where(ok, mme * scale, np.nan))
    for i, (key, mk) in enumerate(markers.items(), start=len(bodies) + 1):
        kind = _RB_MARKER if mk.kind == "rigid_body_marker" else _MARKER
        for c, axis_name in enumerate("XYZ"):
            add(kind, key, str(i), "Position", axis_name, mk.position[:, c] * scale)
        if kind == _RB_MARKER:
            quality = mk.quality if mk.quality is not None else np.full(n, np.nan)
            add(kind, key, str(i), "Marker Quality", "", np.where(mk.valid, quality, np.nan))

    cap = float(capture_rate_hz) if capture_rate_hz is not None else float(rate_hz)
    total_take = round((frames[-1] + 1) * cap / rate_hz) if n else 0
    head: list[tuple[str, str]] = [("Format Version", format_version), ("Take Name", take_name)]
    if format_version in ("1.23", "1.24"):
        head.append(("Take Notes", ""))
    head += [
        ("Capture Frame Rate", f"{cap:.6f}"),
        ("Export Frame Rate", f"{float(rate_hz):.6f}"),
        ("Capture Start Time", _motive_time_text(start_time)),
    ]
    if format_version in ("1.23", "1.24"):
        head.append(("Capture Start Frame", "0"))
    head += [
        ("Total Frames in Take", str(total_take)),
        ("Total Exported Frames", str(n)),
        ("Rotation Type", rot_type),
        ("Length Units", _UNIT_WORDS[length_unit]),
        ("Coordinate Space", "Global"),
    ]

    text = io.StringIO(newline="")
    writer = csv.writer(text, lineterminator="\r\n")
    writer.writerow([c for kv in head for c in kv])
    writer.writerow([])
    for row in (types, names, ids, quantities, axes):
        writer.writerow(row)

    with atomic_path(path, suffix=".csv") as tmp, tmp.open("wb") as fh:
        fh.write(text.getvalue().encode("utf-8"))
        chunk = 200_000
        time_s = np.round(frames / float(rate_hz), 6)
        for start in range(0, n, chunk):
            stop = min(n, start + chunk)
            arrays = [pa.array(frames[start:stop]), pa.array(time_s[start:stop])]
            # Rounding to the written precision first makes pyarrow's shortest round-trip float text
            # match Motive's fixed decimals in value; NaN becomes a null, written as an empty cell.
            arrays += [pa.array(np.round(v[start:stop], precision), from_pandas=True) for v in columns]
            block = pa.Table.from_arrays(arrays, names=[f"c{j}" for j in range(len(arrays))])
            sink = io.BytesIO()
            pacsv.write_csv(
                block, sink, write_options=pacsv.WriteOptions(include_header=False, quoting_style="none")
            )
            fh.write(sink.getvalue().replace(b"\n", b"\r\n"))
    return path
