"""The export artifact: one HDF5 file holding a whole :class:`~eevact.quantize.ir.IntNetwork`.

Layout (``docs/artifact-format.md`` is the full specification)::

    /                 attrs format="eevact-ir", format_version=2, dt_us, tool_version,
                      source_sha256, created_by
    /nodes/<name>     one group per node; attrs type (IR class name), order (position in
                      the node list); every array field a dataset (int64), every integer or
                      shape field an attribute (int64 scalar or 1-D int64 array)
    /edges            (E, 2) UTF-8 strings: (source, target), in order (concat order!)
    /recurrent_edges  (R, 2) UTF-8 strings: edges that close a cycle (version 2; R may be 0)
    /meta/class_names (N,) UTF-8 strings
    /meta/encoding, /meta/scales, /meta/metadata, /meta/quant_report
                      scalar UTF-8 strings holding JSON (quant_report only when given)

Reading validates the file completely (format, version, every field, every integer range
through :meth:`IntNetwork.validate`) and raises :class:`InputError` naming the file and the
problem; a round trip is exact (node and edge order, int64 arrays, ints, tuples).

Version 1 files (eevact before recurrent edges) still load: they have no
``/recurrent_edges``, and a node field added since (e.g. ``LIReadout.early_on``) takes the
value that reproduces version 1's behaviour, its dataclass default (``early_on = 1``,
the initial states 0). An initial state (role ``"initial"``, e.g. ``EGU.c_init``) absent
from a version 2 file is 0 too: such a file was written before the field existed, when
that state started at 0. So is a config field added within version 2 (:data:`ADDED_IN_VERSION_2`:
``state_bits`` 24, ``rest_steps`` 0, a LIF's ``reset_interval`` 0: no periodic reset, an
Input's ``min_count`` 0: counts, a Dense's ``delay`` 0: no synaptic delay beyond its one
step).
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import typing
from pathlib import Path

import h5py
import numpy as np

from eevact import __version__
from eevact.atomic import atomic_path
from eevact.errors import InputError
from eevact.quantize import ir
from eevact.quantize.ir import NODE_TYPES, IntNetwork, node_fields

FORMAT = "eevact-ir"
FORMAT_VERSION = 2
#: Config fields added within version 2, read as their default from a file that lacks them.
ADDED_IN_VERSION_2 = {"state_bits", "rest_steps", "M_rest", "reset_interval", "reset_offset",
                      "min_count", "delay"}
#: Versions this eevact reads.
READ_VERSIONS = (1, 2)
_STR = h5py.string_dtype(encoding="utf-8")
_JSON_FIELDS = ("encoding", "scales", "metadata")


@functools.cache
def _field_kinds(cls: type) -> dict[str, str]:
    """``{field: "array" | "tuple" | "int"}`` from the IR dataclass's type hints."""
    kinds = {}
    hints = typing.get_type_hints(cls, vars(ir))
    for name in (f.name for f in dataclasses.fields(cls)):
        hint = hints[name]
        if hint is np.ndarray:
            kinds[name] = "array"
        elif typing.get_origin(hint) is tuple:
            kinds[name] = "tuple"
        elif hint is int:
            kinds[name] = "int"
        else:
            raise TypeError(f"IR field {cls.__name__}.{name} has a type ({hint}) the artifact cannot store")
    return kinds


def _kinds(type_name: str) -> dict[str, str]:
    return _field_kinds(NODE_TYPES[type_name])


def _edge_table(edges) -> np.ndarray:
    return np.array(edges, dtype=object).reshape(-1, 2)


def write_artifact(path: str | os.PathLike, net: IntNetwork, *, report: dict | None) -> Path:
    """Writes ``net`` (validated first) and an optional quantization report to ``path`` atomically."""
    net.validate()
    path = Path(path)
    meta = net.metadata
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["format_version"] = np.int64(FORMAT_VERSION)
            f.attrs["dt_us"] = np.int64(net.dt_us)
            f.attrs["tool_version"] = str(meta.get("tool_version", __version__))
            f.attrs["source_sha256"] = str(meta.get("source_sha256", ""))
            f.attrs["created_by"] = str(meta.get("created_by", f"eevact {__version__}"))
            nodes = f.create_group("nodes")
            for order, (name, node) in enumerate(net.nodes.items()):
                if "/" in name or name in ("", ".", ".."):
                    raise ValueError(f"node name {name!r} cannot be an HDF5 group name")
                g = nodes.create_group(name)
                type_name = type(node).__name__
                g.attrs["type"] = type_name
                g.attrs["order"] = np.int64(order)
                for key, value in node_fields(node).items():
                    kind = _kinds(type_name)[key]
                    if kind == "array":
                        g.create_dataset(key, data=np.asarray(value, dtype=np.int64))
                    elif kind == "tuple":
                        g.attrs[key] = np.asarray(value, dtype=np.int64).reshape(-1)
                    else:
                        g.attrs[key] = np.int64(value)
            f.create_dataset("edges", data=_edge_table(net.edges), dtype=_STR)
            f.create_dataset("recurrent_edges", data=_edge_table(net.recurrent_edges), dtype=_STR)
            m = f.create_group("meta")
            m.create_dataset("class_names", data=np.array(net.class_names, dtype=object), dtype=_STR)
            for key in _JSON_FIELDS:
                m.create_dataset(key, data=json.dumps(getattr(net, key), sort_keys=False), dtype=_STR)
            if report is not None:
                m.create_dataset("quant_report", data=json.dumps(report), dtype=_STR)
    return path


def _read_int(g: h5py.Group, key: str, where: str) -> int:
    if key not in g.attrs:
        raise KeyError(f"{where} lacks attribute {key!r}")
    value = np.asarray(g.attrs[key])
    if value.shape != () or value.dtype.kind not in "iu":
        raise ValueError(f"{where} attribute {key!r} is not an integer scalar")
    return int(value)


