"""Read and write the sequence folder of shared/FORMATS.md (EuRoC ASL layout plus the optional
cam0/exposure.csv, cam0/tracks.csv and cam0/sequence.csv), with validation.

    seq = load_sequence("MH_01_easy")                 # folder containing mav0/, or mav0 itself
    seq = load_sequence(path, repair=True)            # sort / drop bad rows, count each repair
    write_sequence(seq, "out_seq", images={0: img})   # writes out_seq/mav0/...

What it checks (every problem is a SequenceError naming the file and the 1-based line):
wrong column count, non-numeric fields, NaN/inf, timestamps that are not integer nanoseconds
(seconds, milliseconds and microseconds are recognised and named), a truncated last line,
non-monotonic or duplicate stamps (count and first offending line), image names that escape
cam0/data/ (always an error), missing required files or sensor.yaml keys, exposure/sequence
stamps that do not match the frames, tracks at stamps that are not frames, duplicate
(timestamp, track_id) observations.

repair=True turns the repairable problems (order, duplicates, NaN rows, a truncated last line,
rows that do not match the frames) into dropped/sorted rows, each counted in
``Sequence.counters`` under "<sensor>/<file>:<what>" (e.g. "imu0/data.csv:duplicate_stamps_dropped").
Gaps (IMU > 5 nominal periods, camera > 1.5 frame periods) are never errors; they are counted as
"imu0/data.csv:gaps" / "cam0/data.csv:gaps". In imu0/data.csv, rows that share a stamp but not
their values are a burst stamped at arrival (the imu_batch effect): they are kept in file order
and counted as "imu0/data.csv:equal_stamp_samples"; only a row repeating both the stamp and the
values is a duplicate. Missing image files are counted as
"cam0/data.csv:missing_images" and their paths are None.

Tracks are returned sorted by time (stable), whatever order tracks.csv has; that is not a repair.

This module must not estimate, resample, interpolate or print anything, and must never change
data without counting it. Parsing is vectorised with numpy.loadtxt; the slow line-by-line scan
runs only to name the offending line once the fast path has failed.
"""
from __future__ import annotations

import math
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np
import yaml

from vio.errors import SequenceError, VioError
from .types import (CameraCalib, CameraFrames, GroundTruth, ImuCalib, ImuData, Sequence,
                    Tracks)

__all__ = [
    "load_sequence", "write_sequence", "resolve_inside", "find_mav0",
    "load_imu_csv", "load_cam_csv", "load_tracks_csv", "load_groundtruth_csv",
    "load_exposure_csv", "load_sequence_csv", "load_imu_yaml", "load_cam_yaml",
    "IMU_GAP_FACTOR", "CAM_GAP_FACTOR",
]

IMU_GAP_FACTOR = 5.0    # an IMU step longer than this many nominal periods counts as a gap
CAM_GAP_FACTOR = 1.5    # a camera step longer than this many frame periods counts as a gap

# Headers written by write_sequence (FORMATS.md; ground truth as EuRoC writes it).
IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
              "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
CAM_HEADER = "#timestamp [ns],filename"
EXPOSURE_HEADER = "#timestamp [ns],exposure [ns]"
TRACKS_HEADER = "#timestamp [ns],track_id,u [px],v [px]"
SEQUENCE_HEADER = "#timestamp [ns],frame_counter"
_GT_NAMES = ["#timestamp", "p_RS_R_x [m]", "p_RS_R_y [m]", "p_RS_R_z [m]",
             "q_RS_w []", "q_RS_x []", "q_RS_y []", "q_RS_z []",
             "v_RS_R_x [m s^-1]", "v_RS_R_y [m s^-1]", "v_RS_R_z [m s^-1]",
             "b_w_RS_S_x [rad s^-1]", "b_w_RS_S_y [rad s^-1]", "b_w_RS_S_z [rad s^-1]",
             "b_a_RS_S_x [m s^-2]", "b_a_RS_S_y [m s^-2]", "b_a_RS_S_z [m s^-2]"]

_RADTAN = {"radial-tangential", "radtan", "plumb_bob", "pinhole-radtan"}
_EQUI = {"equidistant", "equi", "fisheye", "kannala-brandt"}


# --------------------------------------------------------------------------------------------
# Column specifications and the generic table reader
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Col:
    name: str          # field name in the result
    kind: str          # "i" int64, "f" float64, "s" string
    width: int = 1     # number of CSV columns
    label: tuple = ()  # per-CSV-column names for messages


def _cols(*specs) -> list:
    out = []
    for name, kind, labels in specs:
        out.append(_Col(name, kind, len(labels), tuple(labels)))
    return out


_IMU_COLS = _cols(("t", "i", ["timestamp"]),
                  ("gyro", "f", ["w_RS_S_x", "w_RS_S_y", "w_RS_S_z"]),
                  ("accel", "f", ["a_RS_S_x", "a_RS_S_y", "a_RS_S_z"]))
_CAM_COLS = _cols(("t", "i", ["timestamp"]), ("name", "s", ["filename"]))
_EXPOSURE_COLS = _cols(("t", "i", ["timestamp"]), ("exposure", "i", ["exposure [ns]"]))
_SEQCSV_COLS = _cols(("t", "i", ["timestamp"]), ("counter", "i", ["frame_counter"]))
_TRACKS_COLS = _cols(("t", "i", ["timestamp"]), ("track_id", "i", ["track_id"]),
                     ("uv", "f", ["u", "v"]))
_GT_COLS = _cols(("t", "i", ["timestamp"]), ("p", "f", ["p_x", "p_y", "p_z"]),
                 ("q", "f", ["q_w", "q_x", "q_y", "q_z"]), ("v", "f", ["v_x", "v_y", "v_z"]),
                 ("bg", "f", ["b_w_x", "b_w_y", "b_w_z"]), ("ba", "f", ["b_a_x", "b_a_y", "b_a_z"]))

_INT_RE = re.compile(r"[+-]?\d+\Z")
_FLOAT_RE = re.compile(r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|inf|infinity|nan)\Z",
                       re.IGNORECASE)
_I64_MAX = 2 ** 63 - 1


@dataclass
class _Table:
    path: Path
    label: str                 # "imu0/data.csv": the counter prefix
    data: dict                 # name -> array (strings: list)
    line: np.ndarray           # (N,) int64, 1-based line of each row in the file

    def __len__(self) -> int:
        return int(self.line.shape[0])

    def take(self, idx) -> None:
        """Keep rows idx (index array or boolean mask), in that order, in every column."""
        idx = np.asarray(idx)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        for k, v in self.data.items():
            if v is not None:              # None: a column group the file does not have
                self.data[k] = [v[i] for i in idx] if isinstance(v, list) else v[idx]
        self.line = self.line[idx]


