"""Dataset formats on disk, all read as the same structured events (no torch, no network).

:func:`open_dataset` (``root``, ``format``) returns a :class:`DatasetSource`: the class
names, the sensor size ``(W, H)`` in pixels, the format's default :class:`Encoding`, the
recordings (:class:`Record`: absolute path, label, subject, split) and
:meth:`DatasetSource.load_events`, which returns one recording as a sorted
:data:`~eevact.eventdata.events.EVENT_DTYPE` array (``t`` in µs, ``p`` True = ON), with events
off the sensor dropped. Formats (:data:`FORMATS`; docs/data-formats.md has the evidence):

``folder``
    eevact's own format (the synthetic benchmark, ``eevact data convert``): ``index.csv``
    (``path,label,subject,split``), ``dataset.json`` (``sensor_size``, ``class_names``,
    ``encoding``, optionally ``flip_labels``) and one ``.npy`` EVENT_DTYPE array per row.
``thu-eact-50``
    THU E-ACT-50 as released: one header-less CSV per recording written by the CeleX-V
    SDK in event-intensity mode, columns ``row (y), col (x), adc, polarity, t`` (the
    dataset's own loader reads columns 1, 0, 4, 3 as x, y, t, p); ``t`` in µs
    (``tOffPixelIncreasing``); polarity ``+1`` = ON, ``−1`` = OFF, ``0`` = "intensity
    unchanged", dropped as the loader does. List files ``train.txt`` / ``test.txt`` hold
    ``relative_path,label`` lines. 1280×800 sensor; default encoding: centre crop
    600×600, downsample 6 → 100×100, 2 ms bins.
``thu-eact-50-chl``
    THU E-ACT-50 CHL: one ``.npy`` array ``N×4`` ``[x, y, t, p]`` per recording (DAVIS346,
    ``t`` in µs, ``p`` 0/1 or −1/+1, ON = ``p > 0``); list files ``train.txt`` /
    ``test.txt`` with ``path label`` lines whose paths may carry a
    ``…/DVS-action-data-npy/`` prefix (stripped; the rest is relative to ``root``).
    346×260 sensor; default encoding: centre crop 260×260, downsample 2 → 130×130.

Both THU formats use the 50 class names of ``thu_eact_50_classes.txt`` (package data) and
take the subject from a file name ``A<action>P<person>…`` (``"P<person>"``), else
``"unknown"``. Recordings are sorted stably by ``t`` on load (the CSVs need not be sorted
and need not start at 0; times are kept as recorded).

Every problem is an :class:`~eevact.errors.InputError` naming the file and, for text
files, the line (1-based, as an editor shows it). :func:`scan_dataset` collects the
problems of the list files instead of stopping at the first (``eevact data inspect``).
"""
from __future__ import annotations

import csv
import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from eevact.errors import InputError
from eevact.eventdata.events import Encoding, size_pair, validate_events

FORMATS = ("folder", "thu-eact-50", "thu-eact-50-chl")

INDEX_FILE = "index.csv"
META_FILE = "dataset.json"
INDEX_COLUMNS = ("path", "label", "subject", "split")
SPLITS = ("train", "test")
#: The list file of each split, in the THU E-ACT-50 and CHL releases.
LIST_FILES = {"train": "train.txt", "test": "test.txt"}
#: The CHL lists' path prefix (``../DVS-action-data-npy/A0P1C0-….npy``), stripped.
CHL_PREFIX = "DVS-action-data-npy/"
CLASSES_RESOURCE = "thu_eact_50_classes.txt"

THU_SENSOR = (1280, 800)
THU_ENCODING = Encoding(THU_SENSOR, (600, 600), 6, bin_us=2000)
CHL_SENSOR = (346, 260)
CHL_ENCODING = Encoding(CHL_SENSOR, (260, 260), 2, bin_us=2000)

#: THU CSV columns (0-based) of the fields used: the CeleX-V SDK writes row, col, adc, polarity, t.
CSV_Y, CSV_X, CSV_P, CSV_T = 0, 1, 3, 4

_SUBJECT = re.compile(r"A\d+P(\d+)")


