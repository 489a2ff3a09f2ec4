"""Bit-exact verification: the integer reference and the Lava graph on the same recordings,
every recorded value of every node at every step compared.

A trace is ``{node: {var: int64 (T, B, *shape)}}`` in the IR's layout, the same for both
interpreters (``docs/design.md``), so comparing is a walk over the union of their
``(node, var)`` pairs. Values are compared exactly (int64); a variable missing on one side
or recorded with another shape counts every one of its values as a mismatch, so that
"0 mismatches" always means "every value was there and equal".
"""
from __future__ import annotations

import time

import numpy as np

from eevact.errors import InputError


def _as_int64(x) -> np.ndarray:
    return np.asarray(x).astype(np.int64, copy=False)


def compare_traces(reference_trace: dict, lava_trace: dict,
                   order: list[str] | None = None) -> dict:
    """Compares two traces value by value.

    ``order``: node names in topological order (default: the reference trace's order,
    which is the topological order the reference runs in), used to break ties between
    divergences at the same step. Returns::

        {"bit_exact": bool, "values_compared": int, "mismatches": int,
         "first_divergence": None | {"node", "var", "step", "index", "reference", "lava"},
         "per_node": {node: {"values_compared": int, "mismatches": int,
                             "by_var": {var: mismatches}}}}

    ``first_divergence`` is the mismatch at the earliest step, then the earliest node in
    ``order``, then the var's position in the trace, then the smallest C-order position;
    its ``index`` is ``[batch, *neuron index]`` within that step. For a missing or
    differently shaped variable it names step 0 with ``index`` None and a ``reason``.
    """
    names = list(order) if order is not None else list(reference_trace)
    names += [n for n in list(reference_trace) + list(lava_trace) if n not in names]
    rank = {n: i for i, n in enumerate(names)}
    compared = mismatches = 0
    per_node: dict[str, dict] = {}
    best = None  # (step, node rank, var rank, flat index) -> divergence dict

    for node in names:
        ref_vars = reference_trace.get(node, {})
        lava_vars = lava_trace.get(node, {})
        var_names = list(ref_vars) + [v for v in lava_vars if v not in ref_vars]
        if not var_names:
            continue
        entry = per_node.setdefault(node, {"values_compared": 0, "mismatches": 0, "by_var": {}})
        for var_rank, var in enumerate(var_names):
            ref = _as_int64(ref_vars[var]) if var in ref_vars else None
            lav = _as_int64(lava_vars[var]) if var in lava_vars else None
            if ref is None or lav is None or ref.shape != lav.shape:
                size = max(x.size for x in (ref, lav) if x is not None)
                bad, key = size, (0, rank[node], var_rank, -1)
                if ref is None or lav is None:
                    reason = f"missing in the {'reference' if ref is None else 'Lava'} trace"
                else:
                    reason = f"shape {list(ref.shape)} (reference) vs {list(lav.shape)} (Lava)"
                divergence = {"node": node, "var": var, "step": 0, "index": None,
                              "reference": None, "lava": None, "reason": reason}
            else:
                size = ref.size
                diff = ref != lav
                bad = int(diff.sum())
                divergence = key = None
                if bad:
                    flat = int(np.flatnonzero(diff.reshape(-1))[0])  # C order: time first
                    step, *rest = np.unravel_index(flat, ref.shape)
                    key = (int(step), rank[node], var_rank, flat)
                    divergence = {"node": node, "var": var, "step": int(step),
                                  "index": [int(i) for i in rest],
                                  "reference": int(ref.reshape(-1)[flat]),
                                  "lava": int(lav.reshape(-1)[flat])}
            compared += size
            mismatches += bad
            entry["values_compared"] += size
            entry["mismatches"] += bad
            entry["by_var"][var] = bad
            if key is not None and (best is None or key < best[0]):
                best = (key, divergence)

    return {"bit_exact": mismatches == 0 and compared > 0, "values_compared": compared,
            "mismatches": mismatches, "first_divergence": None if best is None else best[1],
            "per_node": per_node}


#: A node's output var, first present wins: spikes (``s``, also Input's counts), graded
#: events (``e``), synaptic output (``a``). A node other than the network's input whose
#: trace has ``s`` or ``e`` is a spiking node: never firing over a verified run makes the
#: run fail (unless allowed).
OUTPUT_VARS = ("s", "e", "a")
SPIKING_VARS = ("s", "e")
#: The readout's trigger outputs: its events are theirs.
TRIGGER_VARS = ("early", "mean")