def _label(path: Path) -> str:
    return f"{path.parent.name}/{path.name}"


def _read_text(path: Path) -> str:
    """The file as text; CRLF/CR are turned into LF by universal-newline decoding."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise SequenceError(path, None, "file not found") from None
    except IsADirectoryError:
        raise SequenceError(path, None, "is a folder, expected a file") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise SequenceError(path, line, "is not UTF-8 text (binary or corrupt file?)") from None
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    return text


_ROW_START = frozenset("0123456789+-.")


def _data_rows(text: str):
    """Non-blank, non-comment lines and their 1-based line numbers."""
    lines = text.split("\n")
    # the first test settles almost every line of a real file (rows start with a digit)
    keep = [i for i, s in enumerate(lines)
            if s and (s[0] in _ROW_START or (s.strip() and not s.lstrip().startswith("#")))]
    rows = [lines[i] for i in keep]
    line_no = np.asarray(keep, dtype=np.int64) + 1
    # A header without '#' ("timestamp,filename") at the top is tolerated.
    if rows and "timestamp" in rows[0].split(",")[0].lower():
        rows, line_no = rows[1:], line_no[1:]
    return rows, line_no


def _widths(cols) -> list:
    """Allowed total column counts: every prefix that ends on a field boundary."""
    out, n = [], 0
    for c in cols:
        n += c.width
        out.append(n)
    return out


def _flat_labels(cols) -> list:
    return [lab for c in cols for lab in c.label]


def _row_problem(row: str, kinds: list, labels: list, ncols: int):
    """Why one row does not parse: (kind, message) or None. kind is 'columns', 'time_not_int',
    'value'."""
    fields = [f.strip() for f in row.split(",")]
    if len(fields) != ncols:
        return "columns", f"has {len(fields)} columns, expected {ncols}"
    for j, (f, k) in enumerate(zip(fields, kinds)):
        name = labels[j]
        if k == "i":
            if not _INT_RE.match(f) or abs(int(f)) > _I64_MAX:
                if j == 0 and _FLOAT_RE.match(f):
                    return "time_not_int", f"timestamp {f!r} is not an integer"
                return "value", f"column {j + 1} ({name}) is not an integer: {f!r}"
        elif k == "f":
            if not _FLOAT_RE.match(f):
                return "value", f"column {j + 1} ({name}) is not a number: {f!r}"
        elif k == "s" and not f:
            return "value", f"column {j + 1} ({name}) is empty"
    return None


def _parse_slow(rows: list, kinds: list, ncols: int) -> list:
    """Python parse of rows already known to be valid (used for tables with string columns)."""
    out = [[] for _ in range(ncols)]
    for row in rows:
        for j, f in enumerate(row.split(",")):
            f = f.strip()
            out[j].append(int(f) if kinds[j] == "i" else float(f) if kinds[j] == "f" else f)
    return out


def _read_table(path: Path, cols: list, *, repair: bool, counters: dict, widths=None,
                period_s: float | None = None, ref_t_ns: float | None = None,
                allow_empty: bool = False) -> _Table:
    """Parse a CSV of the sequence format into typed columns; raise SequenceError naming the
    first offending line, or (repair) drop a truncated last line / non-finite rows, counted."""
    path = Path(path)
    label = _label(path)
    text = _read_text(path)
    rows, line_no = _data_rows(text)
    ends_newline = text.endswith("\n") or text == ""
    del text        # the rows hold the lines now: do not keep the whole text too while parsing
    if not rows:
        if allow_empty:
            return _Table(path, label, _empty_columns(cols), np.zeros(0, np.int64))
        raise SequenceError(path, None, "has no data rows")

    widths = widths or [sum(c.width for c in cols)]
    all_kinds = [c.kind for c in cols for _ in range(c.width)]
    all_labels = _flat_labels(cols)
    ncols = rows[0].count(",") + 1
    if ncols not in widths:
        if len(rows) == 1 and not ends_newline:
            _truncated(path, line_no[0], f"has {ncols} columns", repair)
        exp = " or ".join(str(w) for w in widths)
        raise SequenceError(path, int(line_no[0]), f"has {ncols} columns, expected {exp}")
    use = []
    n = 0
    for c in cols:
        if n >= ncols:
            break
        use.append(c)
        n += c.width
    kinds, labels = all_kinds[:ncols], all_labels[:ncols]

    values = None
    while values is None:
        try:
            values = _parse_fast(rows, use, ncols)
        except ValueError as err:
            bad_row, (kind, msg) = _locate(rows, kinds, labels, ncols, str(err))
            line = int(line_no[bad_row])
            if bad_row == len(rows) - 1 and not ends_newline and kind != "time_not_int":
                _truncated(path, line, msg, repair)       # raises unless repair
                _count(counters, f"{label}:truncated_line_dropped", 1)
                rows, line_no = rows[:-1], line_no[:-1]
                ends_newline = True
                if not rows:
                    raise SequenceError(path, None, "has no complete data rows") from None
                continue
            if kind == "time_not_int":
                unit = _guess_unit_from_rows(rows, period_s, ref_t_ns)
                raise SequenceError(path, line, _unit_message(unit, msg)) from None
            raise SequenceError(path, line, msg) from None

    table = _Table(path, label, values, line_no)
    for c in cols[len(use):]:
        table.data[c.name] = None
    # NaN / inf in float columns.
    fcols = [c.name for c in use if c.kind == "f"]
    if fcols and len(table):
        bad = np.zeros(len(table), bool)
        for name in fcols:
            a = table.data[name]
            bad |= ~np.isfinite(a.reshape(len(table), -1)).all(axis=1)
        if bad.any():
            nbad = int(bad.sum())
            first = int(table.line[np.argmax(bad)])
            if not repair:
                raise SequenceError(path, first, f"{nbad} row(s) contain NaN or inf values "
                                    f"(first at line {first}); load with repair=True to drop them")
            table.take(~bad)
            _count(counters, f"{label}:nonfinite_rows_dropped", nbad)
    return table


def _empty_columns(cols) -> dict:
    out = {}
    for c in cols:
        if c.kind == "s":
            out[c.name] = []
        elif c.kind == "i":
            out[c.name] = np.zeros(0, np.int64)
        else:
            out[c.name] = np.zeros((0, c.width)) if c.width > 1 else np.zeros(0)
    return out


def _parse_fast(rows: list, use: list, ncols: int) -> dict:
    if any(c.kind == "s" for c in use):
        kinds = [c.kind for c in use for _ in range(c.width)]
        labels = _flat_labels(use)
        for i, row in enumerate(rows):          # small files only (cam0/data.csv)
            if _row_problem(row, kinds, labels, ncols) is not None:
                raise ValueError(f"at row {i}")
        flat = _parse_slow(rows, kinds, ncols)
        out, j = {}, 0
        for c in use:
            if c.kind == "s":
                out[c.name] = flat[j]
            elif c.kind == "i":
                out[c.name] = np.asarray(flat[j], np.int64)
            else:
                a = np.asarray(flat[j: j + c.width], np.float64).T
                out[c.name] = np.ascontiguousarray(a if c.width > 1 else a[:, 0])
            j += c.width
        return out
    # numpy.loadtxt's C parser: integers are parsed exactly (no float round trip, which matters
    # for 19-digit nanosecond stamps), floats are correctly rounded, spaces around fields are
    # accepted. Comments/blank lines were removed by _data_rows, so rows map 1:1 to lines.
    dt = np.dtype([(c.name, "i8" if c.kind == "i" else "f8", (c.width,) if c.width > 1 else ())
                   for c in use])
    arr = np.loadtxt(rows, delimiter=",", dtype=dt, comments=None, ndmin=1)
    return {c.name: np.ascontiguousarray(arr[c.name]) for c in use}


def _locate(rows, kinds, labels, ncols, loadtxt_msg):
    """The first row that does not parse and why. numpy stops at the first row it cannot
    parse and names it ("at row N"), so the scan starts just before that row; a full scan is
    the fallback if the hint is off."""
    m = re.search(r"row (\d+)", loadtxt_msg)
    starts = [max(0, int(m.group(1)) - 2), 0] if m else [0]
    for s in starts:
        for i in range(s, len(rows)):
            p = _row_problem(rows[i], kinds, labels, ncols)
            if p is not None:
                return i, p
    return 0, ("value", f"could not be parsed ({loadtxt_msg})")


def _truncated(path, line, msg, repair):
    """A bad last line with no newline after it: the file was cut short."""
    if not repair:
        raise SequenceError(path, int(line), f"truncated last line (no newline at the end of "
                            f"the file, and the line {msg}); the file was probably cut short - "
                            f"load with repair=True to drop it")


def _count(counters: dict, key: str, n: int) -> None:
    if n:
        counters[key] = counters.get(key, 0) + int(n)


# --------------------------------------------------------------------------------------------
# Timestamp checks
# --------------------------------------------------------------------------------------------

_UNITS = {0: "seconds", 3: "milliseconds", 6: "microseconds", 9: "nanoseconds"}


def _guess_unit(values, period_s: float | None = None, ref_t_ns: float | None = None) -> str:
    """Which unit these stamps are in: from the median step against the nominal period when
    known, else from the magnitude against a reference median stamp in ns (e.g. the IMU's), else
    from an epoch-like magnitude. Returns one of _UNITS' values."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size >= 3 and period_s:
        u = np.unique(v)
        steps = np.diff(u)
        steps = steps[steps > 0]
        if steps.size:
            e = math.log10(float(np.median(steps)) / period_s)
            return _UNITS[int(min(9, max(0, 3 * round(e / 3))))]
    if v.size and ref_t_ns and ref_t_ns > 0:
        med = float(np.median(np.abs(v)))
        if med > 0:
            e = 9 + math.log10(med / ref_t_ns)
            return _UNITS[int(min(9, max(0, 3 * round(e / 3))))]
    if v.size:
        m = float(np.max(np.abs(v)))
        for lo, unit in ((1e17, "nanoseconds"), (1e14, "microseconds"), (1e11, "milliseconds")):
            if m >= lo:
                return unit
    return "seconds"


def _guess_unit_from_rows(rows, period_s, ref_t_ns) -> str:
    vals = []
    for r in rows:
        f = r.split(",", 1)[0].strip()
        if _FLOAT_RE.match(f):
            vals.append(float(f))
    return _guess_unit(vals, period_s, ref_t_ns)


def _unit_message(unit: str, detail: str) -> str:
    if unit == "nanoseconds":
        return f"{detail}: timestamps must be integer nanoseconds"
    return (f"timestamps look like {unit}, expected nanoseconds ({detail}); write integer "
            f"nanoseconds, e.g. 1403636579763555584")


def _check_units(table: _Table, period_s=None, ref_t_ns=None) -> None:
    """Integer stamps whose step (against the nominal period) or magnitude (against the IMU
    stamps) says they are not nanoseconds."""
    t = table.data["t"]
    if t.size < 2:
        return
    if period_s:
        if t.size < 3:
            return
        unit = _guess_unit(t, period_s)
    elif ref_t_ns:
        unit = _guess_unit(t, None, ref_t_ns)
    else:
        return
    if unit != "nanoseconds":
        raise SequenceError(table.path, int(table.line[0]),
                            _unit_message(unit, f"first stamp {int(t[0])}"))


def _check_order(table: _Table, repair: bool, counters: dict, what: str = "timestamp(s)",
                 burst_cols: tuple = ()) -> None:
    """Strictly increasing stamps. Without repair: error with count and first offending line.
    With repair: stable sort, then drop later duplicates; both counted.

    burst_cols (IMU): a row with the previous row's stamp but different values in these
    columns is not a duplicate but a sample of a burst stamped at arrival (the imu_batch effect
    of FORMATS.md). Such rows are kept in file order and counted as
    '<label>:equal_stamp_samples'; only rows repeating the stamp AND the values are duplicates.
    """
    t = table.data["t"]
    if t.size < 2:
        return

    def equal_stamps():
        same_t = np.diff(table.data["t"]) == 0
        if not burst_cols:
            return same_t, np.zeros_like(same_t)
        same_v = np.ones_like(same_t)
        for c in burst_cols:
            a = table.data[c].reshape(len(table), -1)
            same_v &= (a[1:] == a[:-1]).all(axis=1)
        return same_t & same_v, same_t & ~same_v

    back = np.diff(t) < 0
    dup, burst = equal_stamps()
    if back.any() or dup.any():
        if not repair:
            parts, first = [], None
            if back.any():
                ln = int(table.line[1 + np.argmax(back)])
                parts.append(f"{int(back.sum())} {what} go backwards (first at line {ln})")
                first = ln
            if dup.any():
                ln = int(table.line[1 + np.argmax(dup)])
                if burst_cols:
                    parts.append(f"{int(dup.sum())} duplicate row(s) (same stamp and values; "
                                 f"first at line {ln})")
                else:
                    parts.append(f"{int(dup.sum())} duplicate {what} (first at line {ln})")
                first = ln if first is None else min(first, ln)
            raise SequenceError(table.path, first, "; ".join(parts) + " - stamps must be "
                                "increasing; load with repair=True to sort and drop them")
        if back.any():
            table.take(np.argsort(t, kind="stable"))     # stable: bursts keep their order
            _count(counters, f"{table.label}:non_monotonic_sorted", int(back.sum()))
            dup, burst = equal_stamps()
        if dup.any():
            table.take(~np.concatenate([[False], dup]))
            _count(counters, f"{table.label}:duplicate_stamps_dropped", int(dup.sum()))
            dup, burst = equal_stamps()
    _count(counters, f"{table.label}:equal_stamp_samples", int(burst.sum()))


def _count_gaps(table: _Table, factor: float, counters: dict) -> None:
    t = table.data["t"]
    if t.size < 3:
        return
    d = np.diff(t)
    d = d[d > 0]                     # equal stamps (IMU bursts) are not steps
    if d.size == 0:
        return
    nominal = float(np.median(d))
    if nominal > 0:
        _count(counters, f"{table.label}:gaps", int((d > factor * nominal).sum()))


# --------------------------------------------------------------------------------------------
# sensor.yaml
# --------------------------------------------------------------------------------------------

class _YamlLoader(yaml.SafeLoader):
    """SafeLoader that also accepts OpenCV's !!opencv-matrix tag (a plain mapping)."""


_YamlLoader.add_constructor("tag:yaml.org,2002:opencv-matrix",
                            lambda loader, node: loader.construct_mapping(node, deep=True))


def _read_yaml(path: Path):
    """(mapping, key->line). A leading %YAML:1.0 directive (OpenCV style, rejected by PyYAML)
    is dropped; line numbers still refer to the original file."""
    text = _read_text(path)
    lines = text.split("\n")
    offset = 0
    if lines and lines[0].lstrip().startswith("%YAML"):
        lines, offset = lines[1:], 1
        if lines and lines[0].strip() == "---":
            lines, offset = lines[1:], 2
    body = "\n".join(lines)
    try:
        node = yaml.compose(body, Loader=_YamlLoader)
        data = yaml.load(body, Loader=_YamlLoader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = mark.line + 1 + offset if mark is not None else None
        problem = getattr(e, "problem", None) or str(e).split("\n")[0]
        raise SequenceError(path, line, f"is not valid YAML: {problem}") from None
    if not isinstance(data, dict):
        raise SequenceError(path, None, "is not a YAML mapping of keys to values")
    keylines = {}
    if isinstance(node, yaml.MappingNode):
        for k, _v in node.value:
            keylines[str(k.value)] = k.start_mark.line + 1 + offset
    return data, keylines


class _Yaml:
    def __init__(self, path: Path):
        self.path = path
        self.data, self.lines = _read_yaml(path)

    def _err(self, key, problem):
        return SequenceError(self.path, self.lines.get(key), f"key '{key}': {problem}")

    def has(self, key) -> bool:
        return key in self.data and self.data[key] is not None

    def raw(self, key):
        if not self.has(key):
            raise SequenceError(self.path, None, f"missing required key '{key}'")
        return self.data[key]

    def number(self, key, positive=False) -> float:
        v = self.raw(key)
        try:
            # PyYAML (YAML 1.1) reads "1e-3" as a string; float() accepts it.
            x = float(v)
        except (TypeError, ValueError):
            raise self._err(key, f"expected a number, got {v!r}") from None
        if not math.isfinite(x) or (positive and x <= 0):
            raise self._err(key, f"expected a {'positive ' if positive else ''}finite number, "
                            f"got {v!r}")
        return x

    def numbers(self, key, n: int | tuple) -> np.ndarray:
        v = self.raw(key)
        ns = (n,) if isinstance(n, int) else n
        if not isinstance(v, (list, tuple)) or len(v) not in ns:
            raise self._err(key, f"expected a list of {' or '.join(map(str, ns))} numbers, "
                            f"got {v!r}")
        try:
            a = np.array([float(x) for x in v], np.float64)
        except (TypeError, ValueError):
            raise self._err(key, f"expected numbers, got {v!r}") from None
        if not np.isfinite(a).all():
            raise self._err(key, "contains NaN or inf")
        return a

    def text(self, key) -> str:
        v = self.raw(key)
        if not isinstance(v, str):
            raise self._err(key, f"expected text, got {v!r}")
        return v.strip()

    def matrix4(self, key) -> np.ndarray:
        """EuRoC {cols: 4, rows: 4, data: [16 numbers]} (also a 4x4 nested list)."""
        v = self.raw(key)
        if isinstance(v, dict):
            for k in ("rows", "cols", "data"):
                if k not in v:
                    raise self._err(key, f"missing '{k}' (EuRoC layout is "
                                    f"{{cols: 4, rows: 4, data: [16 numbers]}})")
            if int(v["rows"]) != 4 or int(v["cols"]) != 4:
                raise self._err(key, f"expected rows: 4, cols: 4, got {v['rows']}x{v['cols']}")
            flat = v["data"]
        elif isinstance(v, list) and len(v) == 4 and all(isinstance(r, list) for r in v):
            flat = [x for r in v for x in r]
        else:
            raise self._err(key, "expected {cols: 4, rows: 4, data: [16 numbers]}")
        try:
            T = np.array([float(x) for x in flat], np.float64)
        except (TypeError, ValueError):
            raise self._err(key, "data must be numbers") from None
        if T.size != 16:
            raise self._err(key, f"data has {T.size} numbers, expected 16")
        T = T.reshape(4, 4)
        if not np.isfinite(T).all():
            raise self._err(key, "contains NaN or inf")
        if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
            raise self._err(key, f"last row must be [0, 0, 0, 1], got {T[3].tolist()}")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise self._err(key, "the 3x3 rotation block is not a rotation matrix "
                            "(not orthonormal with determinant +1)")
        return T


def load_imu_yaml(path) -> ImuCalib:
    """imu0/sensor.yaml (EuRoC keys) -> ImuCalib."""
    y = _Yaml(Path(path))
    return ImuCalib(
        T_BS=y.matrix4("T_BS"),
        rate_hz=y.number("rate_hz", positive=True),
        gyroscope_noise_density=y.number("gyroscope_noise_density", positive=True),
        gyroscope_random_walk=y.number("gyroscope_random_walk", positive=True),
        accelerometer_noise_density=y.number("accelerometer_noise_density", positive=True),
        accelerometer_random_walk=y.number("accelerometer_random_walk", positive=True),
    )


def load_cam_yaml(path) -> CameraCalib:
    """cam0/sensor.yaml (EuRoC keys) -> CameraCalib."""
    y = _Yaml(Path(path))
    T = y.matrix4("T_BS")
    rate = y.number("rate_hz", positive=True)
    res = y.numbers("resolution", 2)
    if (res <= 0).any() or (res != np.round(res)).any():
        raise y._err("resolution", f"expected two positive integers [w, h], got {res.tolist()}")
    intr = y.numbers("intrinsics", 4)
    if intr[0] <= 0 or intr[1] <= 0:
        raise y._err("intrinsics", "focal lengths fu, fv must be positive")
    model = y.text("camera_model") if y.has("camera_model") else "pinhole"
    if model != "pinhole":
        raise y._err("camera_model", f"only 'pinhole' is supported, got {model!r}")
    dmodel = y.text("distortion_model")
    if dmodel.lower() in _RADTAN:
        dist = y.numbers("distortion_coefficients", (4, 5))
    elif dmodel.lower() in _EQUI:
        dist = y.numbers("distortion_coefficients", 4)
    else:
        raise y._err("distortion_model", f"unsupported {dmodel!r} (supported: "
                     "radial-tangential, equidistant)")
    return CameraCalib(T_BS=T, resolution=(int(res[0]), int(res[1])), intrinsics=intr,
                       distortion_model=dmodel, distortion=dist, rate_hz=rate,
                       camera_model=model)


# --------------------------------------------------------------------------------------------
# CSV files
# --------------------------------------------------------------------------------------------

def load_imu_csv(path, rate_hz: float | None = None, repair: bool = False,
                 counters: dict | None = None) -> ImuData:
    """imu0/data.csv -> ImuData. rate_hz (from sensor.yaml) lets it recognise stamps that are
    not nanoseconds; gaps longer than IMU_GAP_FACTOR nominal periods are counted."""
    counters = {} if counters is None else counters
    period = 1.0 / rate_hz if rate_hz else None
    tab = _read_table(Path(path), _IMU_COLS, repair=repair, counters=counters, period_s=period)
    _check_units(tab, period)
    _check_order(tab, repair, counters, burst_cols=("gyro", "accel"))
    _count_gaps(tab, IMU_GAP_FACTOR, counters)
    return ImuData(t_ns=tab.data["t"], gyro=tab.data["gyro"], accel=tab.data["accel"])


def _load_cam_table(path, rate_hz, repair, counters) -> _Table:
    period = 1.0 / rate_hz if rate_hz else None
    tab = _read_table(Path(path), _CAM_COLS, repair=repair, counters=counters, period_s=period)
    _check_units(tab, period)
    _check_order(tab, repair, counters)
    _count_gaps(tab, CAM_GAP_FACTOR, counters)
    return tab


def resolve_inside(base: Path, rel: str, file, line) -> Path:
    """base/rel as an absolute path, or SequenceError(file, line) if rel escapes base: an
    absolute path, a '..' component, or a symlink (anywhere on the way) that resolves outside
    base. The file need not exist."""
    base = Path(base).resolve()
    if not rel or not rel.strip():
        raise SequenceError(file, line, "empty image filename")
    if (rel.startswith(("/", "\\")) or PurePosixPath(rel).is_absolute()
            or PureWindowsPath(rel).is_absolute() or PureWindowsPath(rel).drive):
        raise SequenceError(file, line, f"image path {rel!r} is absolute; it must be a name "
                            f"inside {base.name}/")
    parts = re.split(r"[/\\]", rel)
    if ".." in parts:
        raise SequenceError(file, line, f"image path {rel!r} escapes {base.name}/ ('..')")
    p = base.joinpath(*[x for x in parts if x not in ("", ".")])
    real = p.resolve()
    if not real.is_relative_to(base):
        raise SequenceError(file, line, f"image path {rel!r} resolves outside {base.name}/ "
                            f"(symlink to {real})")
    return p


_PLAIN_NAME = re.compile(r"[^/\\:]+\Z")     # no folder separators, no drive letter


def _frame_paths(tab: _Table, data_dir: Path) -> list:
    """Absolute Path per frame when the image file exists, else None. Escapes are errors."""
    base = data_dir.resolve()
    entries = {}
    if base.is_dir():
        with os.scandir(base) as it:
            entries = {e.name: e for e in it}
    out = []
    for name, line in zip(tab.data["name"], tab.line):
        if _PLAIN_NAME.match(name) and name not in (".", ".."):
            e = entries.get(name)
            if e is None:               # a plain name that is not there cannot point anywhere
                out.append(None)
                continue
            if not e.is_symlink():
                out.append(base / name if e.is_file() else None)
                continue
        p = resolve_inside(base, name, tab.path, int(line))     # symlinks, sub-folders, escapes
        out.append(p if p.is_file() else None)
    return out


def load_cam_csv(path, rate_hz: float | None = None, repair: bool = False,
                 counters: dict | None = None) -> CameraFrames:
    """cam0/data.csv -> CameraFrames (paths resolved in the data/ folder next to it; None
    where the image file is missing, counted as '<label>:missing_images')."""
    counters = {} if counters is None else counters
    path = Path(path)
    tab = _load_cam_table(path, rate_hz, repair, counters)
    paths = _frame_paths(tab, path.parent / "data")
    _count(counters, f"{tab.label}:missing_images", sum(p is None for p in paths))
    return CameraFrames(t_ns=tab.data["t"], paths=paths)


def _load_per_frame(path, cols, value, frame_t, period, repair, counters):
    """exposure.csv / sequence.csv: one row per frame. Returns (values aligned to frame_t with
    a validity mask, mask of frames that have a row)."""
    tab = _read_table(Path(path), cols, repair=repair, counters=counters, period_s=period,
                      allow_empty=True)
    _check_units(tab, period)
    _check_order(tab, repair, counters)
    t = tab.data["t"]
    M = frame_t.size
    pos = np.searchsorted(frame_t, t)
    pos_c = np.minimum(pos, max(M - 1, 0))
    ok = (pos < M) & (frame_t[pos_c] == t) if M else np.zeros(t.size, bool)
    have = np.zeros(M, bool)
    have[pos[ok]] = True
    n_extra, n_missing = int((~ok).sum()), int((~have).sum())
    if (n_extra or n_missing) and not repair:
        parts, line = [], None
        if n_extra:
            line = int(tab.line[np.argmax(~ok)])
            parts.append(f"{n_extra} stamp(s) are not frames of cam0/data.csv (first at line "
                         f"{line}, t={int(t[np.argmax(~ok)])})")
        if n_missing:
            parts.append(f"{n_missing} frame(s) of cam0/data.csv have no row here (first: "
                         f"t={int(frame_t[np.argmax(~have)])})")
        raise SequenceError(tab.path, line, "; ".join(parts) + " - the stamps must match "
                            "cam0/data.csv; load with repair=True to drop the mismatches")
    _count(counters, f"{tab.label}:not_frame_stamp_dropped", n_extra)
    vals = np.zeros(M, np.int64)
    vals[pos[ok]] = tab.data[value][ok]
    return tab, vals, have


def load_exposure_csv(path, frame_t_ns, rate_hz=None, repair=False, counters=None):
    """cam0/exposure.csv -> (exposure_ns aligned to frame_t_ns, mask of frames that have a row).
    """
    counters = {} if counters is None else counters
    period = 1.0 / rate_hz if rate_hz else None
    tab, vals, have = _load_per_frame(path, _EXPOSURE_COLS, "exposure", np.asarray(frame_t_ns),
                                      period, repair, counters)
    e = tab.data["exposure"]
    if (e < 0).any():
        i = int(np.argmax(e < 0))
        raise SequenceError(tab.path, int(tab.line[i]), f"negative exposure {int(e[i])} ns")
    if e.size and e.max() > 0 and e.max() < 1000:
        raise SequenceError(tab.path, int(tab.line[int(np.argmax(e))]),
                            f"exposure values look like milliseconds or microseconds (largest "
                            f"{int(e.max())}), expected nanoseconds")
    return vals, have


def load_sequence_csv(path, frame_t_ns, rate_hz=None, repair=False, counters=None):
    """cam0/sequence.csv -> (frame counter aligned to frame_t_ns, mask of frames with a row)."""
    counters = {} if counters is None else counters
    period = 1.0 / rate_hz if rate_hz else None
    _tab, vals, have = _load_per_frame(path, _SEQCSV_COLS, "counter", np.asarray(frame_t_ns),
                                       period, repair, counters)
    return vals, have


def load_tracks_csv(path, frame_t_ns=None, rate_hz=None, repair=False,
                    counters=None) -> Tracks:
    """cam0/tracks.csv -> Tracks, sorted by time (stable). With frame_t_ns, every observation
    must be at a frame stamp; duplicate (timestamp, track_id) rows are errors (repair: the later
    ones are dropped)."""
    counters = {} if counters is None else counters
    period = 1.0 / rate_hz if rate_hz else None
    tab = _read_table(Path(path), _TRACKS_COLS, repair=repair, counters=counters,
                      period_s=period, allow_empty=True)
    _check_units(tab, period)
    t, tid = tab.data["t"], tab.data["track_id"]
    if frame_t_ns is not None and t.size:
        ft = np.asarray(frame_t_ns)
        pos = np.minimum(np.searchsorted(ft, t), max(ft.size - 1, 0))
        bad = ~(ft[pos] == t) if ft.size else np.ones(t.size, bool)
        if bad.any():
            n, i = int(bad.sum()), int(np.argmax(bad))
            if not repair:
                raise SequenceError(tab.path, int(tab.line[i]), f"{n} observation(s) at stamps "
                                    f"that are not frames of cam0/data.csv (first at line "
                                    f"{int(tab.line[i])}, t={int(t[i])}); load with "
                                    f"repair=True to drop them")
            tab.take(~bad)
            _count(counters, f"{tab.label}:not_frame_stamp_dropped", n)
            t, tid = tab.data["t"], tab.data["track_id"]
    if t.size > 1:
        order = np.lexsort((np.arange(t.size), tid, t))     # by t, then id, then file order
        ts, ids = t[order], tid[order]
        dup_sorted = np.concatenate([[False], (ts[1:] == ts[:-1]) & (ids[1:] == ids[:-1])])
        if dup_sorted.any():
            rows = order[dup_sorted]                        # the later occurrences
            if not repair:
                first = int(tab.line[rows.min()])
                raise SequenceError(tab.path, first, f"{rows.size} duplicate (timestamp, "
                                    f"track_id) row(s) (first at line {first}); load with "
                                    f"repair=True to drop them")
            keep = np.ones(t.size, bool)
            keep[rows] = False
            tab.take(keep)
            _count(counters, f"{tab.label}:duplicate_observations_dropped", int(rows.size))
            t = tab.data["t"]
        if (np.diff(t) < 0).any():
            tab.take(np.argsort(t, kind="stable"))
    return Tracks(t_ns=tab.data["t"], track_id=tab.data["track_id"], uv=tab.data["uv"])


def load_groundtruth_csv(path, repair=False, counters=None,
                         ref_t_ns: float | None = None) -> GroundTruth:
    """state_groundtruth_estimate0/data.csv -> GroundTruth. 8 columns (t, p, q) or 11 (+ v),
    14 (+ b_w) or 17 (+ b_a, EuRoC). ref_t_ns (e.g. the median IMU stamp) lets it recognise
    stamps that are not nanoseconds."""
    counters = {} if counters is None else counters
    tab = _read_table(Path(path), _GT_COLS, repair=repair, counters=counters,
                      widths=_widths(_GT_COLS)[2:], ref_t_ns=ref_t_ns)
    _check_units(tab, None, ref_t_ns)
    _check_order(tab, repair, counters)
    qn = np.linalg.norm(tab.data["q"], axis=1)
    bad = np.abs(qn - 1.0) > 1e-2
    if bad.any():
        i = int(np.argmax(bad))
        raise SequenceError(tab.path, int(tab.line[i]), f"{int(bad.sum())} quaternion(s) are "
                            f"not unit length (first at line {int(tab.line[i])}: |q| = "
                            f"{qn[i]:.4f}); columns 5-8 must be q_w, q_x, q_y, q_z")
    d = tab.data
    return GroundTruth(t_ns=d["t"], p=d["p"], q=d["q"], v=d["v"], bg=d["bg"], ba=d["ba"])


# --------------------------------------------------------------------------------------------
# The whole sequence
# --------------------------------------------------------------------------------------------

def find_mav0(path) -> Path:
    """The mav0 folder of a sequence given its root (folder containing mav0/) or mav0 itself."""
    p = Path(path).expanduser()
    if not p.exists():
        raise SequenceError(p, None, "no such folder")
    if not p.is_dir():
        raise SequenceError(p, None, "is a file, expected a sequence folder (containing mav0/)")
    if (p / "mav0").is_dir():
        return (p / "mav0").absolute()
    if (p / "imu0").is_dir() or (p / "cam0").is_dir() or p.name == "mav0":
        return p.absolute()
    raise SequenceError(p, None, "is not a sequence folder: no mav0/ inside (expected the "
                        "EuRoC layout SEQ/mav0/imu0, SEQ/mav0/cam0)")


def load_sequence(path, repair: bool = False, require_images: bool = False,
                  progress: bool = False, ground_truth: bool = True) -> Sequence:
    """Read a sequence folder (FORMATS.md). See the module docstring for what is checked and
    what repair=True does. require_images: a missing image file is an error unless
    cam0/tracks.csv exists. ground_truth=False: state_groundtruth_estimate0 is not read (gt
    None; a third of the reading on OpenVINS's 170 s sequence)."""
    from tqdm import tqdm

    mav = find_mav0(path)
    root = mav.parent
    counters: dict = {}
    imu_dir, cam_dir = mav / "imu0", mav / "cam0"
    gt_path = mav / "state_groundtruth_estimate0" / "data.csv"
    optional = [cam_dir / n for n in ("exposure.csv", "sequence.csv", "tracks.csv")]
    optional += [gt_path] if ground_truth else []
    steps = 4 + sum(p.is_file() for p in optional)
    bar = tqdm(total=steps, desc=f"loading {root.name}", unit="file", disable=not progress)

    def step(what):
        bar.set_postfix_str(what)
        bar.update(1)

    try:
        imu_calib = load_imu_yaml(imu_dir / "sensor.yaml")
        step("imu0/sensor.yaml")
        cam = load_cam_yaml(cam_dir / "sensor.yaml")
        step("cam0/sensor.yaml")
        imu = load_imu_csv(imu_dir / "data.csv", imu_calib.rate_hz, repair, counters)
        step("imu0/data.csv")
        cam_tab = _load_cam_table(cam_dir / "data.csv", cam.rate_hz, repair, counters)
        step("cam0/data.csv")

        # image names first: an escape from cam0/data/ is an error whatever else is wrong
        cam_tab.data["path"] = _frame_paths(cam_tab, cam_dir / "data")
        frame_t = cam_tab.data["t"]
        keep = np.ones(frame_t.size, bool)
        extra = {}
        for fname, loader, field in (("exposure.csv", load_exposure_csv, "exposure_ns"),
                                     ("sequence.csv", load_sequence_csv, "counter")):
            p = cam_dir / fname
            if p.is_file():
                vals, have = loader(p, frame_t, cam.rate_hz, repair, counters)
                extra[field] = vals
                if not have.all():            # repair mode only (else an error was raised)
                    _count(counters, f"cam0/{fname}:frames_without_row_dropped",
                           int((~have).sum()))
                    keep &= have
                step(f"cam0/{fname}")
        if not keep.all():
            cam_tab.take(keep)
            extra = {k: v[keep] for k, v in extra.items()}
            frame_t = cam_tab.data["t"]

        tracks = None
        if (cam_dir / "tracks.csv").is_file():
            tracks = load_tracks_csv(cam_dir / "tracks.csv", frame_t, cam.rate_hz, repair,
                                     counters)
            step("cam0/tracks.csv")

        paths = cam_tab.data["path"]
        missing = [i for i, p in enumerate(paths) if p is None]
        _count(counters, "cam0/data.csv:missing_images", len(missing))
        if missing and require_images and tracks is None:
            i = missing[0]
            raise SequenceError(cam_tab.path, int(cam_tab.line[i]),
                                f"{len(missing)} of {len(paths)} image files are missing "
                                f"(first: cam0/data/{cam_tab.data['name'][i]}) and there is no "
                                f"cam0/tracks.csv")
        frames = CameraFrames(t_ns=frame_t, paths=paths, exposure_ns=extra.get("exposure_ns"),
                              counter=extra.get("counter"))

        gt = None
        if ground_truth and gt_path.is_file():
            ref = float(np.median(imu.t_ns)) if len(imu) else None
            gt = load_groundtruth_csv(gt_path, repair, counters, ref_t_ns=ref)
            step("state_groundtruth_estimate0/data.csv")
    finally:
        bar.close()

    return Sequence(root=root, imu=imu, frames=frames, cam=cam, imu_calib=imu_calib,
                    tracks=tracks, gt=gt, name=root.name, counters=counters)


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------

def _num(x) -> str:
    """A float that reads back exactly (repr) and that YAML 1.1 readers see as a number
    ('1e-05' is a string to PyYAML; '1.0e-05' is a float)."""
    x = float(x)
    if not math.isfinite(x):
        raise VioError(f"cannot write non-finite value {x} to sensor.yaml")
    s = repr(x)
    if "e" in s and "." not in s.split("e")[0]:
        m, e = s.split("e")
        s = f"{m}.0e{e}"
    return s


def _rate(x) -> str:
    x = float(x)
    return str(int(x)) if x.is_integer() else _num(x)


def _matrix_yaml(T) -> str:
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise VioError(f"T_BS must be 4x4, got shape {T.shape}")
    rows = [", ".join(_num(v) for v in r) for r in T]
    pad = " " * 9
    return ("T_BS:\n  cols: 4\n  rows: 4\n  data: [" + (",\n" + pad).join(rows) + "]\n")


def _imu_yaml(c: ImuCalib) -> str:
    return ("#Default imu sensor yaml file\n"
            "sensor_type: imu\n"
            "comment: written by vio.datasets.io.write_sequence\n\n"
            "# Sensor extrinsics wrt. the body-frame.\n"
            + _matrix_yaml(c.T_BS) +
            f"rate_hz: {_rate(c.rate_hz)}\n\n"
            "# inertial sensor noise model parameters (static)\n"
            f"gyroscope_noise_density: {_num(c.gyroscope_noise_density)}     "
            "# [ rad / s / sqrt(Hz) ]   ( gyro \"white noise\" )\n"
            f"gyroscope_random_walk: {_num(c.gyroscope_random_walk)}       "
            "# [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )\n"
            f"accelerometer_noise_density: {_num(c.accelerometer_noise_density)}  "
            "# [ m / s^2 / sqrt(Hz) ]   ( accel \"white noise\" )\n"
            f"accelerometer_random_walk: {_num(c.accelerometer_random_walk)}    "
            "# [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )\n")


def _cam_yaml(c: CameraCalib) -> str:
    w, h = (int(v) for v in c.resolution)
    return ("# General sensor definitions.\n"
            "sensor_type: camera\n"
            "comment: written by vio.datasets.io.write_sequence\n\n"
            "# Sensor extrinsics wrt. the body-frame.\n"
            + _matrix_yaml(c.T_BS) +
            "\n# Camera specific definitions.\n"
            f"rate_hz: {_rate(c.rate_hz)}\n"
            f"resolution: [{w}, {h}]\n"
            f"camera_model: {c.camera_model}\n"
            f"intrinsics: [{', '.join(_num(v) for v in c.intrinsics)}] #fu, fv, cu, cv\n"
            f"distortion_model: {c.distortion_model}\n"
            f"distortion_coefficients: [{', '.join(_num(v) for v in c.distortion)}]\n")


def _write_csv(path: Path, header: str, columns: list) -> None:
    """columns: int64 (N,) or float (N,) / (N,k) arrays. Ints as integers, floats as repr
    (shortest text that reads back to the same double)."""
    cols = []
    n = None
    for a in columns:
        a = np.asarray(a)
        a2 = a.reshape(a.shape[0], -1)
        n = a2.shape[0] if n is None else n
        if a2.shape[0] != n:
            raise VioError(f"{path.name}: columns have different lengths ({a2.shape[0]} != {n})")
        if np.issubdtype(a2.dtype, np.integer):
            cols.extend(list(map(str, a2[:, j].tolist())) for j in range(a2.shape[1]))
        else:
            a2 = a2.astype(np.float64)
            cols.extend(list(map(repr, a2[:, j].tolist())) for j in range(a2.shape[1]))
    with open(path, "w", newline="\n") as f:
        f.write(header + "\n")
        if n:
            f.write("\n".join(map(",".join, zip(*cols))))
            f.write("\n")


def _as_int64(a, what) -> np.ndarray:
    a = np.asarray(a)
    if not np.issubdtype(a.dtype, np.integer):
        if not np.all(np.asarray(a, np.float64) == np.round(a)):
            raise VioError(f"{what} must be integers (nanoseconds)")
    return a.astype(np.int64)


def write_sequence(seq: Sequence, root, images: dict | None = None) -> Path:
    """Write seq as ROOT/mav0/... in the FORMATS.md layout and return ROOT.

    Images: images[i] (uint8 array, grey or BGR) is written as cam0/data/<t_ns>.png; else an
    existing seq.frames.paths[i] outside this folder is copied to cam0/data/<t_ns><suffix>;
    else the name <t_ns>.png is listed without a file (allowed when tracks.csv exists).
    exposure.csv, sequence.csv, tracks.csv and the ground truth are written only when present.
    """
    import cv2

    root = Path(root)
    mav = root / "mav0"
    imu_dir, cam_dir = mav / "imu0", mav / "cam0"
    data_dir = cam_dir / "data"
    for d in (imu_dir, data_dir):
        d.mkdir(parents=True, exist_ok=True)
    images = images or {}

    imu = seq.imu
    _write_csv(imu_dir / "data.csv", IMU_HEADER,
               [_as_int64(imu.t_ns, "imu.t_ns"), imu.gyro, imu.accel])
    (imu_dir / "sensor.yaml").write_text(_imu_yaml(seq.imu_calib))

    fr = seq.frames
    t = _as_int64(fr.t_ns, "frames.t_ns")
    M = t.size
    paths = list(fr.paths) if fr.paths is not None else [None] * M
    if len(paths) != M:
        raise VioError(f"frames.paths has {len(paths)} entries for {M} frames")
    bad = [k for k in images if not (isinstance(k, (int, np.integer)) and 0 <= k < M)]
    if bad:
        raise VioError(f"images: frame index {bad[0]!r} out of range (0..{M - 1})")
    data_real = data_dir.resolve()
    names = []
    for i in range(M):
        stamp = int(t[i])
        if i in images:
            img = np.asarray(images[i])
            if img.dtype != np.uint8 or img.ndim not in (2, 3):
                raise VioError(f"images[{i}] must be a 2-D (or HxWx3) uint8 array, got "
                               f"{img.dtype} with shape {img.shape}")
            name = f"{stamp}.png"
            if not cv2.imwrite(str(data_dir / name), img):
                raise VioError(f"could not write {data_dir / name}")
        elif paths[i] is not None and Path(paths[i]).is_file():
            src = Path(paths[i]).resolve()
            if src.is_relative_to(data_real):
                name = src.relative_to(data_real).as_posix()      # already in place
            else:
                name = f"{stamp}{src.suffix or '.png'}"
                shutil.copyfile(src, data_dir / name)
        else:
            name = f"{stamp}.png"
        names.append(name)
    with open(cam_dir / "data.csv", "w", newline="\n") as f:
        f.write(CAM_HEADER + "\n")
        f.writelines(f"{s},{n}\n" for s, n in zip(t.tolist(), names))
    (cam_dir / "sensor.yaml").write_text(_cam_yaml(seq.cam))

    # optional files: written when present in seq, removed when a previous write left one
    gt_file = mav / "state_groundtruth_estimate0" / "data.csv"
    for f, present in ((cam_dir / "exposure.csv", fr.exposure_ns is not None),
                       (cam_dir / "sequence.csv", fr.counter is not None),
                       (cam_dir / "tracks.csv", seq.tracks is not None),
                       (gt_file, seq.gt is not None)):
        if not present and f.is_file():
            f.unlink()
    if fr.exposure_ns is not None:
        _write_csv(cam_dir / "exposure.csv", EXPOSURE_HEADER,
                   [t, _as_int64(fr.exposure_ns, "frames.exposure_ns")])
    if fr.counter is not None:
        _write_csv(cam_dir / "sequence.csv", SEQUENCE_HEADER,
                   [t, _as_int64(fr.counter, "frames.counter")])
    if seq.tracks is not None:
        tr = seq.tracks
        _write_csv(cam_dir / "tracks.csv", TRACKS_HEADER,
                   [_as_int64(tr.t_ns, "tracks.t_ns"), _as_int64(tr.track_id, "tracks.track_id"),
                    np.asarray(tr.uv, np.float64).reshape(-1, 2)])
    if seq.gt is not None:
        g = seq.gt
        cols = [_as_int64(g.t_ns, "gt.t_ns"), g.p, g.q]
        groups = [("v", g.v), ("bg", g.bg), ("ba", g.ba)]     # positional EuRoC columns
        present = [a is not None for _, a in groups]
        n = present.index(False) if False in present else 3
        if any(present[n:]):
            raise VioError(f"gt.{groups[present.index(True, n)][0]} is set but "
                           f"gt.{groups[n][0]} is None (the columns are p, q, v, bg, ba, in order)")
        cols += [a for _, a in groups[:n]]
        ncols = 8 + 3 * (len(cols) - 3)
        gdir = mav / "state_groundtruth_estimate0"
        gdir.mkdir(parents=True, exist_ok=True)
        _write_csv(gdir / "data.csv", ", ".join(_GT_NAMES[:ncols]), cols)
    return root
