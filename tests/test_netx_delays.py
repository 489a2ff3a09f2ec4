"""Synaptic (axonal) delays: lava-dl's ``test_axonal_delay_ntidigits`` reproduced by eevact.

lava-dl 0.6.0's ``tests/lava/lib/dl/netx/test_hdf5.py::test_axonal_delay_ntidigits`` loads
``gts/ntidigits/ntidigits.net`` with ``netx.hdf5.Network(num_layers=5)`` (its last
``average`` layer left out), feeds ``gts/ntidigits/input.npy`` (64 × 3000, binary) into
``net.inp``, runs 3000 steps and asserts ``np.abs(output[:, -1] - gt[:, 1]).sum() == 0``
with ``gt = gts/ntidigits/output.npy`` (242 × 3000). Its two first dense layers have one
delay per output neuron in [0, 62] (netx's ``DelayDense``), and every dense layer has even
weights beyond an 8-bit mantissa ([−248, 254]), which netx stores as they are with
exponent 0: the IR's ``Dense(w / 2, weight_exp = 1)``. Here the network comes from
``eevact import-netx --num-layers 5`` and:

* the reference reproduces lava-dl's assertion, and every one of the 726,000 ground-truth
  values once the ground truth's one-step lag is accounted for (the test's docstring);
* netx's own ``hdf5.Network`` on Lava and eevact's Lava graph (Lava's stock ``DelayDense``)
  equal the reference in every u, v, s of every layer at every step of a window in which
  every layer fires and spikes arrive through delays > 0;
* a hand-worked delayed Dense, both engines, across chunk boundaries and on Lava; the
  artifact round trip; bad delays refused in one line.
"""
import dataclasses
import importlib.util
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from eevact.cli import main
from eevact.deploy.artifact import read_artifact, write_artifact
from eevact.deploy.netx_import import ir_dense_weights, netx_lava_weights, read_netx
from eevact.errors import InputError
from eevact.quantize.ir import Dense, Flatten, Input, IntNetwork, LIF, LIReadout
from eevact.sim.lava_runner import run_lava
from eevact.sim.netx_lava import run_netx
from eevact.sim.reference import dense_all_steps, run_reference
from eevact.sim.verify import compare_traces

NETX_TESTS = (Path(importlib.util.find_spec("lava.lib.dl.netx").origin).parents[4]
              / "tests" / "lava" / "lib" / "dl" / "netx")
NTI = NETX_TESTS / "gts" / "ntidigits"
ROOT = Path(__file__).resolve().parents[1]
#: The Lava window (steps): layer2 fires from step 2, layer3 from 6, layer4 from 20; the
#: input's spikes of steps 0 and 1 reach layer2 through every delay up to 62 by step 65
#: (the most common delays are 61 and 62). netx on Lava runs the file at about 20 steps/s.
WINDOW = 100
STEPS = 3000


@pytest.fixture(scope="module")
def ntidigits(tmp_path_factory):
    """``ntidigits.net`` through ``eevact import-netx --num-layers 5``, read back."""
    out = tmp_path_factory.mktemp("ntidigits") / "ntidigits.h5"
    assert main(["import-netx", str(NTI / "ntidigits.net"), "--out", str(out),
                 "--num-layers", "5"]) == 0
    return read_artifact(out)


def _frames(steps: int = STEPS) -> torch.Tensor:
    """``input.npy`` (64, T) as the IR's frames ``(T, 1, 1, 1, 64)`` (input shape (1, 1, 64))."""
    x = np.load(NTI / "input.npy")[:, :steps]
    return torch.from_numpy(x.T.astype(np.int64).reshape(steps, 1, 1, 1, 64))


@pytest.fixture(scope="module")
def reference(ntidigits):
    return run_reference(ntidigits, _frames(), record=True).trace