def trace_activity(trace: dict, order: list[str] | None = None, inputs=()) -> dict:
    """What each node of a trace ``{node: {var: (T, B, *shape)}}`` emitted::

        {node: {"output_vars": [var, ...], "events": int, "active_steps": int,
                "steps": int, "active_step_fraction": float, "spiking": bool,
                ["triggers": {"early": int, "mean": int}]}}

    ``events``: non-zero values of the node's output var (:data:`OUTPUT_VARS`, the first it
    has), or for a node without one, the sum over its trigger vars (:data:`TRIGGER_VARS`,
    each counted in ``triggers``). ``active_steps``: (step, recording) pairs where any of
    those values is non-zero, of ``steps`` = T·B. ``spiking``: the node has ``s`` or ``e``
    and is not one of ``inputs`` (the network's input node names). Nodes with no output or
    trigger var are left out.
    """
    names = list(order) if order is not None else []
    names += [n for n in trace if n not in names]
    out = {}
    for node in names:
        variables = trace.get(node)
        if not variables:
            continue
        output = next((v for v in OUTPUT_VARS if v in variables), None)
        chosen = [output] if output else [v for v in TRIGGER_VARS if v in variables]
        if not chosen:
            continue
        arrays = [_as_int64(variables[v]) != 0 for v in chosen]
        T, B = arrays[0].shape[:2]
        active = np.zeros((T, B), dtype=bool)
        for a in arrays:
            active |= a.reshape(T, B, -1).any(axis=2)
        entry = {"output_vars": chosen, "events": int(sum(int(a.sum()) for a in arrays)),
                 "active_steps": int(active.sum()), "steps": int(T * B),
                 "active_step_fraction": float(active.sum()) / max(T * B, 1),
                 "spiking": node not in inputs and any(v in variables for v in SPIKING_VARS)}
        if output is None:
            entry["triggers"] = {v: int(a.sum()) for v, a in zip(chosen, arrays)}
        out[node] = entry
    return out


def silent_nodes(activity: dict) -> list[str]:
    """The spiking nodes of a :func:`trace_activity` result that emitted nothing."""
    return [n for n, a in activity.items() if a["spiking"] and a["events"] == 0]


def _merge_per_node(total: dict, part: dict) -> None:
    for node, entry in part.items():
        into = total.setdefault(node, {"values_compared": 0, "mismatches": 0, "by_var": {}})
        into["values_compared"] += entry["values_compared"]
        into["mismatches"] += entry["mismatches"]
        for var, bad in entry["by_var"].items():
            into["by_var"][var] = into["by_var"].get(var, 0) + bad


