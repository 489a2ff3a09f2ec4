"""Runs an IR network on Lava's CPU simulator (``Loihi2SimCfg(select_tag="fixed_pt")``) and
records every state of every node at every step, in the reference's trace layout.

What is probed, and how: every recorded value travels to this process as one array per
step through Lava's stock I/O processes, an ``Extractor`` on an OutPort (received in the
spiking phase: what the port sent that step) or a ``VarWire`` on a Var (read in the
post-management phase: the value after the step). Lava's ``Monitor`` was measured and
rejected: its ``get_data()`` moves one scalar per message (``Runtime.get_var``), about
60 µs per value, minutes for a modest layer; a Monitor also records one target only.

* ``Input``: ``s`` = the RingBuffer's ``s_out`` (the counts sent that step).
* ``Conv`` / ``Dense``: ``a`` = the process's ``a_out`` (what the synapse sends that step,
  computed from the previous step's input). A Dense split over a Concat records the sum
  of its parts' ``a_out``, wrapped to int32 as the receiving port adds them.
* ``LIF``: ``u``, ``v`` (Vars, after the step, so ``v`` is after the reset) and
  ``s`` = ``s_out``. A LIF with a periodic reset (``LavaGraph.resets``): ``u``, ``v`` read
  in the pre-management phase (:mod:`eevact.deploy.prewire`), before Lava's ``Reset``
  writes 0 in the post-management one (in that phase the two would race).
* ``LIReadout``: ``v``, ``S`` (Vars) and ``early``, ``mean`` = its two OutPorts.

The I/O channels carry float64; every recorded value is an integer far below 2**53, so
the conversion back to int64 is exact (checked). Lava step ``t`` (from 1) is trace index
``t − 1``, which is the reference's step ``t − 1`` (``docs/design.md``), so traces compare
without any shift.

Failures inside Lava: a ProcessModel that raises tells its runtime service, but every
process waiting for its output blocks, so Lava's own error path (it logs the child's
traceback at INFO in ``Runtime._get_resp_for_run`` and raises ``RuntimeError: 1
Exception(s) occurred``) is reached only when nothing waits on the failed process;
otherwise the run hangs forever. The runner therefore starts the run non-blocking and
watches the simulator's OS processes (``SystemProcess.exception`` carries each child's
formatted traceback, the same text Lava logs): on a failure it raises
:class:`LavaRunError` with the child tracebacks, terminates the remaining simulator
processes and frees Lava's shared memory. A good run is stopped with ``runtime.stop()``;
either way no simulator process outlives the call.

The supervision of a run (:class:`Probe`, :func:`supervised`, :func:`wait_for_run`,
:func:`simulator_cfg`, :func:`lava_root_handlers_removed`) is public: :mod:`eevact.sim.netx_lava`
runs lava-dl's own netx networks under it.

Interruptions: a terminal's Ctrl-C sends SIGINT to the whole process group, so every
simulator process would get it too and print its own KeyboardInterrupt traceback (dozens
of them); SIGTERM sent to the group would kill Lava's shared-memory servers before they
free their segments. Processes forked while :func:`run_graph` starts and runs a graph
therefore ignore SIGINT and SIGTERM (:func:`_children_ignore_signals`, an
``os.register_at_fork`` hook that only acts during a run): only this process reacts, and
its shutdown path kills the simulator processes (SIGKILL, since they ignore SIGTERM) and
stops the shared-memory servers. In this process the two signals are only recorded during
a run and acted on at known points (:class:`_DeferredSignals`), so that an interruption is
never lost and a second Ctrl-C cannot cut the shutdown short and leave processes behind.
"""
from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import torch

import eevact.deploy  # noqa: F401  (Python 3.11 shim before lava)
from lava.magma.core.process.variable import Var
from lava.magma.core.run_conditions import RunSteps
from lava.magma.core.run_configs import Loihi2SimCfg
from lava.magma.runtime.mgmt_token_enums import MGMT_RESPONSE, enum_equal
from lava.proc.io.extractor import Extractor, PyLoihiExtractorModel, VarWire
from lava.proc.io.injector import Injector

