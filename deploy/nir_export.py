"""The float network as a NIR graph (``eevact export-nir``; docs/nir.md has the mapping table).

NIR (the Neuromorphic Intermediate Representation, package ``nir``) describes neurons as
continuous-time ODEs and leaves the time step to the simulator that loads the file. Our
units are discrete maps with one step per encoding bin of ``dt`` seconds; forward Euler at
that ``dt`` turns NIR's leaky integrator ``τ·dv/dt = (v_leak − v) + R·I`` into

    v[t] = (1 − dt/τ)·v[t−1] + (dt/τ)·R·I[t],

which is our ``v = α·v + (1 − α)·x`` exactly when ``τ = dt/(1 − α)``, ``R = 1`` and
``v_leak = 0``. So every PLIF layer becomes a ``nir.LIF`` and the readout's leaky
integrators a ``nir.LI`` with those parameters (``τ`` in seconds), and a simulator that
integrates with forward Euler at ``dt`` (stored in the graph's metadata) reproduces them.

Node by node (names are the model's module names)::

    input (2, H, W)
    common.conv   Conv2d, batch norm folded in (weight and bias)   → common.lif   LIF (C, H', W')
    ventral.i.conv / ventral.i.lif, dorsal.i.conv / dorsal.i.lif   (the same pair per layer)
    ventral.flatten, dorsal.flatten    Flatten (C, H, W) → (C·H·W,), C order as torch's flatten
    fusion.ventral, fusion.dorsal      Affine: the fusion weight's columns of that stream;
                                       the layer's bias sits in the first stream's Affine
    fusion.lif     LIF (fusion,)       both Affines feed it: NIR sums a node's inputs, which
                                       is ``W·concat(a, b) = W_a·a + W_b·b``
    readout.linear Affine → readout.li LI (n_classes,) → output

Not written: dropout (the identity at inference) and batch norm as a node (folded). What NIR
has no primitive for is refused with an :class:`~eevact.errors.InputError` that names every
such layer (:func:`unsupported_parts`): adLIF's adaptation state and the EGU/EGRU gates.
The integer network is not written either: its rules (truncating shifts, saturation, the
wrapped 24-bit current, a one-step delay per synapse) have no NIR primitive (docs/nir.md).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from eevact.errors import InputError
from eevact.train.neurons import ADLIF, PLIF

#: The spike and reset rule of our PLIF, which NIR's LIF states as ``v > v_threshold``.
SPIKE_RULE = "spike where v >= v_threshold (NIR's LIF says v > v_threshold), then v = v_reset = 0"
#: Why each refused fusion unit cannot be written, as the refusal and the docs say it.
NO_PRIMITIVE = {
    "egu": "EGU has no NIR primitive (sigmoid update gate multiplying the state, graded events "
           "c*H(c - theta), reset by subtracting the last event)",
    "egru": "EGRU has no NIR primitive (sigmoid update and reset gates, tanh candidate, "
            "recurrent weights on its own graded events, reset by subtracting the threshold)",
}


@dataclass(frozen=True)
class NirMapping:
    """How a float unit's layer is written: its NIR node ``<layer>.<suffix>`` is
    ``node(unit, shape, dt)``; or, with ``node`` None, ``refusal`` says why NIR cannot hold
    it (the one-line error names the layers and this reason)."""
    suffix: str = ""
    node: Callable | None = None
    refusal: str = ""


#: The NIR mapping or refusal of each float unit module (:mod:`eevact.train.units`).
NIR_UNITS: dict[type, NirMapping] = {}


def maps_to_nir(module: type, mapping: NirMapping) -> None:
    """Registers ``mapping`` for the float unit ``module``."""
    NIR_UNITS[module] = mapping


def _mapping(model) -> NirMapping:
    """The NIR mapping of the model's spiking unit; a unit with none is refused by name."""
    unit = model.common.neuron
    return NIR_UNITS.get(type(unit), NirMapping(
        refusal=f"{type(unit).__name__} declares no NIR mapping (eevact.deploy.nir_export.maps_to_nir)"))


def unsupported_parts(model) -> list[str]:
    """``"layer: why"`` for every layer of ``model`` (a TwoStreamNet) that NIR cannot express,
    the conv layers in forward order, then the fusion layer; empty for a PLIF network with a
    dense fusion."""
    config = model.config
    parts = []
    mapping = _mapping(model)
    if mapping.node is None:
        names = [name for name, _ in _conv_layers(model)]
        if config.fusion_unit == "dense":
            names.append("fusion")
        parts.append(f"{', '.join(names)}: {mapping.refusal}")
    if config.fusion_unit != "dense":
        parts.append(f"fusion: {NO_PRIMITIVE[config.fusion_unit]}")
    return parts


