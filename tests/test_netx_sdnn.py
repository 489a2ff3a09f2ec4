"""lava-dl's sigma-delta (SDNN) ground truths reproduced by eevact (issue 20).

lava-dl 0.6.0 ships ``gts/pilotnet_sdnn`` with its wheel, used by three tests:

* ``test_hdf5.py::test_pilotnet_sdnn``: ``hdf5.Network(network.net)``, the frame
  ``input.npy`` (a one-step RingBuffer: the same frame every step) into the input layer's
  ``Delta``, ``len(net.layers) = 9`` steps; the output ``Sigma``'s values equal
  ``output.npy`` (error 0);
* ``test_hdf5.py::test_pilotnet_sdnn_spike_exp``: the same with ``spike_exp=0``; the mean
  absolute error to ``output.npy / 2^6`` must be below ``2 · 2^6``;
* ``test_hdf5_nx.py::test_pilotnet_sdnn_square`` (a Loihi 2 board): ``square_network.net``
  with ``skip_layers=1``, ``act0.npy[:33, :33]`` (the input layer's payloads) into the first
  conv, 5 steps; each of the four layers' ``sigma`` equals ``sigma<k>_square.npy[..., 4]``;
  and ``test_hdf5_nx.py::test_pilotnet_sdnn`` (the board, ``skip_layers=1``, ``act0.npy``,
  ``len(net) + 1 = 9`` steps, ``output.npy`` again).

Here each comes from ``eevact import-netx`` (``--spike-exp``, ``--skip-layers``) and the
integer reference, to lava-dl's assertion and further: every step of every layer the files
hold (``sigma*_square.npy`` and ``sigma1/2.npy`` hold 20 steps, lava-dl checks one; ``act0.npy``
is the input layer's payloads of the CPU run, checked here against the reference's Delta),
and eevact's Lava graph and netx's own ``hdf5.Network`` on Lava equal the reference in
every variable of every layer at every step, every layer sending.
"""
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from eevact.cli import main
from eevact.deploy.artifact import read_artifact, write_artifact
from eevact.quantize.ir import (SDN_RELU, Delta, Dense, Flatten, Input, IntNetwork, LIReadout,
                                Sigma, SigmaDelta)
from eevact.sim.lava_runner import run_lava
from eevact.sim.netx_lava import run_netx
from eevact.sim.reference import run_reference

sys.path.insert(0, str(Path(__file__).parent))
from test_artifact import _assert_same_nodes  # noqa: E402

NETX_TESTS = (Path(importlib.util.find_spec("lava.lib.dl.netx").origin).parents[4]
              / "tests" / "lava" / "lib" / "dl" / "netx")
SDNN = NETX_TESTS / "gts" / "pilotnet_sdnn"
#: lava-dl's test_pilotnet_sdnn: num_steps = len(net.layers)
STEPS = 9
#: The SDNN layers of PilotNet as the import names them (layer 5 is netx's flatten).
LAYERS = ["layer0", "layer1", "layer2", "layer3", "layer4", "layer6", "layer7", "layer8", "layer9"]


def _import(tmp_path, *flags, net: str = "network.net"):
    out = tmp_path / f"{net}{'-'.join(flags)}.h5"
    assert main(["import-netx", str(SDNN / net), "--out", str(out), *flags]) == 0
    return read_artifact(out)


def _lava_frames(raw: np.ndarray) -> np.ndarray:
    """A lava-dl array ``(W, H, C, T)`` as frames ``(T, C, H, W)`` (int64)."""
    return np.ascontiguousarray(raw.transpose(3, 2, 1, 0)).astype(np.int64)


def _repeated_input(steps: int) -> np.ndarray:
    """``input.npy`` as lava-dl's one-step RingBuffer plays it: the frame at every step."""
    frame = _lava_frames(np.load(SDNN / "input.npy"))[0]
    return np.ascontiguousarray(np.broadcast_to(frame, (steps,) + frame.shape))


def _sent(trace, layers) -> dict[str, int]:
    return {n: int((trace[n]["s"] != 0).sum()) for n in layers}