from eevact.deploy.graph import LavaGraph, build_lava_graph
from eevact.deploy.injector import PyIntInjectorModel
from eevact.deploy.prewire.process import PreMgmtWire
from eevact.errors import InputError
from eevact.quantize.ir import IntNetwork, LIReadout
from eevact.sim.reference import trace_vars, wrap_int32

#: Seconds between two looks at the simulator's processes while a run is in flight.
POLL_S = 0.005
#: A failed child sends its traceback right after telling its runtime service, which tells
#: this process: :func:`wait_for_run` waits for that message. This is only a safety bound
#: (seconds), for a child that died without sending it; a failing run never nears it.
FAILURE_REPORT_BOUND_S = 120.0
#: The last probe values arrive after the runtime has answered DONE (a channel's receiving
#: end is filled by a thread of its own): :func:`wait_for_run` waits until every probe holds
#: them, and raises naming the short probes if they have not come within this safety
#: bound (seconds), which a good run never nears.
DELIVERY_BOUND_S = 120.0
#: Arrays an I/O channel holds before its sender waits for this process to drain it.
CHANNEL_BUFFER = 32


#: What the simulator's processes ignore and this process handles (KeyboardInterrupt).
INTERRUPT_SIGNALS = (signal.SIGINT, signal.SIGTERM)

#: Called (no arguments, in this process) once per run when its first values arrive while
#: it is in flight, i.e. when the simulator is stepping: for whoever must act while a run is
#: under way (the interruption tests wait for this event instead of counting processes).
STEPPING_OBSERVERS: list = []


def _stepping() -> None:
    for observer in list(STEPPING_OBSERVERS):
        observer()


#: True while run_graph starts and runs a simulation (read in every forked child).
_quiet_children = False


def _after_fork_in_child() -> None:
    if _quiet_children:
        for signum in INTERRUPT_SIGNALS:
            signal.signal(signum, signal.SIG_IGN)


os.register_at_fork(after_in_child=_after_fork_in_child)


@contextlib.contextmanager
def _children_ignore_signals():
    """Processes forked inside this block ignore SIGINT and SIGTERM."""
    global _quiet_children
    before, _quiet_children = _quiet_children, True
    try:
        yield
    finally:
        _quiet_children = before


class _DeferredSignals:
    """Inside the block SIGINT and SIGTERM are only recorded; :meth:`check` acts on one
    recorded since the last look, as the handler in place before would have (Ctrl-C:
    KeyboardInterrupt), and leaving the block acts on those still pending unless an
    interruption is already under way.

    Why not let the handlers run at once: Python runs a signal handler wherever the main
    thread happens to be, and an exception it raises inside an ``os.register_at_fork``
    hook (Lava forks dozens of processes, and ``logging`` has such hooks) is printed and
    dropped, so the run would go on. Checked at known points, the interruption is never
    lost, and the shutdown that follows runs to its end with the handlers still deferred.
    Only in the main thread (where handlers can be set); elsewhere it does nothing.
    """

    def __init__(self):
        self.pending: list[int] = []
        self.previous: dict[int, object] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.previous = {signum: signal.signal(signum, self._record)
                             for signum in INTERRUPT_SIGNALS}
        return self

    def _record(self, signum, frame) -> None:
        self.pending.append(signum)

    def _act(self, signum: int) -> None:
        handler = self.previous[signum]
        if callable(handler):
            handler(signum, None)  # default_int_handler raises KeyboardInterrupt
        elif handler == signal.SIG_DFL:
            signal.signal(signum, signal.SIG_DFL)
            signal.raise_signal(signum)  # as if never deferred: the process ends

    def check(self) -> None:
        while self.pending:
            self._act(self.pending.pop(0))

    def __exit__(self, exc_type, exc, tb) -> None:
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)
        pending, self.pending = self.pending, []
        if exc_type is not None and issubclass(exc_type, KeyboardInterrupt):
            return  # already interrupted: a second Ctrl-C adds nothing
        for signum in dict.fromkeys(pending):
            self._act(signum)