@dataclass(frozen=True)
class Record:
    """One recording: its absolute path, label, subject, split."""
    path: Path
    label: int
    subject: str
    split: str


# --- the folder format ------------------------------------------------------------------------

def dataset_inputs(name: str, root: str | os.PathLike | None) -> list[tuple[str, Path]]:
    """The index files of the dataset folder ``root`` as a command's ``inputs`` named ``name``
    (:mod:`eevact.paths`): what a command reads before any recording (the recordings' names
    come from the index)."""
    return [] if root is None else [(name, Path(root) / f) for f in (INDEX_FILE, META_FILE)]


def read_meta(root) -> dict:
    """``dataset.json`` of a dataset folder, checked: ``sensor_size``, ``class_names``,
    ``encoding`` (for the same sensor) and, if present, ``flip_labels`` (a permutation)."""
    path = Path(root) / META_FILE
    if not path.is_file():
        raise InputError(f"{path} not found (is {root} a dataset folder?)")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read JSON: {exc}") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: expected a JSON object")
    for key in ("sensor_size", "class_names", "encoding"):
        if key not in meta:
            raise InputError(f"{path}: missing key {key!r}")
    try:
        sensor = size_pair("sensor_size", meta["sensor_size"])
        encoding = Encoding.from_dict(meta["encoding"])
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    if encoding.sensor_size != sensor:
        raise InputError(f"{path}: encoding sensor_size {list(encoding.sensor_size)} differs from "
                         f"sensor_size {list(sensor)}")
    names = meta["class_names"]
    if (not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names)
            or len(set(names)) != len(names)):
        raise InputError(f"{path}: class_names must be a non-empty list of distinct names")
    flips = meta.get("flip_labels", list(range(len(names))))
    if (not isinstance(flips, list) or not all(isinstance(f, int) and not isinstance(f, bool) for f in flips)
            or sorted(flips) != list(range(len(names)))):
        raise InputError(f"{path}: flip_labels must be a permutation of the {len(names)} labels")
    return meta


def _parse_label(text: str, n_classes: int) -> tuple[int, str | None]:
    """``(label, None)`` for an integer in ``0..n_classes − 1``, else ``(−1, problem)``."""
    try:
        label = int(text)
    except ValueError:
        return -1, f"label {text!r} is not an integer"
    if not 0 <= label < n_classes:
        return -1, f"label {label} outside 0..{n_classes - 1}"
    return label, None


def _scan_index(root: Path, n_classes: int) -> tuple[list[tuple[Record, str]], list[str]]:
    """The rows of ``index.csv`` as ``(record, "index.csv line N")`` and the problems of
    the others (one line each); a missing file or header is the only problem then."""
    path = root / INDEX_FILE
    if not path.is_file():
        return [], [f"{path} not found (is {root} a dataset folder?)"]
    found, problems = [], []
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        missing = [c for c in INDEX_COLUMNS if c not in (reader.fieldnames or ())]
        if missing:
            return [], [f"{path}: line 1 lacks column(s) {', '.join(missing)} "
                        f"(need {','.join(INDEX_COLUMNS)})"]
        for row in reader:
            where = f"{path} line {reader.line_num}"
            if any(row.get(c) in (None, "") for c in INDEX_COLUMNS):
                problems.append(f"{where}: every row needs {','.join(INDEX_COLUMNS)}")
                continue
            label, problem = _parse_label(row["label"], n_classes)
            if problem:
                problems.append(f"{where}: {problem}")
                continue
            if row["split"] not in SPLITS:
                problems.append(f"{where}: split {row['split']!r} is not one of {', '.join(SPLITS)}")
                continue
            file = (root / row["path"]).resolve()
            if not file.is_file():
                problems.append(f"{where}: recording {file} not found")
                continue
            found.append((Record(file, label, row["subject"], row["split"]), where))
    if not found and not problems:
        problems.append(f"{path} lists no recordings")
    return found, problems