def test_pilotnet_sdnn_output_reproduced_by_the_reference(tmp_path, capsys):
    """lava-dl's assertion (error 0 over the 9 steps of the output Sigma), and the input
    layer's payloads over 20 steps equal ``act0.npy`` (the frame once, then no change to
    send), every layer sending."""
    net = _import(tmp_path)
    out = capsys.readouterr().out
    assert "Delta, Sigma, SigmaDelta" in out and "spike_exp 6" in out
    assert [type(net.nodes[n]).__name__ for n in LAYERS] == \
        ["Delta"] + ["SigmaDelta"] * 7 + ["Sigma"]
    result = run_reference(net, _repeated_input(20)[:, None], record=True)
    gt = np.load(SDNN / "output.npy")                                   # (1, 9)
    output = result.trace["layer9"]["s"][:STEPS, 0].numpy().T
    assert int(np.abs(output - gt).sum()) == 0
    assert int((gt != 0).sum()) == 8
    act0 = _lava_frames(np.load(SDNN / "act0.npy"))                    # (20, 3, 33, 100)
    assert np.array_equal(result.trace["layer0"]["s"][:, 0].numpy(), act0)
    assert int((act0[1:] != 0).sum()) == 0 and int((act0[0] != 0).sum()) == 9_656
    sent = _sent(result.trace, LAYERS)
    assert min(sent.values()) > 0, sent


def test_pilotnet_sdnn_spike_exp_0_to_lava_dls_bound():
    """``spike_exp=0`` (payloads without fraction bits): lava-dl's assertion, the mean
    absolute error to ``output.npy / 64`` below ``2 · 64``; measured 76.78125 (the rounding
    of every payload compounds through eight layers). The next test holds these integers
    exactly against netx on Lava."""
    from eevact.deploy.netx_import import read_netx

    net = read_netx(SDNN / "network.net", spike_exp=0)
    assert net.nodes["layer3"].spike_exp == 0 and net.metadata["netx"]["spike_exp"] == 0
    result = run_reference(net, _repeated_input(STEPS)[:, None], record=True)
    output = result.trace["layer9"]["s"][:, 0].numpy().T
    gt = np.load(SDNN / "output.npy") / 64
    error = float(np.abs(output - gt).mean())
    assert error < 2 * 64
    assert error == pytest.approx(76.78125)


@pytest.mark.parametrize("spike_exp", [6, 0])
def test_pilotnet_sdnn_is_bit_exact_on_lava_and_in_netx(spike_exp, tmp_path):
    """Every variable (``sigma``, ``act``, ``residue``, ``error``, ``s``) of every layer at
    every one of the 9 steps: eevact's Lava graph (Lava's stock ``lava.proc.sdn`` processes)
    and netx's own ``hdf5.Network(spike_exp=…)`` on Lava equal the reference, every layer
    sending."""
    net = _import(tmp_path, "--spike-exp", str(spike_exp))
    frames = _repeated_input(STEPS)
    ref = run_reference(net, frames[:, None], record=True).trace
    theirs = run_netx(SDNN / "network.net", net, frames).trace
    assert sorted(theirs) == LAYERS
    compared = 0
    for name in LAYERS:
        assert sorted(theirs[name]) == sorted(type(net.nodes[name]).TRACE)
        for var, values in theirs[name].items():
            assert torch.equal(ref[name][var], values), (name, var)
            compared += values.numel()
    assert compared == STEPS * (4 * 3 * 33 * 100 + 5 * (24 * 16 * 49 + 36 * 7 * 24 + 64 * 4 * 22
                                                        + 64 * 2 * 20 + 100 + 50 + 10) + 2)
    sent = _sent(theirs, LAYERS)
    assert min(sent.values()) > 0, sent
    if spike_exp == 6:
        ours = run_lava(net, frames, record=True).trace
        for name, values in ref.items():      # every node, the synapses and decoder too
            for var, want in values.items():
                assert torch.equal(want, ours[name][var]), (name, var)


def test_pilotnet_sdnn_square_chip_sigmas_reproduced_at_every_step(tmp_path):
    """The chip test ``test_pilotnet_sdnn_square``: ``--skip-layers 1``, ``act0.npy[:33, :33]``
    into the first conv; lava-dl compares each layer's ``sigma`` after 5 steps, here all 20
    steps the files hold equal, in all four layers (every one non-zero)."""
    net = _import(tmp_path, "--skip-layers", "1", net="square_network.net")
    assert list(net.successors("input")) == ["layer1.synapse"]
    frames = _lava_frames(np.load(SDNN / "act0.npy")[:33, :33])
    result = run_reference(net, frames[:, None], record=True)
    for k in range(1, 5):
        chip = _lava_frames(np.load(SDNN / f"sigma{k}_square.npy"))      # (20, C, H, W)
        ours = result.trace[f"layer{k}"]["sigma"][:, 0].numpy()
        assert chip.shape == ours.shape == (20,) + tuple(net.nodes[f"layer{k}"].shape)
        assert np.array_equal(ours, chip), k
        assert np.array_equal(ours[4], chip[4])                             # lava-dl's check
        assert int((chip != 0).sum()) > 0.9 * chip.size
    assert min(_sent(result.trace, [f"layer{k}" for k in range(1, 5)]).values()) > 0


