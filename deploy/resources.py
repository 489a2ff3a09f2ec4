"""Loihi 2 resources of an integer network: neurons, synapses, memory, axons, neuro-cores, chips.

:func:`estimate` counts what an :class:`~eevact.quantize.ir.IntNetwork` asks of the chip and
allocates it to neuro-cores under the per-core limits of one table (:data:`LOIHI2`, every
limit with its value and its public source; ``docs/resources.md``). It is an estimate: the
compiler that places a network on Loihi 2 (Intel's lava-loihi) is not public, so its
synapse encodings, partitioning and overheads are not what is counted here.

Layers. Every neuron node (LIF, ADLIF, EGU, EGRU, LIReadout, and netx's Delta, SigmaDelta,
Sigma) is one layer, with the synapse
nodes that drive it: its forward Conv or Dense and, for an EGRU, the Dense on its recurrent
edge. ``Flatten`` and ``Concat`` are wiring and cost nothing; the ``Input`` is fed by the host
(or an embedded processor) and takes no neuro-core. This is how :mod:`eevact.deploy.graph`
maps the IR: one Lava process per node.

Counting rules (all counts are integers):

* neurons: the units of the neuron node; each costs the *state words* (24-bit persistent
  variables) its node type declares (``STATE_WORDS``, :mod:`eevact.quantize.ir`: LIF ``u,
  v``: 2; ADLIF ``v, w``: 2; EGU and EGRU ``c, e``: 2; LIReadout ``v`` and the 64-bit
  running sum ``S``: 1 + 3; netx's Delta ``act, residue, error``: 3, SigmaDelta ``sigma``
  and those: 4, Sigma: 1);
* synapses, counted as stored: a Dense stores ``out × in`` weights; a Conv stores its kernel,
  ``out · in · kh · kw`` weights, shared by every output position. ``connections`` is the
  expanded count a Conv stands for, the (input, output) pairs that a kernel tap joins inside
  the padded input (a Dense: ``out × in`` again), shown beside it; the core's synaptic memory
  holds the stored kernel (``docs/resources.md``: Lava's compiler log for PilotNet);
* synaptic memory: stored weights × the width the layer was exported at (the artifact's
  ``metadata["quantization"]``: per-layer ``layer_weight_bits``, else ``weight_bits``; 8
  when the network records none), in bits, without the index and header bits a real synapse
  encoding adds (a lower bound);
* fan-in axons: the input axons a core holding any of the layer's neurons must receive. A
  Dense: one per input (every core needs all of them, so splitting the neurons does not
  reduce it); a Conv: one population axon per core of its source (the host for the input),
  as Lava's convolutional encoding receives a whole ``(C, H, W)`` source over one or two
  axons per core;
* output axons: one per neuron and consuming synapse node (through Flatten and Concat; the
  readout's outputs go to the host and count none), an upper bound where the consumer is a
  Conv; ``fanout_mean`` / ``fanout_max``: the non-zero weights a neuron's event meets
  (:func:`eevact.early.synops.conv_fanout`, :func:`~eevact.early.synops.dense_fanout`).

Allocation rule: each layer on neuro-cores of its own (one neuron group per core), every core
holding whole neurons, the fewest cores that keep each core within every limit::

    cores = max over the limits of ceil(units / (units a core holds under that limit))

with units = neurons, ``floor(limit / per-neuron need)`` per core, for the state words, a
Dense's synaptic memory (a neuron's row of weights) and the output axons; for a Conv's
synaptic memory the unit is an output channel, whose kernel its positions share (a core of a
channel-split conv stores only its channels' kernels). A limit that not even one unit fits,
and a fan-in above the per-core fan-in limit, are listed as ``problems``: the estimate
cannot place the layer without splitting a neuron's inputs, which it does not model. Chips:
the most of ``ceil(cores / cores per chip)``, ``ceil(neurons / neurons per chip)`` and
``ceil(stored synapses / synapses per chip)``.

SynOps per step (measured in ``sim/``, :func:`eevact.sim.evaluate_cli.measured_synops`, and
passed in as a :class:`SynOpsMeasure`: this module runs nothing): the integer reference's
observed run (:class:`eevact.sim.observe.Observer`, through
:func:`eevact.sim.evaluate_cli.score_network`) over recordings of a dataset counts, per synapse node, the non-zero inputs times their
fan-out over every valid step; divided by the valid steps, per layer and in total.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from eevact.errors import InputError
from eevact.quantize.ir import SYNAPSES, STATE_BITS, WEIGHT_BITS, Concat, Conv, Flatten, Input, IntNetwork


@dataclass(frozen=True)
class Limit:
    """One limit: ``value`` in ``unit``; ``source`` (a URL, or a repository and file path),
    ``quote`` (what the source says), ``status``: ``"published"`` (the source states the
    number), ``"derived"`` (arithmetic on what a public source shows, given in ``note``) or
    ``"assumption"`` (not public; ``note`` says what is assumed and why)."""
    value: int
    unit: str
    status: str
    source: str
    quote: str
    note: str = ""


@dataclass(frozen=True)
class CoreLimits:
    """The per-core and per-chip limits that :func:`estimate` allocates under (one table)."""
    name: str
    state_words_per_core: Limit
    synaptic_memory_bits_per_core: Limit
    fan_in_axons_per_core: Limit
    fan_out_axons_per_core: Limit
    neuron_groups_per_core: Limit
    cores_per_chip: Limit
    neurons_per_chip: Limit
    synapses_per_chip: Limit

    def table(self) -> dict[str, Limit]:
        """``{field name: Limit}`` in table order."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "name"}