def check_exportable(model) -> None:
    """InputError (one line) naming every layer :func:`unsupported_parts` finds, if any."""
    parts = unsupported_parts(model)
    if parts:
        raise InputError(f"{'; '.join(parts)}; eevact export-nir writes PLIF networks with a "
                         f"dense fusion only (model: {model.config.variant})")


def _conv_layers(model) -> list[tuple[str, object]]:
    """``(name, ConvSpiking)`` in forward order: common, then each stream's layers."""
    layers = [("common", model.common)]
    for stream in ("ventral", "dorsal"):
        layers += [(f"{stream}.{i}", layer) for i, layer in enumerate(getattr(model, stream))]
    return layers


def _f32(values) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(values, dtype=np.float64), dtype=np.float32)


def decay(alpha, dt: float) -> np.ndarray:
    """``τ = dt/(1 − α)`` in seconds: the time constant whose forward-Euler step at ``dt``
    is the per-step decay ``α`` (float64 in, float64 out)."""
    alpha = np.asarray(alpha, dtype=np.float64)
    return dt / (1.0 - alpha)


def lif_node(unit, shape: tuple[int, ...], dt: float):
    """A PLIF layer of ``shape`` as ``nir.LIF``: ``τ = dt/(1 − α)``, ``r = 1``, ``v_leak = 0``,
    ``v_threshold = θ``, ``v_reset = 0`` (NIR wants one value per neuron)."""
    import nir

    alpha, theta = float(unit.alpha.detach()), float(unit.theta)
    full = np.ones(shape, dtype=np.float64)
    return nir.LIF(tau=_f32(full * decay(alpha, dt)), r=_f32(full), v_leak=_f32(0 * full),
                   v_threshold=_f32(full * theta), v_reset=_f32(0 * full),
                   metadata={"alpha": alpha, "spike_rule": SPIKE_RULE})


maps_to_nir(PLIF, NirMapping(suffix="lif", node=lif_node))
maps_to_nir(ADLIF, NirMapping(refusal="adLIF's adaptation state w (w = beta*w + (1-beta)*(a*v + b*s), "
                                      "subtracted from the input) has no NIR primitive"))


def graph_metadata(checkpoint: dict, encoding, source: str | None) -> dict:
    """What a reader needs besides the nodes: producer, ``dt = bin_us·10⁻⁶`` s and the input
    ``encoding`` (an :class:`~eevact.eventdata.events.Encoding`); the structured values as
    JSON text, as NIR keeps metadata as flat HDF5 datasets."""
    from eevact import __version__

    dt = encoding.bin_us * 1e-6
    meta = {"producer": f"eevact {__version__} export-nir",
            "eevact_version": __version__,
            "dt": float(dt), "time_unit": "s",
            "integration": "forward Euler at dt: v[t] = (1 - dt/tau)*v[t-1] + (dt/tau)*r*I[t]",
            "spike_rule": SPIKE_RULE,
            "input": "event count frames (2, H, W) per step: channel 0 OFF, 1 ON, counts clipped "
                     "to encoding.max_count; one step is encoding.bin_us",
            "encoding": json.dumps(encoding.to_dict(), sort_keys=True),
            "class_names": json.dumps(list(checkpoint["class_names"])),
            "config": json.dumps(checkpoint["config"], sort_keys=True),
            "output": "readout.li membrane v per class and step (the float model's output)"}
    if source is not None:
        from eevact.quantize.convert import sha256_of

        meta["source"] = str(source)
        meta["source_sha256"] = sha256_of(source)
    return meta