def read_index(root) -> list[Record]:
    """The rows of ``index.csv``, checked against ``dataset.json`` and the files on disk.

    Errors name ``index.csv``'s line number (the header is line 1).
    """
    root = Path(root)
    if not (root / INDEX_FILE).is_file():
        raise InputError(f"{root / INDEX_FILE} not found (is {root} a dataset folder?)")
    found, problems = _scan_index(root, len(read_meta(root)["class_names"]))
    if problems:
        raise InputError(problems[0])
    return [r for r, _ in found]


def load_events(path, sensor_size=None) -> np.ndarray:
    """One ``.npy`` recording: ``np.load(allow_pickle=False)``, then
    :func:`~eevact.eventdata.events.validate_events` (out-of-sensor events dropped when
    ``sensor_size`` is given). Errors name the path."""
    return _load_npy_structured(path, sensor_size)[0]


def _load_npy_structured(path, sensor_size) -> tuple[np.ndarray, dict]:
    try:
        events = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: cannot load events: {exc}") from None
    try:
        return validate_events(events, sensor_size)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


# --- THU E-ACT-50 CSV ----------------------------------------------------------------------------

def _parse_int_csv(buf, slot, out, line_of_row):
    """One pass over the bytes of a comma-separated text file of integers.

    ``slot[c]`` is the column of ``out`` that field ``c`` goes to, or −1 for a field
    that is skipped; every line needs at least ``slot.size`` fields (later ones are only
    counted). Blank lines
    and spaces / tabs / CR around fields are skipped; ``12.0`` reads as 12. Returns
    ``(rows, err_line, err_code, err_field, n_fields)``; ``err_code`` 0 = fine, 1 = not an
    integer, 2 = field count differs from the first line's, 3 = beyond int64, 4 = a
    fraction, 5 = fewer fields than needed. ``line_of_row[r]`` is row ``r``'s line.
    """
    n = buf.size
    need = slot.size
    limit = np.int64(9223372036854775807)
    i = 0
    line = 1
    row = 0
    n_fields = -1
    while i < n:
        j = i
        while j < n and (buf[j] == 32 or buf[j] == 9 or buf[j] == 13):
            j += 1
        if j >= n:
            break
        if buf[j] == 10:
            i = j + 1
            line += 1
            continue
        i = j
        fld = 0
        while True:
            while i < n and (buf[i] == 32 or buf[i] == 9 or buf[i] == 13):
                i += 1
            if fld < need and slot[fld] >= 0:
                neg = False
                if i < n and (buf[i] == 45 or buf[i] == 43):
                    neg = buf[i] == 45
                    i += 1
                v = np.int64(0)
                digits = 0
                while i < n and buf[i] >= 48 and buf[i] <= 57:
                    d = np.int64(buf[i]) - 48
                    if v > (limit - d) // 10:
                        return row, line, 3, fld, n_fields
                    v = v * 10 + d
                    digits += 1
                    i += 1
                if i < n and buf[i] == 46:
                    i += 1
                    while i < n and buf[i] == 48:
                        i += 1
                    if i < n and buf[i] >= 49 and buf[i] <= 57:
                        return row, line, 4, fld, n_fields
                while i < n and (buf[i] == 32 or buf[i] == 9 or buf[i] == 13):
                    i += 1
                if digits == 0 or (i < n and buf[i] != 44 and buf[i] != 10):
                    return row, line, 1, fld, n_fields
                out[row, slot[fld]] = -v if neg else v
            else:
                while i < n and buf[i] != 44 and buf[i] != 10:
                    i += 1
            fld += 1
            if i >= n or buf[i] == 10:
                break
            i += 1
        if fld < need:
            return row, line, 5, fld, n_fields
        if n_fields < 0:
            n_fields = fld
        elif fld != n_fields:
            return row, line, 2, fld, n_fields
        line_of_row[row] = line
        row += 1
        if i < n:
            i += 1
            line += 1
    return row, 0, 0, 0, n_fields


_KERNEL = []


def _csv_kernel():
    """:func:`_parse_int_csv` compiled by numba (imported here, not at module import, so that
    ``eevact --help`` stays fast; the machine code is cached on disk after the first use)."""
    if not _KERNEL:
        import numba
        _KERNEL.append(numba.njit(cache=True, nogil=True)(_parse_int_csv))
    return _KERNEL[0]