_LAVA = "github.com/lava-nc/lava (commit b6822fbc0e85730fc0da6979451f42fef038fb71)"
_LAVA_DL_MNIST = ("github.com/lava-nc/lava-dl, tutorials/lava/lib/dl/netx/mnist/run.ipynb "
                  "(commit d825ac50), the output of its run on a Loihi 2 board "
                  "(Dense 784->128->64->10 CUBA neurons)")
_MNIST_LOG = ("Per core utilization: | AxonIn |NeuronGr| Neurons|Synapses| AxonMap| ... | Cores | "
              "0.40%| 12.50%| 0.24%| 1.60%| 0.06%| ... | 1 | "
              "0.80%| 12.50%| 1.56%| 16.80%| 0.40%| ... | 1 | "
              "4.90%| 12.50%| 1.22%| 78.40%| 0.31%| ... | 3")
_WIKICHIP = "https://en.wikichip.org/w/index.php?title=intel/loihi_2&oldid=102417"
_WIKICHIP_QUOTE = ("The chip is a 128-neuromorphic cores many-core IC ... has a total of 1,048,576 "
                   "artificial neurons and 120 million synapses.")
_OPEN_NEUROMORPHIC = "https://open-neuromorphic.org/neuromorphic-computing/hardware/loihi-2-intel/"