def test_pilotnet_sdnn_chip_test_reproduced_from_the_input_layers_payloads(tmp_path):
    """The chip test ``test_pilotnet_sdnn`` (``skip_layers=1``, ``act0.npy``, 9 steps):
    ``output.npy`` again, and the two sigma traces it keeps commented out, ``sigma1.npy``
    and ``sigma2.npy``, at all 20 steps."""
    net = _import(tmp_path, "--skip-layers", "1")
    assert "layer0" not in net.nodes
    result = run_reference(net, _lava_frames(np.load(SDNN / "act0.npy"))[:, None], record=True)
    output = result.trace["layer9"]["s"][:STEPS, 0].numpy().T
    assert np.array_equal(output, np.load(SDNN / "output.npy"))
    for k in (1, 2):
        chip = _lava_frames(np.load(SDNN / f"sigma{k}.npy"))
        assert np.array_equal(result.trace[f"layer{k}"]["sigma"][:, 0].numpy(), chip), k


def _hand_net() -> IntNetwork:
    """Input (2, 1, 1), signed → Delta (vth 2, cum_error) → Dense [[1, 0], [1, −1]] →
    SigmaDelta (vth 2, bias (1, 0), ReLU, state_exp 1) → Dense [[1, 1]] → Sigma → decoder."""
    n = {"input": Input(shape=(2, 1, 1), max_count=10, min_count=-10),
         "delta": Delta(shape=(2, 1, 1), vth=2, cum_error=1),
         "flat": Flatten(in_shape=(2, 1, 1)),
         "d1": Dense(weight=np.array([[1, 0], [1, -1]]), num_message_bits=16),
         "sd": SigmaDelta(shape=(2,), vth=2, bias=np.array([1, 0]), act_mode=SDN_RELU,
                          state_exp=1),
         "d2": Dense(weight=np.array([[1, 1]]), num_message_bits=16),
         "sigma": Sigma(shape=(1,)),
         "d3": Dense(weight=np.array([[1]]), num_message_bits=24),
         "out": LIReadout(n_classes=1, dv=np.array([4095]), bias=np.array([0]), vth_early=0,
                          vth_mean=0, early_on=0, mean_on=0)}
    names = list(n)
    return IntNetwork(nodes=n, edges=list(zip(names, names[1:])), dt_us=1000, class_names=["y"])


#: Worked by hand (every step in the comments): the inputs, the Delta's payloads, the
#: SigmaDelta's, the Sigma's.
HAND_X = [(1, 3), (1, 3), (1, 0), (5, 0), (5, 4), (0, 4), (0, 4)]
# Delta, θ = 2, cum_error (error += d; send d where |error| ≥ 2; error = 0 where sent):
#   ch0 x 1,1,1,5,5,0,0: d 1 (error 1: no, residue 1), 1−1+1 = 1 (error 2: send 1), 0, 4 (send),
#       0, −5 (send), 0                                      → s0 = 0, 1, 0, 4, 0, −5, 0
#   ch1 x 3,3,0,0,4,4,4: d 3 (send), 0, −3 (send), 0, 4 (send), 0, 0  → s1 = 3, 0, −3, 0, 4, 0, 0
HAND_DELTA = [(0, 3), (1, 0), (0, -3), (4, 0), (0, 4), (-5, 0), (0, 0)]
# d1: a0[t] = s0[t−1] = 0, 0, 1, 0, 4, 0, −5;  a1[t] = s0[t−1] − s1[t−1] = 0, −3, 1, 3, 4, −4, −5
# SigmaDelta, E = 1: θ = 4, bias << 1 = (2, 0), s = s' >> 1 (floor):
#   ch0 sigma 0,0,1,1,5,5,0 → x = 2,2,3,3,7,7,2: d 2, 2, 3, 3 (residues, never ≥ 4),
#       7 (send: s = 7 >> 1 = 3), 0, 2 − 7 = −5 (send: −5 >> 1 = −3)
#   ch1 sigma 0,−3,−2,1,5,1,−4 → x (ReLU) 0,0,0,1,5,1,0: d 0,0,0,1 (residue 1), 4 + 1 = 5
#       (send: 5 >> 1 = 2), 1 − 5 = −4 (send: −4 >> 1 = −2), 0 − 1 = −1 (residue −1)
HAND_SD = [(0, 0), (0, 0), (0, 0), (0, 0), (3, 2), (0, -2), (-3, 0)]
# d2: a[t] = s0[t−1] + s1[t−1] = 0, 0, 0, 0, 0, 5, −2;  Sigma: the running sum
HAND_SIGMA = [0, 0, 0, 0, 0, 5, 3]