def read_int_csv(path, columns) -> tuple[np.ndarray, np.ndarray]:
    """Integer columns of a header-less comma-separated file, fast (one compiled pass).

    Returns ``(values int64 (rows, len(columns)), lines int64 (rows,))``: ``values[r, k]``
    is field ``columns[k]`` (0-based) of data row ``r``, which is line ``lines[r]`` of
    the file. Every line needs the same number of fields; errors name path and line.
    """
    path = Path(path)
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc}") from None
    columns = [int(c) for c in columns]
    slot = np.full(max(columns) + 1, -1, dtype=np.int64)
    slot[columns] = np.arange(len(columns))
    max_rows = int(np.count_nonzero(buf == 10)) + 1
    out = np.empty((max_rows, len(columns)), dtype=np.int64)
    lines = np.empty(max_rows, dtype=np.int64)
    rows, err_line, code, fld, n_fields = _csv_kernel()(buf, slot, out, lines)
    if code:
        what = {1: f"field {fld + 1} is not an integer",
                2: f"has {fld} fields, the first data line has {n_fields}",
                3: f"field {fld + 1} does not fit int64",
                4: f"field {fld + 1} is not an integer (it has a fraction)",
                5: f"has {fld} field(s), need at least {slot.size}"}[code]
        raise InputError(f"{path} line {err_line}: {what}")
    if rows == 0:
        raise InputError(f"{path}: empty file (no data lines)")
    return out[:rows], lines[:rows]


def load_thu_csv(path, sensor_size=THU_SENSOR) -> tuple[np.ndarray, dict]:
    """One THU E-ACT-50 CSV as sorted EVENT_DTYPE events (module docstring), and stats.

    ``x = col 1``, ``y = col 0``, ``t = col 4`` (µs), ``p = col 3``: ``+1`` → ON, ``−1`` →
    OFF, ``0`` dropped; any other polarity, a negative time or a malformed line is an
    error naming the line. Stable sort by ``t`` (equal times keep file order); events
    off the ``sensor_size`` sensor are dropped. Stats: ``rows``, ``dropped_polarity_0``,
    ``dropped_out_of_range``, ``events``.
    """
    values, lines = read_int_csv(path, (CSV_X, CSV_Y, CSV_T, CSV_P))
    x, y, t, p = values.T
    bad = (p < -1) | (p > 1)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise InputError(f"{path} line {lines[r]}: polarity {p[r]} is not -1, 0 or 1")
    if (t < 0).any():
        r = int(np.flatnonzero(t < 0)[0])
        raise InputError(f"{path} line {lines[r]}: negative timestamp {t[r]} µs")
    keep = p != 0
    stats = {"rows": int(p.size), "dropped_polarity_0": int(p.size - keep.sum())}
    if not keep.any():
        raise InputError(f"{path}: no events: all {p.size} rows have polarity 0")
    order = np.argsort(t[keep], kind="stable")
    events = np.empty(order.size, dtype=[("x", "<i8"), ("y", "<i8"), ("t", "<i8"), ("p", "?")])
    events["x"], events["y"], events["t"] = x[keep][order], y[keep][order], t[keep][order]
    events["p"] = p[keep][order] > 0
    out, vstats = validate_events(events, sensor_size)
    stats["dropped_out_of_range"] = vstats["dropped_out_of_range"]
    stats["events"] = int(out.size)
    return out, stats


# --- THU E-ACT-50 CHL .npy -----------------------------------------------------------------------