#: Loihi 2, from the public sources of ``docs/resources.md`` (where each is discussed).
LOIHI2 = CoreLimits(
    name="Loihi 2",
    state_words_per_core=Limit(
        8192, "24-bit state words", "assumption",
        f"{_WIKICHIP}; {_LAVA_DL_MNIST}",
        f"{_WIKICHIP_QUOTE} / {_MNIST_LOG}",
        "Not published per core. 1,048,576 neurons over 128 cores is 8192 per core; Lava's "
        "compiler puts 10 and 64 CUBA LIF neurons (two states, u and v) at 0.24 % and 1.56 % of "
        "a core (10/4096, 64/4096): 4096 two-state neurons. Assumed: a core holds 8192 state "
        "words and a unit costs its node type's STATE_WORDS."),
    synaptic_memory_bits_per_core=Limit(
        1 << 20, "bits", "assumption",
        "github.com/nengo/nengo-loihi, nengo_loihi/block.py (Loihi 1); "
        "https://fbhtechinfo.com/intels-new-loihi-2-chip-uses-1-million-neurons",
        'MAX_SYNAPSE_BITS = d(b"MTA0ODU3Ng==", int) (base64 of 1048576) / "An additional 128 '
        'Kbyte of local SRAM is available for each core, but this can now be flexibly '
        'partitioned."',
        "Not published for Loihi 2. Loihi 1's 1,048,576 synapse bits per core (nengo-loihi's "
        "utilization limit), which a report of the Loihi 2 launch says Loihi 2 keeps as 128 KB "
        "per core, now shared flexibly with other state. Lava's Loihi 2 compiler budgets "
        "'SynMem' at 12000 units of an unpublished width (lava-dl's PilotNet log, "
        "docs/resources.md)."),
    fan_in_axons_per_core=Limit(
        16000, "input axons", "derived", _LAVA_DL_MNIST, _MNIST_LOG,
        "AxonIn of the 64-, 128- and 784-input layers: 64/16000 = 0.40 %, 128/16000 = 0.80 %, "
        "784/16000 = 4.90 % (Loihi 1: 4096, nengo-loihi MAX_IN_AXONS)."),
    fan_out_axons_per_core=Limit(
        16000, "output axon-map entries", "derived", _LAVA_DL_MNIST, _MNIST_LOG,
        "AxonMap of cores holding 10, 64 and 50 neurons: 10/16000 = 0.06 %, 64/16000 = 0.40 %, "
        "50/16000 = 0.31 % (Loihi 1: 4096, nengo-loihi MAX_OUT_AXONS)."),
    neuron_groups_per_core=Limit(
        8, "neuron groups (layers)", "derived", _LAVA_DL_MNIST, _MNIST_LOG,
        "One neuron group per core is NeuronGr 12.50 % = 1/8. The allocation rule puts one "
        "layer on a core, always within it."),
    cores_per_chip=Limit(
        128, "neuro-cores", "published",
        f"{_LAVA}, src/lava/magma/compiler/subcompilers/constants.py and "
        f"src/lava/magma/compiler/mapper.py; {_OPEN_NEUROMORPHIC}",
        "NUM_VIRTUAL_CORES_L2 = 128 / chip_idx = l_addr.core_id // num_cores / \"The Loihi 2 chip "
        "by Intel consists of 6 embedded microprocessor cores (Lakemont x86) and 128 fully "
        "asynchronous neuron cores (NCs)\""),
    neurons_per_chip=Limit(
        1_048_576, "neurons", "published", f"{_WIKICHIP}; {_OPEN_NEUROMORPHIC}",
        f'{_WIKICHIP_QUOTE} / "A single Loihi 2 chip supports up to 1 million neurons and 120 '
        f'million synapses."'),
    synapses_per_chip=Limit(
        120_000_000, "synapses", "published", f"{_WIKICHIP}; {_OPEN_NEUROMORPHIC}",
        f'{_WIKICHIP_QUOTE} / "A single Loihi 2 chip supports up to 1 million neurons and 120 '
        f'million synapses."'),
)

#: The width of a state word in bits: Lava's 24-bit neuron states (:mod:`eevact.quantize.ir`).
STATE_WORD_BITS = STATE_BITS


def _summed(key: str, over: str) -> property:
    """A property: the sum of ``key`` over the items of the field ``over``."""
    return property(lambda self: sum(getattr(item, key) for item in getattr(self, over)),
                    doc=f"the sum of {key} over the {over}")


@dataclass(frozen=True)
class SynapseUse:
    """One synapse node: ``kind`` ``"conv"``, ``"dense"`` or ``"recurrent"`` (a Dense on a
    recurrent edge); ``outputs``: a Dense's rows, a Conv's output channels; ``stored`` weights
    (``nonzero`` of them), the expanded ``connections``, ``memory_bits`` = stored ×
    ``weight_bits`` (bits), ``fan_in_axons`` (module docstring). All counts."""
    name: str
    kind: str
    weight_bits: int
    outputs: int
    stored: int
    nonzero: int
    connections: int
    memory_bits: int
    fan_in_axons: int