class LavaRunError(RuntimeError):
    """A Lava simulator process failed; the message holds the child tracebacks."""


@dataclass
class LavaRun:
    """What :func:`run_lava` returns.

    ``readout``: the readout's ``v``, ``S``, ``early``, ``mean`` as int64 ``(steps, 1, n)``.
    ``trace``: with ``record=True`` ``{node: {var: int64 (steps, 1, *shape)}}`` in the IR's
    layout (exactly the reference's), else None. ``run_s``: seconds spent stepping;
    ``steps_per_s`` = ``steps / run_s``; ``wall_s``: the whole call (build, compile,
    process start-up, run, read-back, shut-down).
    """
    readout: dict[str, torch.Tensor]
    trace: dict[str, dict[str, torch.Tensor]] | None
    steps: int
    run_s: float
    steps_per_s: float
    wall_s: float = 0.0
    probed: list[tuple[str, str]] = field(default_factory=list)


def fit_steps(frames, steps: int) -> np.ndarray:
    """``frames (T, ...)`` truncated or zero-padded at the end to ``steps`` steps."""
    arr = np.asarray(frames)
    if arr.ndim == 0:
        raise InputError("frames have no time axis")
    steps = int(steps)
    if steps < 1:
        raise InputError(f"steps must be at least 1, got {steps}")
    if arr.shape[0] >= steps:
        return arr[:steps]
    pad = np.zeros((steps - arr.shape[0],) + arr.shape[1:], dtype=arr.dtype)
    return np.concatenate([arr, pad])


def run_lava(net: IntNetwork, frames, *, steps: int | None = None,
             record: bool = True) -> LavaRun:
    """Runs ``net`` on one recording ``frames (T, C, H, W)`` (integer counts) in Lava.

    ``steps``: how many steps to run (default ``T``); frames are truncated or zero-padded
    to it. ``record``: probe every node (else only the readout). Raises
    :class:`InputError` for bad input, :class:`LavaRunError` when the simulator fails.
    """
    t0 = time.perf_counter()
    if steps is not None:
        frames = fit_steps(frames, steps)
    with lava_root_handlers_removed():
        run = run_graph(build_lava_graph(net, frames), record=record)
    run.wall_s = time.perf_counter() - t0
    return run


def run_graph(graph: LavaGraph, *, record: bool = True) -> LavaRun:
    """Runs a built graph for its ``graph.steps`` steps and reads back the probes."""
    t0 = time.perf_counter()
    proc = graph.readout
    cfg = simulator_cfg()
    probes: dict[tuple[str, str], list[Probe]] = {}
    with supervised(proc, probes) as (signals, finished):
        _attach_probes(graph, record, probes)  # fills `probes` as it goes: all get closed
        signals.check()
        proc.create_runtime(run_cfg=cfg)
        signals.check()
        t_run = time.perf_counter()
        proc.run(condition=RunSteps(num_steps=graph.steps, blocking=False))
        wait_for_run(proc.runtime, [p for ps in probes.values() for p in ps], signals.check,
                     expected=graph.steps)
        run_s = time.perf_counter() - t_run
        finished()

    trace = _to_trace(graph, probes)
    readout_name = graph.net.output_name
    readout = {k: trace[readout_name][k] for k in trace_vars(LIReadout)}
    return LavaRun(readout=readout, trace=trace if record else None, steps=graph.steps,
                   run_s=run_s, steps_per_s=graph.steps / max(run_s, 1e-9),
                   wall_s=time.perf_counter() - t0, probed=sorted(probes))