def test_import_reads_delays_and_weights_as_netx_does(ntidigits):
    """Delays one per output neuron, repeated over the inputs (netx's "axonal delays to
    syn"); weights as Lava's synapse holds them, ``w = 2m`` with exponent 1 - the IR's
    ``Dense(m, 1)`` computes ``(Σ m·s) << 1 = Σ w·s``."""
    net = ntidigits
    assert net.metadata["netx"]["layers"] == ["layer2", "layer3", "layer4"]
    assert net.metadata["netx"]["num_layers"] == 5 and "clamped_delays" not in net.metadata["netx"]
    with h5py.File(NTI / "ntidigits.net") as f:
        for key, has_delay in (("2", True), ("3", True), ("4", False)):
            node = net.nodes[f"layer{key}.synapse"]
            w = f[f"layer/{key}/weight"][()].astype(np.int64)
            assert node.weight_exp == 1 and np.array_equal(2 * node.weight, w)
            if has_delay:
                d = f[f"layer/{key}/delay"][()].astype(np.int64)
                assert np.array_equal(node.delays(), np.repeat(d[:, None], w.shape[1], axis=1))
                assert node.max_delay() == 62 and len(node.delay_groups()) > 30
            else:
                assert node.max_delay() == 0 and np.asarray(node.delay).shape == ()


