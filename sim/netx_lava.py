"""A netx file run by lava-dl's own ``netx.hdf5.Network`` on Lava's CPU simulator.

The other side of the netx bit-exactness check: the same file that
:func:`eevact.deploy.netx_import.read_netx` turns into the IR is loaded here with
``lava.lib.dl.netx.hdf5.Network`` (nothing of eevact in between), fed one recording's
counts and run on ``Loihi2SimCfg(select_tag="fixed_pt")``; every block's neuron ``u``,
``v`` and spikes are probed at every step and returned in the IR's layout under the IR
node names of the import (``metadata["netx"]["layers"]``), so that the reference's trace
compares with them key for key. The counts enter where the import says they do: the input
neurons' ``a_in`` when the input layer has neurons, else ``net.inp`` (the first synapse),
with ``input_message_bits`` = the bits of ``max_count`` when it is above 1.

Two more ways lava-dl's own tests run a network, so that they can be reproduced as they are
(``tests/lava/lib/dl/netx/test_hdf5.py::test_tinynet``): a sample fed as the input neurons'
bias (``input_bias``: set as ``net.in_layer.neuron.bias_mant.init``, no source connected),
and netx's periodic reset (``reset_interval``, ``reset_offset``, ``hdf5.Network``'s own
arguments), either as Lava's ``io.reset.Reset`` processes connected to every block's ``u``
and ``v`` (``resets="processes"``: block ``k`` gets ``Reset(interval, offset=reset_offset +
k − 1)``, which for ``reset_offset = 0`` is test_tinynet's ``offset=i − 1``) or as netx's
``LIFReset`` neurons (``resets="network"``: ``hdf5.Network(reset_interval=…,
reset_offset=…)``). The two zero the same states at the same steps; with the Reset
processes ``u`` and ``v`` are read in the pre-management phase (before the Reset writes in
the post-management one; :mod:`eevact.deploy.prewire`), so every recorded value is the
step's own, as ``LIFReset`` (which zeroes at the start of a step) records it anyway.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
import torch

import eevact.deploy  # noqa: F401  (Python 3.11 shim before lava)
from eevact.errors import InputError
from eevact.quantize.ir import Input, IntNetwork
from eevact.sim.lava_runner import (LavaRunError, Probe, lava_root_handlers_removed,
                                    simulator_cfg, supervised, trace_target, wait_for_run)
from eevact.sim.reference import trace_vars


@dataclass
class NetxRun:
    """``trace``: ``{IR node: {var: int64 (steps, 1, *IR shape)}}``, the variables of the node
    type's ``TRACE`` (a LIF's ``u``, ``v``, ``s``), for every netx block the import maps (its ``metadata["netx"]["layers"]``); ``run_s``: seconds spent
    stepping; ``steps_per_s``; ``wall_s``: the whole call, lava-dl import and build included."""
    trace: dict[str, dict[str, torch.Tensor]]
    steps: int
    run_s: float
    steps_per_s: float
    wall_s: float


def _to_netx_layout(frames: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``(T, C, H, W)`` counts -> a RingBuffer's ``(*netx shape, T)``: Lava's ``(W, H, C)``
    or ``(N,)``."""
    T = frames.shape[0]
    if len(shape) == 1:
        return np.ascontiguousarray(frames.reshape(T, -1).T)
    return np.ascontiguousarray(frames.transpose(3, 2, 1, 0))


def _to_ir_layout(values: np.ndarray, ir_shape: tuple[int, ...]) -> np.ndarray:
    """``(T, *netx shape)`` -> ``(T, 1, *ir_shape)``."""
    T = values.shape[0]
    if values.ndim == 4:  # (T, W, H, C) -> (T, C, H, W)
        values = values.transpose(0, 3, 2, 1)
    return np.ascontiguousarray(values.reshape((T, 1) + tuple(ir_shape)))


#: How :func:`run_netx` applies netx's periodic reset (module docstring).
RESET_MODES = ("processes", "network")