def load_chl_npy(path, sensor_size=CHL_SENSOR) -> tuple[np.ndarray, dict]:
    """One CHL ``.npy`` (``N×4`` ``[x, y, t, p]``, or a structured x/y/t/p array) as sorted
    EVENT_DTYPE events and stats: ``p > 0`` → ON (0/1 and −1/+1 both work), ``t`` µs,
    stable sort by ``t``, off-sensor events dropped. Errors name the path."""
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: cannot load events: {exc}") from None
    if data.dtype.names is None:
        if data.ndim != 2 or data.shape[1] < 4 or data.dtype.kind not in "biuf":
            raise InputError(f"{path}: expected a numeric N×4 array [x, y, t, p], got shape "
                             f"{data.shape} dtype {data.dtype}")
        events = np.empty(data.shape[0], dtype=[(f, data.dtype) for f in ("x", "y", "t", "p")])
        for k, name in enumerate(("x", "y", "t", "p")):
            events[name] = data[:, k]
    else:
        events = data
    try:
        if events.size and events.dtype.names is not None and "t" in events.dtype.names:
            events = events[np.argsort(events["t"], kind="stable")]
        out, vstats = validate_events(events, sensor_size)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    return out, {"rows": int(events.size), "dropped_polarity_0": 0,
                 "dropped_out_of_range": vstats["dropped_out_of_range"], "events": int(out.size)}


# --- list files ------------------------------------------------------------------------------------

def thu_class_names() -> list[str]:
    """The 50 THU E-ACT-50 class names (``thu_eact_50_classes.txt``: ``id<TAB>name``, ids 0..49)."""
    text = resources.files("eevact.eventdata").joinpath(CLASSES_RESOURCE).read_text(encoding="utf-8")
    names = {}
    for line in text.splitlines():
        if line.strip() and not line.startswith("#"):
            label, name = line.split("\t", 1)
            names[int(label)] = name.strip()
    return [names[i] for i in range(len(names))]


def subject_of(path: str) -> str:
    """``"P<n>"`` from a THU file name ``A<action>P<n>…`` (the name first, then the whole
    path; ``P03`` → ``"P3"``), else ``"unknown"``."""
    for text in (Path(path).name, str(path)):
        m = _SUBJECT.search(text)
        if m:
            return f"P{int(m.group(1))}"
    return "unknown"


def _scan_lists(root: Path, fmt: str, n_classes: int) -> tuple[list[tuple[Record, str]], list[str]]:
    """The entries of ``train.txt`` / ``test.txt`` as ``(record, "train.txt line N")`` and
    the problems of the others. THU: ``relative_path,label``; CHL: ``path label``."""
    found, problems = [], []
    for split, name in LIST_FILES.items():
        path = root / name
        if not path.is_file():
            problems.append(f"{path} not found (the {split} list of a {fmt} download)")
            continue
        try:
            text = path.read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError) as exc:
            problems.append(f"{path}: cannot read: {exc}")
            continue
        listed = 0
        for number, line in enumerate(text.splitlines(), 1):
            line = line.strip()
            if not line:
                continue
            where = f"{path} line {number}"
            parts = line.rsplit(",", 1) if fmt == "thu-eact-50" else line.rsplit(None, 1)
            shape = "relative_path,label" if fmt == "thu-eact-50" else "path label"
            if len(parts) != 2 or not parts[0].strip():
                problems.append(f"{where}: expected '{shape}', got {line!r}")
                continue
            rel, label_text = parts[0].strip().replace("\\", "/"), parts[1].strip()
            label, problem = _parse_label(label_text, n_classes)
            if problem:
                problems.append(f"{where}: {problem}")
                continue
            if fmt == "thu-eact-50-chl" and CHL_PREFIX in rel:
                rel = rel.split(CHL_PREFIX)[-1]
            file = (root / rel).resolve()
            listed += 1
            if not file.is_file():
                problems.append(f"{where}: recording {file} not found")
                continue
            found.append((Record(file, label, subject_of(rel), split), where))
        if listed == 0 and not any(p.startswith(f"{path} line") for p in problems):
            problems.append(f"{path} lists no recordings")
    return found, problems


# --- the source ------------------------------------------------------------------------------------