def stream_lava(net: IntNetwork, windows, steps: int, on_readout) -> LavaRun:
    """Runs ``net`` on Lava for ``steps`` steps while the host streams the input in: the
    graph's source is Lava's ``Injector`` (:func:`eevact.deploy.graph.build_lava_graph`
    with ``frames=None``), fed one step's counts at a time and never more than
    ``INJECTOR_BUFFER // 2`` steps ahead of the readout, so memory stays flat however long
    the stream.

    ``windows``: an iterable of count arrays ``(n, C, H, W)`` (any ``n``; fewer than
    ``steps`` steps in all are zero-padded, more are an error). ``on_readout(readout)`` is
    called with the readout's ``v``, ``S``, ``early``, ``mean`` (int64 ``(k, 1, n)``) of
    each run of steps as soon as Lava has delivered them, in order. Returns a
    :class:`LavaRun` without readout or trace (they went to ``on_readout``).
    """
    from eevact.deploy.graph import INJECTOR_BUFFER, lava_shape, prepare_frames

    t0 = time.perf_counter()
    steps = int(steps)
    with lava_root_handlers_removed():
        graph = build_lava_graph(net, None, steps=steps)
        proc, source = graph.readout, graph.source
        cfg = simulator_cfg()
        probes: dict[tuple[str, str], list[Probe]] = {}
        zeros = np.zeros(lava_shape(net.nodes[net.input_name].shape), dtype=np.int32)
        pending, chunks = iter(()), iter(windows)
        sent = delivered = 0

        def next_frame():
            """The next step's counts (C, H, W), or None when the input has ended."""
            nonlocal pending
            while (frame := next(pending, None)) is None:
                window = next(chunks, None)
                if window is None:
                    return None
                pending = iter(prepare_frames(net, window))
            return frame

        with supervised(proc, probes) as (signals, finished):
            _attach_probes(graph, False, probes)
            signals.check()
            proc.create_runtime(run_cfg=cfg)
            signals.check()
            t_run = time.perf_counter()
            proc.run(condition=RunSteps(num_steps=steps, blocking=False))
            flat = [p for ps in probes.values() for p in ps]
            while delivered < steps:
                signals.check()
                while sent < steps and sent - delivered < INJECTOR_BUFFER // 2:
                    frame = next_frame()
                    source.send(zeros if frame is None else
                                np.ascontiguousarray(frame.transpose(2, 1, 0), np.int32))
                    sent += 1
                for p in flat:
                    p.drain()
                ready = min(len(p.values) for p in flat)
                if ready:
                    if not delivered:
                        _stepping()
                    on_readout(_take(graph, probes, ready))
                    delivered += ready
                    continue
                failures = _failures(proc.runtime)
                if failures:
                    raise LavaRunError(_message(failures))
                time.sleep(POLL_S / 5)
            if next_frame() is not None:
                raise InputError(f"the input holds more than the {steps} steps to run")
            wait_for_run(proc.runtime, flat, signals.check)
            run_s = time.perf_counter() - t_run
            finished()
    return LavaRun(readout={}, trace=None, steps=steps, run_s=run_s,
                   steps_per_s=steps / max(run_s, 1e-9), wall_s=time.perf_counter() - t0,
                   probed=sorted(probes))


@contextlib.contextmanager
def supervised(proc, probes: dict):
    """Both runners' supervision of a run: signals deferred and the simulator's children
    quiet (module docstring); an exception inside Lava becomes a :class:`LavaRunError`
    with the child tracebacks; whatever happens, the runtime is shut down (cleanly once
    the body has called ``finished()``) and every probe is closed. Yields
    ``(signals, finished)``."""
    done: list[bool] = []
    with _DeferredSignals() as signals:
        try:
            with _children_ignore_signals():
                yield signals, lambda: done.append(True)
        except LavaRunError:
            raise
        except Exception as exc:
            failures = _failures(proc.runtime)
            if failures:
                raise LavaRunError(_message(failures)) from exc
            raise
        finally:
            _shutdown(proc.runtime, bool(done))
            for ps in probes.values():
                for p in ps:
                    p.close()