def run_netx(path: str | os.PathLike, net: IntNetwork, frames=None, layers: list[str] | None = None,
             *, steps: int | None = None, input_bias=None, reset_interval: int | None = None,
             reset_offset: int = 0, resets: str = "processes",
             num_layers: int | None = None) -> NetxRun:
    """Runs the netx file ``path`` on one recording ``frames (T, C, H, W)`` of integer
    counts, clipped to ``net``'s input range ``[min_count, max_count]`` (signed values for
    an SDNN input). ``net`` is the IR the file
    stands for; ``layers`` names its nodes that netx's blocks are, in order (default: the
    import's ``metadata["netx"]["layers"]``; for a file :mod:`eevact.deploy.netx_export`
    wrote, the part's ``neurons``).

    ``input_bias``: the input neurons' ``bias_mant`` in the IR's ``(C, H, W)`` layout (as
    :func:`eevact.deploy.netx_import.with_input_bias` takes it), set as lava-dl's tests set
    it; then ``frames`` may be None (no source: ``steps`` steps are run). ``reset_interval``
    (None: no reset), ``reset_offset``, ``resets``: netx's periodic reset (module
    docstring). ``num_layers``: ``hdf5.Network``'s (only the file's first layers; lava-dl's
    ``test_axonal_delay_ntidigits`` passes 5 to leave out an ``average`` layer); default: the
    import's own (``metadata["netx"]["num_layers"]``, ``import-netx --num-layers``). The
    import's ``skip_layers`` and ``spike_exp`` (``metadata["netx"]``) are passed to
    ``hdf5.Network`` as they were given to it."""
    t0 = time.perf_counter()
    from lava.lib.dl import netx
    from lava.magma.core.run_conditions import RunSteps
    from lava.proc.io.reset import Reset
    from lava.proc.io.source import RingBuffer

    if layers is None:
        if "netx" not in net.metadata:
            raise InputError("name the layers: the network was not imported from netx")
        layers = list(net.metadata["netx"]["layers"])
    if resets not in RESET_MODES:
        raise InputError(f"unknown reset mode {resets!r} ({', '.join(RESET_MODES)})")
    inp: Input = net.nodes[net.input_name]
    if frames is None:
        if input_bias is None or steps is None or int(steps) < 1:
            raise InputError("without frames, give the input bias and the steps to run")
        steps = int(steps)
    else:
        frames = np.clip(np.asarray(frames, dtype=np.int64), min(int(inp.min_count), 0),
                         int(inp.max_count))
        if frames.ndim != 4 or tuple(frames.shape[1:]) != tuple(inp.shape):
            raise InputError(f"frames have shape {frames.shape}, expected (T, {inp.shape})")
        steps = frames.shape[0]
    bits = 0 if int(inp.max_count) <= 1 else int(inp.max_count).bit_length()
    shapes = net.output_shapes()
    with lava_root_handlers_removed():
        reset_args = ({} if reset_interval is None or resets == "processes" else
                      {"reset_interval": int(reset_interval), "reset_offset": int(reset_offset)})
        meta = net.metadata.get("netx", {})
        if num_layers is None:
            num_layers = meta.get("num_layers")
        if num_layers is not None:
            reset_args["num_layers"] = int(num_layers)
        if meta.get("spike_exp") is not None:
            reset_args["spike_exp"] = int(meta["spike_exp"])
        if meta.get("skip_layers"):
            reset_args["skip_layers"] = int(meta["skip_layers"])
        network = netx.hdf5.Network(net_config=str(path), input_message_bits=bits, **reset_args)
        blocks = list(network.layers)
        # an input layer of neurons gets the counts as its a_in (its own inp goes nowhere)
        input_neurons = isinstance(blocks[0], netx.blocks.process.Input)
        if input_bias is not None:
            if not input_neurons:
                raise InputError(f"{path}: no input layer of neurons for an input bias")
            bias = np.asarray(input_bias, dtype=np.int64)
            if bias.ndim == 1 and len(inp.shape) == 3:  # one per channel
                bias = bias.reshape(-1, 1, 1)
            bias = np.broadcast_to(bias, tuple(inp.shape))[None]
            network.in_layer.neuron.bias_mant.init = _to_netx_layout(
                bias, tuple(network.in_layer.neuron.a_in.shape))[..., 0]
        if frames is not None:
            target = network.in_layer.neuron.a_in if input_neurons else network.inp
            source = RingBuffer(data=_to_netx_layout(frames, tuple(target.shape)).astype(np.int32))
            source.s_out.connect(target)
        reset_processes = []
        if reset_interval is not None and resets == "processes":
            for k, block in enumerate(blocks):  # lava-dl's test_tinynet, for reset_offset 0
                for var in (block.neuron.u, block.neuron.v):
                    reset = Reset(interval=int(reset_interval), offset=int(reset_offset) + k - 1)
                    reset.connect_var(var)
                    reset_processes.append(reset)
        probes: dict[tuple[str, str], list[Probe]] = {}
        with supervised(network, probes) as (signals, finished):
            for name, block in zip(layers, blocks):
                for var in trace_vars(type(net.nodes[name])):  # its neuron's Vars and s_out
                    probes[(name, var)] = [Probe(trace_target(block.neuron, var, name),
                                                 before_post_mgmt=bool(reset_processes))]
            network.create_runtime(run_cfg=simulator_cfg())
            t_run = time.perf_counter()
            network.run(condition=RunSteps(num_steps=steps, blocking=False))
            wait_for_run(network.runtime, [p for ps in probes.values() for p in ps],
                         signals.check, expected=steps)
            run_s = time.perf_counter() - t_run
            finished()
    trace: dict[str, dict[str, torch.Tensor]] = {}
    for (name, var), (probe,) in probes.items():
        trace.setdefault(name, {})[var] = torch.from_numpy(
            _to_ir_layout(probe.array(steps), shapes[name]))
    if len(trace) != len(layers):
        raise LavaRunError(f"netx built {len(blocks)} blocks for {len(layers)} imported layers")
    return NetxRun(trace=trace, steps=steps, run_s=run_s, steps_per_s=steps / max(run_s, 1e-9),
                   wall_s=time.perf_counter() - t0)