def _read_node(g: h5py.Group, name: str, version: int):
    where = f"node {name!r}"
    type_name = g.attrs.get("type")
    if not isinstance(type_name, str) or type_name not in NODE_TYPES:
        raise ValueError(f"{where} has unknown type {type_name!r} (known: {', '.join(NODE_TYPES)})")
    values = {}
    defaults = {f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory()
                for f in dataclasses.fields(NODE_TYPES[type_name])
                if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING}
    initial = {k for k, m in ir.parameter_fields(NODE_TYPES[type_name]).items()
               if m["role"] == "initial"}
    for key, kind in _kinds(type_name).items():
        if (version == 1 or key in initial or key in ADDED_IN_VERSION_2) and key in defaults \
                and key not in g and key not in g.attrs:
            # a field added after version 1, or an initial state or a state width added
            # within version 2 (a file written before it meant the default: 0, 24 bits)
            values[key] = defaults[key]
        elif kind == "array":
            if key not in g or not isinstance(g[key], h5py.Dataset):
                raise KeyError(f"{where} lacks dataset {key!r}")
            data = np.asarray(g[key][()])
            if data.dtype.kind not in "iu":
                raise ValueError(f"{where} dataset {key!r} is not integer ({data.dtype})")
            values[key] = data.astype(np.int64)
        elif kind == "tuple":
            if key not in g.attrs:
                raise KeyError(f"{where} lacks attribute {key!r}")
            data = np.asarray(g.attrs[key])
            if data.ndim != 1 or data.dtype.kind not in "iu":
                raise ValueError(f"{where} attribute {key!r} is not a 1-D integer array")
            values[key] = tuple(int(v) for v in data)
        else:
            values[key] = _read_int(g, key, where)
    return NODE_TYPES[type_name](**values)


def _read_edges(f: h5py.File, key: str) -> np.ndarray:
    raw = f[key].asstr()[()]
    if raw.size == 0:
        return np.zeros((0, 2), dtype=object)
    if raw.ndim != 2 or raw.shape[1] != 2:
        raise ValueError(f"/{key} has shape {raw.shape}, expected (E, 2)")
    return raw


def _read_json(m: h5py.Group, key: str):
    if key not in m:
        raise KeyError(f"meta lacks {key!r}")
    return json.loads(m[key].asstr()[()])


def _open(path: Path) -> h5py.File:
    if not path.is_file():
        raise InputError(f"artifact {path} does not exist")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"artifact {path} is not a readable HDF5 file "
                         f"({str(exc).splitlines()[0] if str(exc) else 'corrupt'})") from exc


def _check_header(f: h5py.File, path: Path) -> int:
    fmt = f.attrs.get("format")
    if fmt != FORMAT:
        raise InputError(f"artifact {path} has format {fmt!r}, expected {FORMAT!r}")
    version = f.attrs.get("format_version")
    if version is None or np.asarray(version).dtype.kind not in "iu" or int(version) not in READ_VERSIONS:
        raise InputError(f"artifact {path} has format_version {version!r}, this eevact reads "
                         f"{', '.join(str(v) for v in READ_VERSIONS)}")
    return int(version)


def read_artifact(path: str | os.PathLike) -> IntNetwork:
    """Loads and validates an artifact; InputError names the file and what is wrong."""
    path = Path(path)
    f = _open(path)
    try:
        with f:
            version = _check_header(f, path)
            dt_us = _read_int(f, "dt_us", "root")
            if "nodes" not in f:
                raise KeyError("no /nodes group")
            entries = []
            for name, g in f["nodes"].items():
                entries.append((_read_int(g, "order", f"node {name!r}"), name, _read_node(g, name, version)))
            entries.sort(key=lambda e: e[0])
            if [e[0] for e in entries] != list(range(len(entries))):
                raise ValueError("node order attributes are not 0..N-1")
            if "edges" not in f:
                raise KeyError("no /edges dataset")
            edges_raw = _read_edges(f, "edges")
            if version >= 2 and "recurrent_edges" not in f:
                raise KeyError("no /recurrent_edges dataset")
            recurrent_raw = _read_edges(f, "recurrent_edges") if version >= 2 else []
            if "meta" not in f:
                raise KeyError("no /meta group")
            m = f["meta"]
            if "class_names" not in m:
                raise KeyError("meta lacks 'class_names'")
            class_names = [str(c) for c in m["class_names"].asstr()[()]]
            extra = {key: _read_json(m, key) for key in _JSON_FIELDS}
            net = IntNetwork(nodes={name: node for _, name, node in entries},
                             edges=[(str(s), str(t)) for s, t in edges_raw], dt_us=dt_us,
                             class_names=class_names,
                             recurrent_edges=[(str(s), str(t)) for s, t in recurrent_raw], **extra)
    except InputError:
        raise
    except (KeyError, ValueError, TypeError, OSError, json.JSONDecodeError) as exc:
        # h5py reports a truncated or damaged file as OSError/KeyError at first access
        raise InputError(f"artifact {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from exc
    try:
        net.validate()
    except ValueError as exc:
        raise InputError(f"artifact {path}: {exc}") from exc
    return net


def read_report(path: str | os.PathLike) -> dict | None:
    """The quantization report stored with the artifact (``None`` when it has none)."""
    path = Path(path)
    f = _open(path)
    try:
        with f:
            _check_header(f, path)
            m = f.get("meta")
            if m is None or "quant_report" not in m:
                return None
            return _read_json(m, "quant_report")
    except InputError:
        raise
    except (KeyError, ValueError, OSError, json.JSONDecodeError) as exc:
        raise InputError(f"artifact {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from exc