def simulator_cfg() -> Loihi2SimCfg:
    """Lava's CPU simulator, fixed-point models; the I/O processes have a Loihi and an async
    model each, both untagged: name the ones we want (the Injector's: ours, which sends
    integers, :mod:`eevact.deploy.injector`)."""
    return Loihi2SimCfg(select_tag="fixed_pt",
                        exception_proc_model_map={Extractor: PyLoihiExtractorModel,
                                                  Injector: PyIntInjectorModel})


def _take(graph: LavaGraph, probes, n: int) -> dict[str, torch.Tensor]:
    """The first ``n`` steps every readout probe holds, removed from it, as IR arrays."""
    out = {}
    for (name, var), parts in probes.items():
        (probe,) = parts
        values = np.stack(probe.values[:n]).astype(np.float64)
        del probe.values[:n]
        if np.any(values != np.rint(values)) or np.any(np.abs(values) >= 2.0 ** 53):
            raise LavaRunError("a Lava probe returned a value that is not an exact integer")
        values = graph.to_ir(name, values.astype(np.int64)).reshape((n, 1, -1))
        out[var] = torch.from_numpy(np.ascontiguousarray(values))
    return out


# --- probes ----------------------------------------------------------------------------

def trace_target(proc, var: str, name: str):
    """The Lava Var or OutPort of ``proc`` that holds the trace variable ``var`` of the IR
    node ``name``: the Var of that name, else the OutPort ``<var>_out``, the naming every
    process eevact runs follows (Lava's own LIF: ``u``, ``v``, ``s_out``; Dense and Conv:
    ``a_out``; RingBuffer: ``s_out``; the sigma-delta neurons: ``sigma``, ``act``, ...,
    ``s_out``)."""
    target = getattr(proc, var, None)
    if not isinstance(target, Var):
        target = getattr(proc, f"{var}_out", None)
    if target is None:
        raise LavaRunError(f"node {name!r}: its Lava process {type(proc).__name__} has "
                           f"neither a Var {var!r} nor an OutPort {var}_out")
    return target


def _targets(graph: LavaGraph, name: str) -> dict[str, list]:
    """The Lava Vars/OutPorts holding each trace variable of ``name`` (its node type's
    ``TRACE``) on every process that implements the node (:func:`trace_target`)."""
    node, procs = graph.net.nodes[name], graph.processes.get(name, [])
    return {var: [trace_target(proc, var, name) for proc in procs]
            for var in trace_vars(type(node)) if procs}


class Probe:
    """One recorded Lava Var or OutPort: a ``VarWire`` or an ``Extractor`` and the arrays
    it has delivered so far (one per step). ``label`` names it in errors (default: the
    target's process and name). ``before_post_mgmt``: a Var is read in the pre-management
    phase (:class:`~eevact.deploy.prewire.process.PreMgmtWire`), before any post-management
    write (Lava's ``io.reset.Reset``)."""

    def __init__(self, target, label: str | None = None, before_post_mgmt: bool = False):
        self.label = label or f"{getattr(target.process, 'name', '?')}.{target.name}"
        if isinstance(target, Var):
            self.io = (PreMgmtWire if before_post_mgmt else VarWire)(buffer_size=CHANNEL_BUFFER)
            self.io.connect_var(target)
        else:
            self.io = Extractor(shape=tuple(target.shape), buffer_size=CHANNEL_BUFFER)
            target.connect(self.io.in_port)
        self.values: list[np.ndarray] = []

    def _port(self):
        # Lava keeps the receiving end of both I/O channels in these attributes.
        if isinstance(self.io, VarWire):
            return self.io._pm_to_p_dst_port
        return getattr(self.io.out_port, "external_pipe_csp_recv_port", None)

    def drain(self) -> None:
        """Takes every array waiting in the channel, without blocking."""
        port = self._port()
        while port is not None and port.probe():
            self.values.append(port.recv())

    def array(self, steps: int) -> np.ndarray:
        """The recording as exact int64 ``(steps, *shape)``."""
        if len(self.values) != steps:
            raise LavaRunError(f"a Lava probe delivered {len(self.values)} of {steps} steps")
        values = np.stack(self.values).astype(np.float64)
        if not np.all(np.isfinite(values)) or np.any(values != np.rint(values)) \
                or np.any(np.abs(values) >= 2.0 ** 53):
            raise LavaRunError("a Lava probe returned a value that is not an exact integer")
        return values.astype(np.int64)

    def close(self) -> None:
        """Frees a VarWire's own channel (it runs a shared-memory manager per wire)."""
        if isinstance(self.io, VarWire) and self.io._multi_processing is not None:
            self.io._pm_to_p_dst_port.join()
            self.io._multi_processing.stop()