@dataclass(frozen=True)
class LayerUse:
    """One layer (a neuron node and the synapses driving it; module docstring): counts of
    neurons, 24-bit state words, weights, axons; ``memory_bits`` in bits. ``cores_by``:
    the cores each limit alone needs (``None``: not even one unit fits); ``binding``: the
    limits that set ``cores`` when it is above 1; ``utilization``: per limit, the fraction of
    it that the fullest of the layer's cores uses (above 1: over the limit, see ``problems``)."""
    name: str
    unit: str
    neurons: int
    state_words_per_unit: int
    state_words: int
    synapses: tuple[SynapseUse, ...]
    output_axons: int
    fanout_mean: float
    fanout_max: int
    cores_by: dict
    cores: int
    binding: tuple[str, ...]
    utilization: dict
    problems: tuple[str, ...]

    @property
    def fullest(self) -> tuple[str, float]:
        """The limit its fullest core uses most of, and that fraction."""
        key = max(self.utilization, key=self.utilization.get)
        return key, self.utilization[key]

    stored = _summed("stored", "synapses")
    connections = _summed("connections", "synapses")
    memory_bits = _summed("memory_bits", "synapses")
    fan_in_axons = _summed("fan_in_axons", "synapses")


@dataclass(frozen=True)
class SynOpsMeasure:
    """A measured run: ``synops`` per synapse node (non-zero inputs × fan-out, summed over
    the valid steps of ``recordings`` recordings, ``steps`` valid steps in all); ``data``
    says where they came from."""
    recordings: int
    steps: int
    synops: dict
    data: str = ""

    def per_step(self, name: str) -> float:
        return self.synops.get(name, 0) / self.steps if self.steps else 0.0


@dataclass(frozen=True)
class ResourceReport:
    """What :func:`estimate` returns: the layers in the network's order, the limits, totals."""
    limits: CoreLimits
    input_shape: tuple[int, ...]
    layers: tuple[LayerUse, ...]
    chips_by: dict
    synops: SynOpsMeasure | None = None
    problems: tuple[str, ...] = field(default=())

    neurons = _summed("neurons", "layers")
    state_words = _summed("state_words", "layers")
    stored = _summed("stored", "layers")
    connections = _summed("connections", "layers")
    memory_bits = _summed("memory_bits", "layers")
    cores = _summed("cores", "layers")

    @property
    def chips(self) -> int:
        return max(self.chips_by.values())

    def layer_synops_per_step(self, layer: LayerUse) -> float | None:
        if self.synops is None:
            return None
        return sum(self.synops.per_step(s.name) for s in layer.synapses)

    @property
    def synops_per_step(self) -> float | None:
        if self.synops is None:
            return None
        return sum(self.layer_synops_per_step(layer) for layer in self.layers)

    def to_dict(self) -> dict:
        """Plain JSON-ready data: limits (with sources), layers, totals, the measured SynOps."""
        layers = []
        for layer in self.layers:
            d = {k: v for k, v in asdict(layer).items() if k != "synapses"}
            d.update(binding=list(layer.binding), problems=list(layer.problems),
                     stored=layer.stored, connections=layer.connections,
                     memory_bits=layer.memory_bits, fan_in_axons=layer.fan_in_axons,
                     synapses=[asdict(s) for s in layer.synapses],
                     synops_per_step=self.layer_synops_per_step(layer))
            if self.synops is not None:
                for s in d["synapses"]:
                    s["synops_per_step"] = self.synops.per_step(s["name"])
            layers.append(d)
        return {
            "limits": {"name": self.limits.name,
                       **{k: asdict(v) for k, v in self.limits.table().items()}},
            "input_shape": list(self.input_shape),
            "layers": layers,
            "totals": {"neurons": self.neurons, "state_words": self.state_words,
                       "synapses_stored": self.stored, "connections": self.connections,
                       "memory_bits": self.memory_bits, "cores": self.cores,
                       "chips": self.chips, "chips_by": dict(self.chips_by),
                       "synops_per_step": self.synops_per_step},
            "synops": None if self.synops is None else asdict(self.synops),
            "problems": list(self.problems),
        }


# --- counting --------------------------------------------------------------------------------