def test_weights_are_those_lava_dl_and_lava_compute_with():
    """:func:`netx_lava_weights` = lava-dl's ``optimize_weight_bits`` followed by Lava's
    ``clip_weights``/``truncate_weights`` under ``determine_sign_mode``, on the file's
    layers and on random matrices of every sign mode; :func:`ir_dense_weights` keeps a
    matrix within [−128, 127] as it is with exponent 0."""
    from lava.lib.dl.netx.utils import optimize_weight_bits
    from lava.utils.weightutils import clip_weights, determine_sign_mode, truncate_weights

    def lava(w):
        w_opt, bits, exp, _ = optimize_weight_bits(w.copy())
        mode = determine_sign_mode(w_opt)
        return truncate_weights(clip_weights(w_opt, mode, num_bits=8), mode, bits), exp

    rng = np.random.default_rng(3)
    mats = [h5py.File(NTI / "ntidigits.net")[f"layer/{k}/weight"][()].astype(np.int64)
            for k in ("2", "3", "4")]
    for lo, hi, step in ((-128, 128, 1), (-248, 255, 2), (0, 256, 1), (-255, 1, 1), (-40, 41, 4),
                         (0, 60, 1), (-256, 0, 1), (-100, 0, 2)):
        mats.append(rng.integers(lo // step, hi // step, size=(7, 9)) * step)
    for w in mats:
        ours, e = netx_lava_weights(w)
        theirs, exp = lava(w)
        assert e == exp and np.array_equal(ours, theirs), (w.min(), w.max())
    small = rng.integers(-128, 128, size=(5, 6))
    m, k = ir_dense_weights(small)
    assert k == 0 and np.array_equal(m, small)


def test_lava_dl_assertion_and_the_whole_ground_truth(reference, ntidigits):
    """lava-dl's own check, ``np.abs(output[:, -1] - gt[:, 1]).sum() == 0``, holds for the
    reference's output layer (``output[:, t]`` = layer4's spikes at step ``t``, as lava-dl's
    ``io.sink.RingBuffer`` logs them: checked once against lava-dl's own run of the test's
    code for 400 steps, equal in every value; too slow to keep here). It is a weak check:
    both columns are all zero.

    Over all steps the reference matches 719,654 of the 726,000 ground-truth values
    (99.1259 %) as lava-dl's indexing pairs them (``gt[:, t]`` with ``output[:, t]``).
    Measured reason: the ground truth is the network's output *one step later*,
    ``gt[:, t + 1] = output[:, t]`` in every one of the 242 × 2999 values, with ``gt[:, 0] =
    0`` (whatever produced the file recorded the spikes with one more step of delay than
    netx on Lava's sink has - an extra synapse step, as a training-time model's ``delay_shift``
    or an output taken after one more Dense would give; the file does not say which). So all
    726,000 values match with that lag; lava-dl's ``output[:, -1]`` vs ``gt[:, 1]`` compares
    the last step of one with the second of the other, both silent."""
    gt = np.load(NTI / "output.npy")
    out = reference["layer4"]["s"][:, 0].numpy().T       # (242, 3000)
    assert out.shape == gt.shape == (242, STEPS)
    assert np.abs(out[:, -1] - gt[:, 1]).sum() == 0       # lava-dl's assertion
    assert out[:, -1].sum() == gt[:, 1].sum() == 0        # ... of two silent columns
    assert int((out == gt).sum()) == 719_654              # 99.1259 % without the lag
    assert np.array_equal(out[:, :-1], gt[:, 1:]) and not gt[:, 0].any()   # 100 % with it
    assert int(out.sum()) == int(gt.sum()) == 22_572      # the last step is silent in both
    spikes = {n: int(reference[n]["s"].sum()) for n in ("layer2", "layer3", "layer4")}
    assert spikes == {"layer2": 17_138, "layer3": 26_213, "layer4": 22_572}


def test_the_delays_matter_and_engines_and_chunks_agree(reference, ntidigits):
    """The same network with every delay 0 gives another output (the delays are doing
    something); the torch engine and chunks shorter than the delays give the compiled
    engine's trace exactly (a delayed Dense carries what it still owes across a chunk)."""
    flat = dataclasses.replace(ntidigits, nodes={
        n: dataclasses.replace(node, delay=np.zeros((), np.int64)) if isinstance(node, Dense)
        else node for n, node in ntidigits.nodes.items()})
    undelayed = run_reference(flat, _frames(400), record=True).trace
    assert not torch.equal(undelayed["layer2"]["s"], reference["layer2"]["s"][:400])
    for engine, chunk in (("compiled", 37), ("torch", 500)):
        steps = 1000 if engine == "torch" else STEPS
        trace = run_reference(ntidigits, _frames(steps), record=True, engine=engine,
                              chunk_steps=chunk).trace
        for name, values in trace.items():
            for var, got in values.items():
                assert torch.equal(got, reference[name][var][:steps]), (engine, name, var)


def _delayed_events(net, synapse: str, source_spikes: torch.Tensor, steps: int) -> dict[int, int]:
    """``{d: synaptic events}`` through delays ``d > 0`` that reached ``synapse``'s output
    within ``steps``: pre-synaptic spikes at ``t − 1 − d`` on synapses of delay ``d`` and
    non-zero weight (only the delays that delivered any)."""
    node = net.nodes[synapse]
    d, w = node.delays(), np.asarray(node.weight) != 0
    s = source_spikes[:steps, 0].reshape(steps, -1).numpy() != 0
    counts = {}
    for k in range(1, node.max_delay() + 1):
        live = (w & (d == k)).sum(axis=0)          # per input: synapses of delay k
        if steps > k + 1 and int((s[:steps - 1 - k] * live).sum()):
            counts[k] = int((s[:steps - 1 - k] * live).sum())
    return counts


def test_bit_exact_with_netx_and_eevacts_lava_graph(reference, ntidigits):
    """In the first :data:`WINDOW` steps netx's ``hdf5.Network(num_layers=5)`` on Lava (its
    ``DelayDense`` blocks) and eevact's Lava graph (Lava's stock ``DelayDense`` from the IR)
    each equal the reference in every u, v, s of every layer at every step; every layer
    fires, and input and layer2 spikes arrive through delays 1 … 62."""
    net = ntidigits
    layers = net.metadata["netx"]["layers"]
    frames = _frames(WINDOW)[:, 0].numpy()
    ref = {n: {k: v[:WINDOW] for k, v in d.items()} for n, d in reference.items()}
    spikes = {n: int(ref[n]["s"].sum()) for n in layers}
    assert all(c > 0 for c in spikes.values()), spikes
    delayed = {"layer2.synapse": _delayed_events(net, "layer2.synapse", ref["input"]["s"], WINDOW),
               "layer3.synapse": _delayed_events(net, "layer3.synapse", ref["layer2"]["s"], WINDOW)}
    for name, counts in delayed.items():     # many delays deliver, the longest (62) too
        assert len(counts) > 20 and max(counts) == 62 and sum(counts.values()) > 200, (name, counts)

    theirs = run_netx(NTI / "ntidigits.net", net, frames).trace     # num_layers from the import
    assert sorted(theirs) == sorted(layers)
    compared = 0
    for name in layers:
        for var in ("u", "v", "s"):
            assert torch.equal(theirs[name][var], ref[name][var]), (name, var)
            compared += theirs[name][var].numel()
    assert compared == 3 * WINDOW * (256 + 256 + 242)

    ours = run_lava(net, frames, record=True).trace
    result = compare_traces(ref, ours, net.topological_order())
    assert result["mismatches"] == 0, result["first_divergence"]
    assert set(result["per_node"]) >= set(layers) | {"layer2.synapse", "layer3.synapse"}


# --- a small delayed Dense, by hand --------------------------------------------------------

def _hand_net() -> IntNetwork:
    """Input (2, 1, 1) -> flatten -> Dense W = [[10, 20], [−5, 7]], weight_exp −1, delays
    [[0, 3], [2, 0]] -> LIF -> identity Dense -> readout."""
    nodes = {"input": Input((2, 1, 1), max_count=1), "flat": Flatten((2, 1, 1)),
             "syn": Dense(np.array([[10, 20], [-5, 7]]), weight_exp=-1,
                          delay=np.array([[0, 3], [2, 0]])),
             "lif": LIF((2,), du=4095, dv=0, vth=1, bias_mant=np.zeros(2, np.int64)),
             "out": Dense(np.eye(2, dtype=np.int64)),
             "readout": LIReadout(2, np.full(2, 4095), np.zeros(2, np.int64), vth_early=0,
                                  vth_mean=0, early_on=0, mean_on=0)}
    edges = [("input", "flat"), ("flat", "syn"), ("syn", "lif"), ("lif", "out"), ("out", "readout")]
    return IntNetwork(nodes=nodes, edges=edges, dt_us=1000, class_names=["a", "b"])


def _hand_frames() -> np.ndarray:
    """Input 0 spikes at steps 0 and 3, input 1 at steps 1, 4 and 5 (10 steps)."""
    f = np.zeros((10, 2, 1, 1), np.int64)
    f[[0, 3], 0] = 1
    f[[1, 4, 5], 1] = 1
    return f


#: ``a[t] = Σ_d shift(W_d s[t − 1 − d], −1)``, each delay's sum floored on its own:
#: output 0: w 10 (delay 0) -> 10 >> 1 = 5 one step after input 0 (t = 1, 4); w 20 (delay 3)
#: -> 10 four steps after input 1 (t = 5, 8, 9). Output 1: w −5 (delay 2) -> −5 >> 1 = −3
#: three steps after input 0 (t = 3, 6); w 7 (delay 0) -> 3 one step after input 1 (t = 2,
#: 5, 6). At t = 6 output 1 gets −3 + 3 = 0, where one shift of the sum would give
#: (−5 + 7) >> 1 = 1: Lava shifts each delay's column of its buffer separately.
HAND_A = [[0, 5, 0, 0, 5, 10, 0, 0, 10, 10],
          [0, 0, 3, -3, 0, 3, 0, 0, 0, 0]]


def test_hand_worked_delayed_dense_both_engines_chunks_and_lava():
    net, frames = _hand_net(), _hand_frames()
    s = torch.from_numpy(frames.reshape(10, 1, 2))
    assert dense_all_steps(s, net.nodes["syn"])[:, 0].T.tolist() == HAND_A
    traces = []
    for engine in ("compiled", "torch"):
        for chunk in (None, 1, 3, 4):   # 3 and 4: delay-3 spikes cross a chunk boundary
            r = run_reference(net, torch.from_numpy(frames)[:, None], record=True,
                              engine=engine, chunk_steps=chunk)
            assert r.trace["syn"]["a"][:, 0].T.tolist() == HAND_A, (engine, chunk)
            traces.append(r.trace)
    for trace in traces[1:]:
        assert all(torch.equal(trace[n][k], traces[0][n][k]) for n in trace for k in trace[n])
    lava = run_lava(net, frames, record=True).trace
    assert lava["syn"]["a"][:, 0].T.tolist() == HAND_A
    result = compare_traces(traces[0], lava, net.topological_order())
    assert result["mismatches"] == 0 and result["values_compared"] > 0, result["first_divergence"]


# --- the artifact ---------------------------------------------------------------------------

def test_artifact_round_trips_delays_and_old_files_read_as_zero(tmp_path, ntidigits):
    net = _hand_net()
    back = read_artifact(write_artifact(tmp_path / "hand.h5", net, report=None))
    assert np.array_equal(back.nodes["syn"].delay, [[0, 3], [2, 0]])
    assert back.nodes["syn"].delay.dtype == np.int64
    assert np.asarray(back.nodes["out"].delay).shape == () and back.nodes["out"].max_delay() == 0
    nti = read_artifact(write_artifact(tmp_path / "nti.h5", ntidigits, report=None))
    for name, node in ntidigits.nodes.items():
        if isinstance(node, Dense):
            assert np.array_equal(nti.nodes[name].delay, node.delay), name
    scalar = dataclasses.replace(net, nodes={**net.nodes, "out": dataclasses.replace(
        net.nodes["out"], delay=np.int64(5) * np.ones((), np.int64))})
    again = read_artifact(write_artifact(tmp_path / "scalar.h5", scalar, report=None))
    assert int(again.nodes["out"].delay) == 5 and again.nodes["out"].delays().tolist() == [[5, 5], [5, 5]]
    # a file written before the field: no delay dataset -> 0
    with h5py.File(tmp_path / "hand.h5", "a") as f:
        assert int(f.attrs["format_version"]) == 2
        for name in f["nodes"]:
            if "delay" in f["nodes"][name]:
                del f["nodes"][name]["delay"]
    old = read_artifact(tmp_path / "hand.h5")
    assert all(np.asarray(n.delay).shape == () and n.max_delay() == 0
               for n in old.nodes.values() if isinstance(n, Dense))
    for committed in ("docs/results/report-artifact-tiny/artifact.h5",
                      "docs/results/stream-tiny/trigger.h5"):
        dense = [n for n in read_artifact(ROOT / committed).nodes.values() if isinstance(n, Dense)]
        assert dense and all(n.max_delay() == 0 for n in dense)


# --- refusals ---------------------------------------------------------------------------------

@pytest.mark.parametrize("delay, needle", [
    (np.array([[0, -1], [0, 0]]), "delay outside [0, 62]"),
    (np.array([[0, 63], [0, 0]]), "delay outside [0, 62]"),
    (np.zeros((3, 2), np.int64), "delay has shape (3, 2), expected a scalar or the weight's (2, 2)"),
])
def test_bad_delays_are_refused_in_one_line(delay, needle, tmp_path):
    net = _hand_net()
    net.nodes["syn"] = dataclasses.replace(net.nodes["syn"], delay=delay)
    with pytest.raises(ValueError, match=None) as exc:
        net.validate()
    assert needle in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(InputError) as exc:
        run_reference(net, torch.zeros((4, 1, 2, 1, 1), dtype=torch.int64))
    assert needle in str(exc.value) and "\n" not in str(exc.value)
    good = write_artifact(tmp_path / "good.h5", _hand_net(), report=None)
    with h5py.File(good, "a") as f:
        del f["nodes/syn/delay"]
        f["nodes/syn/delay"] = delay
    with pytest.raises(InputError, match="'syn'") as exc:
        read_artifact(good)
    assert needle in str(exc.value)


def _netx_copy(tmp_path: Path, layer: str = "2", delay=None, weight=None) -> Path:
    path = tmp_path / "copy.net"
    shutil.copy(NTI / "ntidigits.net", path)
    with h5py.File(path, "a") as f:
        if delay is not None:
            del f[f"layer/{layer}/delay"]
            f[f"layer/{layer}/delay"] = np.asarray(delay, dtype=np.float32)
        if weight is not None:
            del f[f"layer/{layer}/weight"]
            f[f"layer/{layer}/weight"] = np.asarray(weight, dtype=np.float32)
    return path


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


@pytest.mark.parametrize("case, needle", [
    ("negative", "layer 2: negative synaptic delay -1"),
    ("shape", "layer 2: delay of shape (10,) fits neither the weight (256, 64)"),
    ("weights", "layer 3: weights in [-201, 201]"),
])
def test_import_netx_refuses_bad_delays_and_weights_with_exit_2(case, needle, tmp_path, capsys):
    rng = np.random.default_rng(0)
    if case == "negative":
        d = np.zeros(256)
        d[5] = -1
        path = _netx_copy(tmp_path, delay=d)
    elif case == "shape":
        path = _netx_copy(tmp_path, delay=np.ones(10))
    else:   # odd weights beyond [-128, 127]: Lava keeps them (exponent 0), no 8-bit mantissa does
        w = rng.integers(-100, 101, size=(256, 256)) * 2 + 1
        w[0, :2] = (-201, 201)
        path = _netx_copy(tmp_path, layer="3", weight=w)
    out = tmp_path / "out.h5"
    assert main(["import-netx", str(path), "--out", str(out), "--num-layers", "5"]) == 2
    assert needle in _error_line(capsys)
    assert not out.exists()


def test_import_netx_clamps_delays_above_62_and_takes_every_shape(tmp_path, capsys):
    """As netx's ``create_dense``: a delay above 62 anywhere clips the array to [0, 62];
    one per input is repeated over the outputs (netx tries one per output first); a scalar
    delays every synapse; all zero is no delay."""
    d = np.zeros(256)
    d[:3] = (70, 1.7, 62)
    net = read_netx(_netx_copy(tmp_path, delay=d), num_layers=5)
    assert net.metadata["netx"]["clamped_delays"] == ["layer2"]
    assert net.nodes["layer2.synapse"].delays()[:3, 0].tolist() == [62, 1, 62]
    assert main(["import-netx", str(tmp_path / "copy.net"), "--out", str(tmp_path / "c.h5"),
                 "--num-layers", "5"]) == 0
    assert ("synaptic delays (netx's DelayDense): layer2.synapse up to 62 steps, layer3.synapse "
            "up to 62 steps; clamped to 62 as netx does: layer2") in capsys.readouterr().out
    per_input = np.arange(64) % 7       # layer 2 is 256 x 64 (a square one reads per output first)
    net = read_netx(_netx_copy(tmp_path, delay=per_input), num_layers=5)
    assert np.array_equal(net.nodes["layer2.synapse"].delays(), np.tile(per_input, (256, 1)))
    net = read_netx(_netx_copy(tmp_path, layer="3", delay=np.float32(4)), num_layers=5)
    assert np.all(net.nodes["layer3.synapse"].delays() == 4)
    net = read_netx(_netx_copy(tmp_path, layer="3", delay=np.zeros(256)), num_layers=5)
    assert np.asarray(net.nodes["layer3.synapse"].delay).shape == ()


def test_export_netx_names_a_delayed_dense_as_what_it_cannot_write(ntidigits):
    """export-netx writes no delays (yet): a delayed Dense ends a netx part, with the reason."""
    from eevact.deploy.netx_export import netx_parts
    parts, skipped = netx_parts(ntidigits)
    assert skipped["layer2.synapse"] == "a dense layer with synaptic delays (export-netx does not write delays)"
    assert all("layer2.synapse" not in part.nodes for part in parts)