def _attach_probes(graph: LavaGraph, record: bool,
                   probes: dict[tuple[str, str], list[Probe]]) -> None:
    """Adds one probe per recorded target to ``probes`` (every node, or the readout)."""
    for name in (graph.order if record else [graph.net.output_name]):
        for var, targets in _targets(graph, name).items():
            parts = probes.setdefault((name, var), [])
            for k, target in enumerate(targets):
                parts.append(Probe(target, f"{name}.{var}" + (f"[{k}]" if len(targets) > 1 else ""),
                                   before_post_mgmt=name in graph.resets))


def _to_trace(graph: LavaGraph, probes) -> dict[str, dict[str, torch.Tensor]]:
    trace: dict[str, dict[str, torch.Tensor]] = {}
    for (name, var), parts in probes.items():
        arrays = [p.array(graph.steps) for p in parts]
        # a split Dense: its parts' outputs add up in the receiving int32 port
        values = arrays[0] if len(arrays) == 1 else \
            wrap_int32(torch.from_numpy(np.sum(arrays, axis=0))).numpy()
        values = graph.to_ir(name, values)
        values = np.ascontiguousarray(values).reshape((graph.steps, 1) + values.shape[1:])
        trace.setdefault(name, {})[var] = torch.from_numpy(values)
    return trace


# --- supervising the simulator -------------------------------------------------------

def _actors(runtime) -> list:
    infra = getattr(runtime, "_messaging_infrastructure", None) if runtime else None
    return list(infra.actors) if infra is not None else []


def _failures(runtime) -> list[str]:
    """Tracebacks (or exit codes) of simulator processes that failed."""
    out = []
    for actor in _actors(runtime):
        exc = actor.exception
        if exc:
            out.append(str(exc[1]))
        elif not actor._is_done and not actor.is_alive() and actor.exitcode not in (0, None):
            out.append(f"Lava process {actor.name} exited with code {actor.exitcode}")
    return out


def _message(failures: list[str]) -> str:
    return (f"{len(failures)} Lava process(es) failed:\n" + "\n".join(failures)).rstrip()