def weight_bits_of(net: IntNetwork, synapse: str) -> int:
    """The width the synapse's layer was exported at: ``metadata["quantization"]``'s per-layer
    ``layer_weight_bits`` (the layer: the name up to its last dot), else its ``weight_bits``,
    else :data:`~eevact.quantize.ir.WEIGHT_BITS`."""
    q = (net.metadata or {}).get("quantization") or {}
    layer = synapse.rsplit(".", 1)[0]
    per_layer = ((q.get("widths") or {}).get("layer_weight_bits") or {})
    return int(per_layer.get(layer, q.get("weight_bits", WEIGHT_BITS)))


def _is_neuron(node) -> bool:
    return not isinstance(node, (Input, Flatten, Concat, *SYNAPSES))


def _units(node) -> int:
    n = node.n_units()
    return int(n) if n is not None else int(np.prod(node.shape))


def _neuron_fed_by(net: IntNetwork, synapse: str) -> str:
    """The neuron node a synapse drives (forward or recurrent edge, through wiring)."""
    todo = net.successors(synapse) + [t for s, t in net.recurrent_edges if s == synapse]
    while todo:
        name = todo.pop(0)
        if _is_neuron(net.nodes[name]):
            return name
        todo += net.successors(name)
    raise ValueError(f"synapse {synapse!r} drives no neuron node")


def _source_of(net: IntNetwork, synapse: str) -> str:
    """The neuron (or input) node whose events a synapse reads (its forward input, back
    through Flatten; a Concat's first input)."""
    name = net.predecessors(synapse)[0]
    while isinstance(net.nodes[name], (Flatten, Concat)):
        name = net.predecessors(name)[0]
    return name


def consumers(net: IntNetwork, name: str, shapes: dict) -> list[tuple[str, int]]:
    """``[(synapse, offset)]``: the synapse nodes reading ``name``'s events, through Flatten and
    Concat, with where ``name``'s (flattened) output starts in the synapse's input."""
    found: list[tuple[str, int]] = []

    def walk(node: str, offset: int) -> None:
        for t in net.successors(node):
            target = net.nodes[t]
            if isinstance(target, Flatten):
                walk(t, offset)
            elif isinstance(target, Concat):
                before = net.predecessors(t)
                start = sum(int(np.prod(shapes[p])) for p in before[:before.index(node)])
                walk(t, offset + start)
            elif isinstance(target, SYNAPSES):
                found.append((t, offset))

    walk(name, 0)
    return found


def _fanout_map(net: IntNetwork, synapse: str, nonzero: bool = True) -> np.ndarray:
    """Flat fan-out over the synapse's input: the weights (non-zero ones, or every kernel tap
    for ``nonzero=False``) each input element meets."""
    import torch

    from eevact.early.synops import conv_fanout, dense_fanout

    node = net.nodes[synapse]
    weight = np.asarray(node.weight)
    if not nonzero:
        weight = np.ones_like(weight)
    if isinstance(node, Conv):
        fan = conv_fanout(torch.as_tensor(weight), tuple(node.in_shape), tuple(node.stride),
                          tuple(node.padding))
    else:
        fan = dense_fanout(torch.as_tensor(weight))
    return fan.flatten().numpy().astype(np.int64)


def _cores(units: int, need: int, limit: int) -> int | None:
    """Cores for ``units`` of ``need`` each, whole units per core, each core within ``limit``:
    0 when nothing is needed, None when not even one unit fits."""
    if not need or not units:
        return 0
    per_core = limit // need
    return math.ceil(units / per_core) if per_core else None


def _synapse(net: IntNetwork, name: str, recurrent: set, cores_of: dict) -> SynapseUse:
    node = net.nodes[name]
    w = np.asarray(node.weight)
    bits = weight_bits_of(net, name)
    if isinstance(node, Conv):
        kind, connections = "conv", int(_fanout_map(net, name, nonzero=False).sum())
        fan_in = cores_of.get(_source_of(net, name), 1)
    else:
        kind, connections = ("recurrent" if name in recurrent else "dense"), int(w.size)
        fan_in = int(w.shape[1])
    return SynapseUse(name, kind, bits, int(w.shape[0]), int(w.size), int(np.count_nonzero(w)),
                      connections, int(w.size) * bits, fan_in)