@dataclass
class DatasetSource:
    """An opened dataset (module docstring): what :class:`~eevact.eventdata.dataset.EventDataset`,
    training, evaluation and ``eevact data inspect`` read. ``meta`` is ``dataset.json``
    for the folder format and the same keys (sensor_size, class_names, encoding,
    flip_labels, format) for the others; ``where[i]`` is the list line of ``records[i]``."""
    root: Path
    format: str
    class_names: list[str]
    sensor_size: tuple[int, int]
    encoding: Encoding
    flip_labels: list[int]
    records: list[Record]
    meta: dict = field(repr=False)
    where: list[str] = field(default_factory=list, repr=False)

    def load_events(self, record: Record) -> np.ndarray:
        """``record``'s events: sorted EVENT_DTYPE, off-sensor events dropped."""
        return self.load_events_with_stats(record)[0]

    def load_events_with_stats(self, record: Record) -> tuple[np.ndarray, dict]:
        """:meth:`load_events` plus ``{"rows", "dropped_polarity_0", "dropped_out_of_range", "events"}``."""
        path = Path(record.path)
        if not path.is_file():
            raise InputError(f"{path}: recording not found")
        if self.format == "thu-eact-50":
            return load_thu_csv(path, self.sensor_size)
        if self.format == "thu-eact-50-chl":
            return load_chl_npy(path, self.sensor_size)
        events, vstats = _load_npy_structured(path, self.sensor_size)
        return events, {"rows": vstats["events"], "dropped_polarity_0": 0,
                        "dropped_out_of_range": vstats["dropped_out_of_range"], "events": int(events.size)}

    def list_files(self) -> list[Path]:
        """The files that say which recordings and labels the dataset has."""
        if self.format == "folder":
            return [self.root / INDEX_FILE, self.root / META_FILE]
        return [self.root / name for name in LIST_FILES.values()]

    def fingerprint(self) -> str:
        """sha256 over the list files (name + bytes; folder: ``index.csv``, ``dataset.json``,
        the same digest as before formats existed) and, for the THU formats, the format name
        and class names."""
        h = hashlib.sha256()
        for p in self.list_files():
            if p.is_file():
                h.update(p.name.encode())
                h.update(p.read_bytes())
        if self.format != "folder":
            h.update(json.dumps({"format": self.format, "class_names": self.class_names}).encode())
        return h.hexdigest()


def _check_format(fmt) -> str:
    if fmt not in FORMATS:
        raise InputError(f"unknown dataset format {fmt!r} (choose from {', '.join(FORMATS)})")
    return fmt


def scan_dataset(root, format: str = "folder") -> tuple[DatasetSource | None, list[str]]:
    """Opens what can be opened and lists every problem of the index / list files (one line
    each, naming path and line) instead of raising: ``(source or None, problems)``. The
    source holds the well-formed entries. None when the metadata itself is unusable
    (folder: ``dataset.json``)."""
    fmt = _check_format(format)
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"dataset folder {root} does not exist")
    if fmt == "folder":
        try:
            meta = read_meta(root)
        except InputError as exc:
            hint = ""
            if not (root / META_FILE).exists() and (root / LIST_FILES["train"]).is_file():
                hint = f"; {root} has {LIST_FILES['train']}: try --format thu-eact-50 or thu-eact-50-chl"
            return None, [f"{exc}{hint}"]
        names = list(meta["class_names"])
        found, problems = _scan_index(root, len(names))
        sensor = size_pair("sensor_size", meta["sensor_size"])
        encoding = Encoding.from_dict(meta["encoding"])
        flips = list(meta.get("flip_labels", range(len(names))))
    else:
        names = thu_class_names()
        found, problems = _scan_lists(root, fmt, len(names))
        encoding = THU_ENCODING if fmt == "thu-eact-50" else CHL_ENCODING
        sensor = encoding.sensor_size
        flips = list(range(len(names)))
        meta = {"format": fmt, "sensor_size": list(sensor), "class_names": names,
                "encoding": encoding.to_dict(), "flip_labels": flips}
    source = DatasetSource(root=root, format=fmt, class_names=names, sensor_size=sensor,
                           encoding=encoding, flip_labels=flips, records=[r for r, _ in found],
                           meta=meta, where=[w for _, w in found])
    return source, problems


def open_dataset(root, format: str = "folder") -> DatasetSource:
    """The dataset at ``root`` in ``format`` (:data:`FORMATS`). InputError, naming path and
    line, for an unknown format, a missing or malformed index / list file, a label out of
    range or a listed recording that is not there."""
    source, problems = scan_dataset(root, format)
    if problems:
        raise InputError(problems[0])
    return source