def verify_artifact(net, dataset, samples: int, steps: int, progress: bool = True, *,
                    fast: bool = False, allow_silent: bool = False,
                    input_bias: bool = False) -> dict:
    """Runs the reference and Lava on the first ``samples`` recordings of ``dataset``
    (an ``EventDataset``, items ``(frames (T, C, H, W), label)``), each truncated or
    zero-padded to ``steps`` steps, and compares every recorded value.

    Returns the :func:`compare_traces` fields summed over the recordings (with
    ``first_divergence`` of the first recording that diverges, plus its ``sample``), and
    ``samples``, ``steps``, ``nodes`` (compared node names, topological order),
    ``per_sample`` (index, label, values_compared, mismatches),
    ``reference_steps_per_s`` (all recordings in one batch: recording-steps per second),
    ``lava_steps_per_s`` (stepping only, mean over recordings) and ``lava_wall_s``
    (total, including building, compiling and starting Lava's processes).

    Activity (of the reference trace over the compared recordings and steps, which equals
    Lava's where bit-exact): ``activity`` (:func:`trace_activity`), ``silent_nodes``
    (spiking nodes that never fired), ``allow_silent``, ``silent_failed`` (silent nodes
    and not ``allow_silent``).

    ``fast``: also runs the reference without recording (``record=False``, the path
    ``evaluate`` and ``report`` use) and compares its readout (``v``, ``S``, ``early``,
    ``mean``) with Lava's, as ``fast`` = ``{"bit_exact", "values_compared", "mismatches",
    "first_divergence", "by_var"}`` (None without ``fast``).

    ``passed``: bit-exact, the fast readout bit-exact where run, and not ``silent_failed``.

    ``input_bias``: each recording is fed as lava-dl's tests feed a sample
    (:func:`eevact.deploy.netx_import.recordings_as_input_bias`): its first frame is the
    input neurons' ``bias_mant`` and the counts are zero; the reference runs all of them in
    one batch (``run_reference(input_bias=…)``), Lava each one's own network
    (:func:`~eevact.deploy.netx_import.with_input_bias`).
    """
    import torch
    from tqdm import tqdm

    from eevact.sim.lava_runner import fit_steps, run_lava
    from eevact.sim.reference import run_reference

    samples, steps = int(samples), int(steps)
    if samples < 1:
        raise InputError(f"samples must be at least 1, got {samples}")
    if steps < 1:
        raise InputError(f"steps must be at least 1, got {steps}")
    if len(dataset) == 0:
        raise InputError("the dataset split has no recordings")
    samples = min(samples, len(dataset))
    items = [dataset[i] for i in range(samples)]
    frames = np.stack([fit_steps(np.asarray(f), steps) for f, _ in items], axis=1)
    order = net.topological_order()
    bias = None
    if input_bias:
        from eevact.deploy.netx_import import (input_neurons, recordings_as_input_bias,
                                               with_input_bias)

        input_neurons(net)  # the network has an input layer to drive, before any run
        frames, bias = recordings_as_input_bias(frames)

    t0 = time.perf_counter()
    ref = run_reference(net, torch.from_numpy(frames), record=True, progress=False,
                        input_bias=bias)
    ref_s = time.perf_counter() - t0
    readout_name = net.output_name
    fast_readout = None
    if fast:
        fast_readout = run_reference(net, torch.from_numpy(frames), record=False,
                                     progress=False, input_bias=bias).readout
    fast_total = {"values_compared": 0, "mismatches": 0, "first_divergence": None, "by_var": {}}

    total = {"values_compared": 0, "mismatches": 0, "first_divergence": None}
    per_node: dict[str, dict] = {}
    per_sample = []
    lava_run_s = lava_wall_s = 0.0
    for i in tqdm(range(samples), desc="lava", unit="recording", disable=not progress):
        run = run_lava(net if bias is None else with_input_bias(net, bias[i]), frames[:, i],
                       record=True)
        lava_run_s += run.run_s
        lava_wall_s += run.wall_s
        ref_i = {n: {k: v[:, i:i + 1] for k, v in d.items()} for n, d in ref.trace.items()}
        result = compare_traces(ref_i, run.trace, order)
        total["values_compared"] += result["values_compared"]
        total["mismatches"] += result["mismatches"]
        if total["first_divergence"] is None and result["first_divergence"] is not None:
            total["first_divergence"] = {"sample": i, **result["first_divergence"]}
        _merge_per_node(per_node, result["per_node"])
        per_sample.append({"index": i, "label": int(items[i][1]),
                           "values_compared": result["values_compared"],
                           "mismatches": result["mismatches"]})
        if fast_readout is not None:
            mine = {readout_name: {k: v[:, i:i + 1] for k, v in fast_readout.items()}}
            part = compare_traces(mine, {readout_name: run.readout}, [readout_name])
            fast_total["values_compared"] += part["values_compared"]
            fast_total["mismatches"] += part["mismatches"]
            for var, bad in part["per_node"].get(readout_name, {"by_var": {}})["by_var"].items():
                fast_total["by_var"][var] = fast_total["by_var"].get(var, 0) + bad
            if fast_total["first_divergence"] is None and part["first_divergence"] is not None:
                fast_total["first_divergence"] = {"sample": i, **part["first_divergence"]}
    activity = trace_activity(ref.trace, order, inputs=[net.input_name])
    silent = silent_nodes(activity)
    bit_exact = total["mismatches"] == 0 and total["values_compared"] > 0
    fast_report = None
    if fast_readout is not None:
        fast_report = {"bit_exact": fast_total["mismatches"] == 0
                       and fast_total["values_compared"] > 0, **fast_total}
    silent_failed = bool(silent) and not allow_silent
    return {
        "passed": bit_exact and (fast_report is None or fast_report["bit_exact"])
                  and not silent_failed,
        "bit_exact": bit_exact,
        **total,
        "per_node": per_node,
        "samples": samples,
        "steps": steps,
        "nodes": [n for n in order if n in per_node],
        "per_sample": per_sample,
        "reference_steps_per_s": samples * steps / max(ref_s, 1e-9),
        "lava_steps_per_s": samples * steps / max(lava_run_s, 1e-9),
        "lava_wall_s": lava_wall_s,
        "activity": activity,
        "silent_nodes": silent,
        "allow_silent": bool(allow_silent),
        "silent_failed": silent_failed,
        "fast": fast_report,
    }