def _allocate(name: str, n: int, words: int, synapses, n_outputs: int,
              limits: CoreLimits) -> tuple[dict, int, tuple, dict, list]:
    """``(cores_by, cores, binding, utilization, problems)`` of one layer (module docstring)."""
    memory = limits.synaptic_memory_bits_per_core.value
    # a Dense stores one row per output: a unit's share is its rows (a graded unit's Dense
    # sends 2n or 3n values into n units); a Conv's kernel is per output channel
    row_bits = sum(s.memory_bits for s in synapses if s.kind != "conv") // n
    convs = [s for s in synapses if s.kind == "conv"]
    channels = max((s.outputs for s in convs), default=0)
    channel_bits = sum(s.memory_bits for s in convs) // channels if convs else 0
    fan_in = sum(s.fan_in_axons for s in synapses)
    by_memory = [_cores(n, row_bits, memory), _cores(channels, channel_bits, memory)]
    cores_by = {
        "state_words": _cores(n, words, limits.state_words_per_core.value),
        "synaptic_memory": None if None in by_memory else max(by_memory),
        "fan_out_axons": _cores(n, n_outputs, limits.fan_out_axons_per_core.value),
    }
    problems = []
    for key, limit in (("state_words", limits.state_words_per_core),
                       ("synaptic_memory", limits.synaptic_memory_bits_per_core),
                       ("fan_out_axons", limits.fan_out_axons_per_core)):
        if cores_by[key] is None:
            unit = "output channel" if key == "synaptic_memory" and convs else "neuron"
            problems.append(f"{name}: one {unit} needs more {limit.unit} than a core holds "
                            f"({limit.value:,})")
    if fan_in > limits.fan_in_axons_per_core.value:
        problems.append(f"{name}: fan-in of {fan_in:,} axons exceeds the "
                        f"{limits.fan_in_axons_per_core.value:,} input axons of a core; every core "
                        f"holding one of its neurons receives all of them (needs a fan-in split "
                        f"the estimate does not model)")
    feasible = [v for v in cores_by.values() if v is not None]
    cores = max([1, *feasible])
    binding = tuple(k for k, v in cores_by.items() if v == cores) if cores > 1 else ()
    held = math.ceil(n / cores)   # neurons on the fullest core
    utilization = {
        "state_words": held * words / limits.state_words_per_core.value,
        "synaptic_memory": (held * row_bits + math.ceil(channels / cores) * channel_bits) / memory,
        "fan_in_axons": fan_in / limits.fan_in_axons_per_core.value,
        "fan_out_axons": held * n_outputs / limits.fan_out_axons_per_core.value,
    }
    return cores_by, cores, binding, utilization, problems