def export_graph(model, checkpoint: dict, source: str | None = None):
    """``(model, checkpoint)`` from :func:`~eevact.train.network.load_checkpoint` → a type-checked
    ``nir.NIRGraph`` (float32 parameters; the module docstring has the nodes). ``source``:
    the checkpoint's path, recorded with its SHA-256. InputError for a model NIR cannot
    express (:func:`check_exportable`) or a checkpoint without a valid encoding."""
    import nir

    from eevact.eventdata.events import Encoding
    from eevact.quantize.convert import fold_batchnorm

    check_exportable(model)
    try:
        encoding = Encoding.from_dict(checkpoint["encoding"])
    except (InputError, TypeError) as exc:
        where = f"model checkpoint {source}" if source else "model checkpoint"
        raise InputError(f"{where}: encoding: {exc}") from exc
    dt = encoding.bin_us * 1e-6
    config = model.config
    mapping = _mapping(model)
    fused = f"fusion.{mapping.suffix}"
    frame = (config.in_channels, *config.input_size)
    nodes = {"input": nir.Input(input_type={"input": np.array(frame)})}
    edges = []

    def add(name, node, source_name):
        nodes[name] = node
        edges.append((source_name, name))
        return name

    def conv_pair(name, layer, source_name, in_shape):
        weight, bias = fold_batchnorm(layer.conv, layer.bn)
        conv = layer.conv
        node = nir.Conv2d(input_shape=tuple(in_shape[1:]), weight=_f32(weight),
                          stride=tuple(conv.stride), padding=tuple(conv.padding),
                          dilation=tuple(conv.dilation), groups=conv.groups, bias=_f32(bias))
        add(f"{name}.conv", node, source_name)
        out_shape = tuple(int(n) for n in node.output_type["output"])
        node_name = f"{name}.{mapping.suffix}"
        add(node_name, mapping.node(layer.neuron, out_shape, dt), f"{name}.conv")
        return node_name, out_shape

    head, shape = conv_pair("common", model.common, "input", frame)
    fusion = model.fusion
    weight = fusion.linear.weight.detach().double().numpy()
    bias = fusion.linear.bias.detach().double().numpy()
    column = 0
    for stream in ("ventral", "dorsal"):
        layers = getattr(model, stream)
        if not len(layers):
            continue
        tail, tail_shape = head, shape
        for i, layer in enumerate(layers):
            tail, tail_shape = conv_pair(f"{stream}.{i}", layer, tail, tail_shape)
        add(f"{stream}.flatten", nir.Flatten(input_type={"input": np.array(tail_shape)},
                                             start_dim=0, end_dim=-1), tail)
        width = math.prod(tail_shape)
        # the bias once, in the first stream's Affine: the fan-in sums both Affines' outputs
        add(f"fusion.{stream}", nir.Affine(weight=_f32(weight[:, column:column + width]),
                                           bias=_f32(bias if column == 0 else 0 * bias)),
            f"{stream}.flatten")
        edges.append((f"fusion.{stream}", fused))
        column += width
    nodes[fused] = mapping.node(fusion.neuron, (config.fusion,), dt)
    readout = model.readout
    add("readout.linear", nir.Affine(weight=_f32(readout.linear.weight.detach()),
                                     bias=_f32(readout.linear.bias.detach())), fused)
    n = config.n_classes
    add("readout.li", nir.LI(tau=_f32(decay(readout.li.alpha.detach().double().numpy(), dt)),
                             r=_f32(np.ones(n)), v_leak=_f32(np.zeros(n))), "readout.linear")
    add("output", nir.Output(output_type={"output": np.array([n])}), "readout.li")
    return nir.NIRGraph(nodes=nodes, edges=edges,
                        metadata=graph_metadata(checkpoint, encoding, source), type_check=True)


def notes(model, graph) -> list[str]:
    """One line per part written other than as a node of its own, or approximated."""
    conv = len(_conv_layers(model))
    streams = [s for s in ("ventral", "dorsal") if len(getattr(model, s))]
    lines = [f"batch norm of the {conv} conv layers folded into their Conv2d (running statistics)",
             "dropout (the identity at inference) not written",
             f"PLIF -> LIF with tau = dt/(1 - alpha), dt = {graph.metadata['dt']:g} s (forward Euler "
             "at dt is exact); readout LI likewise",
             f"spike rule: eevact fires at v >= theta, NIR's LIF at v > v_threshold "
             "(they differ only where v lands exactly on theta)"]
    if len(streams) > 1:
        lines.append(f"fusion.linear split by stream into {', '.join(f'fusion.{s}' for s in streams)}"
                     f" (bias in fusion.{streams[0]}), both into fusion.lif: NIR sums a node's inputs")
    return lines


def write_graph(graph, out: str | Path) -> Path:
    """Writes ``graph`` with ``nir.write`` atomically (a reader never sees half a file)."""
    import nir

    from eevact.atomic import atomic_path

    with atomic_path(out) as tmp:
        nir.write(tmp, graph)
    return Path(out)