@pytest.mark.parametrize("engine, chunk", [("compiled", None), ("compiled", 3), ("torch", 2)])
def test_sigma_delta_rules_worked_by_hand(engine, chunk):
    """Lava's delta rule with ``cum_error``, a ReLU that cuts a negative sigma, the scaled
    bias and threshold, the floor of an odd negative payload, and the Sigma's running sum,
    against the values worked out above; across chunk boundaries and in both engines."""
    net = _hand_net()
    frames = np.array(HAND_X).reshape(7, 1, 2, 1, 1)
    trace = run_reference(net, frames, record=True, engine=engine, chunk_steps=chunk).trace
    assert trace["delta"]["s"][:, 0].reshape(7, 2).tolist() == [list(r) for r in HAND_DELTA]
    assert trace["sd"]["s"][:, 0].tolist() == [list(r) for r in HAND_SD]
    assert trace["sigma"]["s"][:, 0, 0].tolist() == HAND_SIGMA
    assert trace["sigma"]["sigma"][:, 0, 0].tolist() == HAND_SIGMA


def test_sigma_delta_rules_by_hand_on_lava_and_through_the_artifact(tmp_path):
    """The same network on eevact's Lava graph (Lava's stock Delta, SigmaDelta and Sigma
    models, ``cum_error`` on, which no netx file sets) equals the hand-worked values and the
    reference in every variable, after a round trip through the artifact."""
    net = read_artifact(write_artifact(tmp_path / "hand.h5", _hand_net(), report=None))
    _assert_same_nodes(_hand_net(), net)             # every field of every node, exactly
    assert net.nodes["input"].min_count == -10 and net.nodes["delta"].cum_error == 1
    frames = np.array(HAND_X).reshape(7, 2, 1, 1)
    ours = run_lava(net, frames, record=True).trace
    ref = run_reference(net, frames[:, None], record=True).trace
    for name, values in ref.items():
        for var, want in values.items():
            assert torch.equal(want, ours[name][var]), (name, var)
    assert ours["sd"]["s"][:, 0].tolist() == [list(r) for r in HAND_SD]
    assert ours["sigma"]["s"][:, 0, 0].tolist() == HAND_SIGMA


def test_signed_input_is_clipped_to_its_range_and_counts_stay_non_negative():
    """An Input with ``min_count < 0`` clips both ways (the reference and the Lava graph's
    frame check); an Input of counts still refuses negative frames."""
    from eevact.deploy.graph import prepare_frames
    from eevact.errors import InputError

    net = _hand_net()
    frames = np.array([[[[-30]], [[30]]]])                      # (1, 2, 1, 1)
    assert prepare_frames(net, frames).reshape(-1).tolist() == [-10, 10]
    trace = run_reference(net, frames[:, None], record=True).trace
    assert trace["input"]["s"].reshape(-1).tolist() == [-10, 10]
    net.nodes["input"].min_count = 0
    with pytest.raises(InputError, match="negative event counts"):
        run_reference(net, frames[:, None])


def _sdnn_variant(tmp_path, **changes) -> Path:
    """``network.net`` copied with layer 2's neuron changed (h5py)."""
    import h5py
    import shutil

    path = tmp_path / "variant.net"
    shutil.copy(SDNN / "network.net", path)
    with h5py.File(path, "r+") as f:
        g = f["layer/2/neuron"]
        for key, value in changes.items():
            if key in g:
                del g[key]
            g[key] = value
    return path


@pytest.mark.parametrize("case, argv, needle", [
    ("activation", [], "SDNN activation 'tanh'"),
    ("reset", ["--reset-interval", "4"], "a reset interval on SDNN layers"),
    ("spike-exp", ["--spike-exp", "8"], "spike_exp must be in [0, 7]"),
    ("vth", [], "threshold vThMant 4096 << 12 exceeds"),
])
def test_import_netx_sdnn_refusals_are_one_line(case, argv, needle, tmp_path, capsys):
    """What netx would run differently from what the file says (an activation it ignores, a
    reset it drops with a warning) and what leaves Lava's fields, refused with exit 2."""
    path = SDNN / "network.net"
    if case == "activation":
        path = _sdnn_variant(tmp_path, activation=np.array(b"tanh", dtype=object))
    elif case == "vth":
        path = _sdnn_variant(tmp_path, vThMant=np.int64(4096))
    out = tmp_path / "out.h5"
    assert main(["import-netx", str(path), "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not out.exists()