def estimate(net: IntNetwork, limits: CoreLimits = LOIHI2,
             synops: SynOpsMeasure | None = None) -> ResourceReport:
    """Resources of ``net`` under ``limits`` (module docstring); ``synops``, a measured run
    (:func:`eevact.sim.evaluate_cli.measured_synops`), adds SynOps per step. Pure: reads the
    network, runs nothing."""
    shapes = net.output_shapes()
    order = net.topological_order()
    driving: dict[str, list[str]] = {}
    for name in order:
        if isinstance(net.nodes[name], SYNAPSES):
            driving.setdefault(_neuron_fed_by(net, name), []).append(name)
    recurrent = {s for s, _ in net.recurrent_edges}
    cores_of: dict[str, int] = {net.input_name: 1}  # the host feeds the input over one link
    layers = []
    for name in order:
        node = net.nodes[name]
        if not _is_neuron(node):
            continue
        if type(node).STATE_WORDS is None:
            raise InputError(f"node {name!r}: {type(node).__name__} declares no STATE_WORDS "
                             f"(eevact.quantize.ir): its chip state is not known")
        n, words = _units(node), type(node).STATE_WORDS[0]
        synapses = tuple(_synapse(net, s, recurrent, cores_of) for s in driving.get(name, []))
        outs = consumers(net, name, shapes)
        fanout = np.zeros(n, np.int64)
        for s, offset in outs:
            fanout += _fanout_map(net, s)[offset:offset + n]
        cores_by, cores, binding, utilization, problems = _allocate(
            name, n, words, synapses, len(outs), limits)
        cores_of[name] = cores
        layers.append(LayerUse(
            name=name, unit=type(node).__name__, neurons=n, state_words_per_unit=words,
            state_words=n * words, synapses=synapses, output_axons=n * len(outs),
            fanout_mean=float(fanout.mean()), fanout_max=int(fanout.max(initial=0)),
            cores_by=cores_by, cores=cores, binding=binding, utilization=utilization,
            problems=tuple(problems)))
    per_chip = {"cores": (sum(layer.cores for layer in layers), limits.cores_per_chip),
                "neurons": (sum(layer.neurons for layer in layers), limits.neurons_per_chip),
                "synapses": (sum(layer.stored for layer in layers), limits.synapses_per_chip)}
    chips_by = {k: math.ceil(need / limit.value) for k, (need, limit) in per_chip.items()}
    return ResourceReport(limits=limits, input_shape=tuple(shapes[net.input_name]),
                          layers=tuple(layers), chips_by=chips_by, synops=synops,
                          problems=tuple(p for layer in layers for p in layer.problems))


# --- rendering --------------------------------------------------------------------------------

def _kib(bits: int) -> str:
    return f"{bits / 8192:,.1f}"


def format_table(report: ResourceReport) -> str:
    """The per-layer table and the totals as plain text (what ``eevact resources`` prints)."""
    with_synops = report.synops is not None
    head = ["layer", "unit", "neurons", "state w", "synapses stored", "connections",
            "memory KiB", "fan-in ax", "out axons", "fan-out/neuron", "cores", "fullest limit"]
    if with_synops:
        head.append("SynOps/step")
    rows = [[f"{'input'} {tuple(report.input_shape)}", "host", "-", "-", "-", "-", "-", "-", "-",
             "-", "0", "-"] + (["-"] if with_synops else [])]
    for layer in report.layers:
        syn = ", ".join(f"{s.kind} {s.stored:,}" for s in layer.synapses) or "-"
        row = [layer.name, layer.unit, f"{layer.neurons:,}", str(layer.state_words_per_unit),
               syn, f"{layer.connections:,}", _kib(layer.memory_bits), f"{layer.fan_in_axons:,}",
               f"{layer.output_axons:,}", f"{layer.fanout_mean:,.1f} (max {layer.fanout_max:,})",
               str(layer.cores), f"{layer.fullest[0]} {100 * layer.fullest[1]:.0f}%"]
        if with_synops:
            row.append(f"{report.layer_synops_per_step(layer):,.1f}")
        rows.append(row)
    total = ["total", "", f"{report.neurons:,}", f"{report.state_words:,}", f"{report.stored:,}",
             f"{report.connections:,}", _kib(report.memory_bits), "", "", "", str(report.cores), ""]
    if with_synops:
        total.append(f"{report.synops_per_step:,.1f}")
    rows.append(total)
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in [head] + rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.insert(len(lines) - 1, "  ".join("-" * w for w in widths))
    chips = ", ".join(f"{k} {v}" for k, v in report.chips_by.items())
    lines.append(f"chips: {report.chips} ({report.limits.name}; by {chips}); "
                 f"{report.limits.cores_per_chip.value} neuro-cores per chip")
    if with_synops:
        m = report.synops
        lines.append(f"SynOps/step measured on {m.recordings} recording(s), {m.steps:,} valid "
                     f"steps of {m.data}")
    lines += [f"problem: {p}" for p in report.problems]
    lines.append("an estimate under the limits of docs/resources.md (state words: 24-bit "
                 "persistent variables per unit; memory: stored weights x exported width)")
    return "\n".join(lines)