def wait_for_run(runtime, probes: list[Probe], check_signals=lambda: None,
                 expected: int | None = None) -> None:
    """Waits for the non-blocking run to finish, draining the probes as it goes (their
    senders block on a full channel), or raises LavaRunError on a failure;
    ``check_signals()`` is called at every look (it raises on an interruption).

    Two things come after the runtime's answer and are waited for as events, each under a
    generous safety bound only: a failed child's traceback (it follows the failure report,
    :func:`_failure_report`), and with ``expected`` (the values each probe must hold at the
    end) the last probe values, which a channel's receiving thread may still be delivering
    when the runtime answers DONE (seen once on a loaded machine: 29 of 30 steps). Probes
    still short after :data:`DELIVERY_BOUND_S` raise a LavaRunError naming them."""
    ports = runtime.service_to_runtime
    stepping = any(p.values for p in probes)  # said already (stream_lava drains them itself)
    while not all(port.probe() for port in ports):
        check_signals()
        for p in probes:
            p.drain()
        if not stepping and any(p.values for p in probes):
            stepping = True
            _stepping()
        failures = _failures(runtime)
        if failures:
            raise LavaRunError(_message(failures))
        time.sleep(POLL_S)
    responses = [port.peek() for port in ports]
    if not all(enum_equal(r, MGMT_RESPONSE.DONE) for r in responses):
        # Lava's own error path joins every process, which never returns if one of them is
        # blocked; take the tracebacks here instead.
        failures = _failure_report(runtime, check_signals)
        raise LavaRunError(_message(failures) if failures else
                           f"Lava's runtime answered {[int(r[0]) for r in responses]} "
                           f"instead of DONE, and no simulator process reported a failure "
                           f"within {FAILURE_REPORT_BOUND_S:.0f} s")
    runtime.wait()  # every service answered DONE: returns at once
    deadline = time.monotonic() + DELIVERY_BOUND_S
    while True:
        for p in probes:
            p.drain()
        short = [] if expected is None else [p for p in probes if len(p.values) < expected]
        if not short:
            return
        if time.monotonic() > deadline:
            raise LavaRunError(
                f"the run ended, but {len(short)} Lava probe(s) still lacked values "
                f"{DELIVERY_BOUND_S:.0f} s later: "
                + ", ".join(f"{p.label} delivered {len(p.values)} of {expected} steps"
                            for p in short))
        check_signals()
        time.sleep(POLL_S)


def _failure_report(runtime, check_signals=lambda: None) -> list[str]:
    """The failed children's tracebacks once a runtime service has reported a failure:
    a ProcessModel that raises tells its service, then sends its traceback down its
    process's pipe as it ends (``SystemProcess.run``), so this waits on those pipes until
    one holds a failure (or a process has ended with an error code). Returns [] only after
    :data:`FAILURE_REPORT_BOUND_S`, a safety bound for a child that died silently."""
    from multiprocessing.connection import wait

    deadline = time.monotonic() + FAILURE_REPORT_BOUND_S
    while True:
        failures = _failures(runtime)
        left = deadline - time.monotonic()
        if failures or left <= 0:
            return failures
        check_signals()
        # a pipe becomes readable when its child sends (a traceback, or None when it ended
        # well, which _failures consumes); a killed child sends nothing, so look again often
        pipes = [a._pconn for a in _actors(runtime) if not a._is_done and not a._pconn.closed]
        if pipes:
            wait(pipes, timeout=min(left, 0.1))
        else:
            time.sleep(min(left, 0.1))


def _shutdown(runtime, clean: bool) -> None:
    """Stops the runtime; after a failure, terminates what is left of the simulator."""
    if runtime is None:
        return
    if clean:
        try:
            runtime.stop()
            return
        except Exception:  # fall through: make sure nothing is left running
            pass
    actors = _actors(runtime)
    for actor in actors:
        if not actor._is_done and actor.is_alive():
            actor.kill()  # SIGKILL: the simulator's processes ignore SIGTERM (see above)
    infra = getattr(runtime, "_messaging_infrastructure", None)
    if infra is not None:
        for actor in actors:
            actor.join()
        if infra.smm is not None:
            infra.smm.shutdown()
    if getattr(runtime, "_watchdog_manager", None) is not None:
        runtime._watchdog_manager.stop()
    # Runtime.__del__ calls stop() on a started runtime, which would wait for dead services.
    runtime._is_running = False
    runtime._is_started = False


@contextlib.contextmanager
def lava_root_handlers_removed():
    """Removes the console handlers that Lava adds to the root logger (one per Process it
    creates, never removed) once the run is over, leaving the root logger as it was."""
    root = logging.getLogger()
    before = list(root.handlers)
    try:
        yield
    finally:
        for handler in list(root.handlers):
            if handler not in before:
                root.removeHandler(handler)
