"""lava-dl's own ground truths reproduced by eevact (issue 20): ``tiny.net``'s ``test_tinynet``.

lava-dl 0.6.0 ships with its wheel ``tests/lava/lib/dl/netx/test_hdf5.py::test_tinynet``:
netx's ``hdf5.Network`` of ``tiny.net`` with Lava's ``io.reset.Reset(interval=17,
offset=i − 1)`` on every block's ``u`` and ``v``, the sample fed as the input neurons' bias
(``gts/tinynet/input_bias.npy``), run for ``17 + len(net)`` steps; it asserts that the
output spikes ``output[..., 2:17]`` equal ``gts/tinynet/output.npy``'s ``gt[..., 1:]``
(error 0). Here the same network comes from ``eevact import-netx --reset-interval 17
--reset-offset 0`` (netx's ``reset_offset = 0`` is that schedule) and is driven through
:func:`~eevact.deploy.netx_import.with_input_bias`:

* the integer reference reproduces that assertion, and lava-dl's other ``tinynet`` ground
  truths to their own tests' assertions (``test_blocks.py``: the input layer's spikes,
  layer 1's current and spikes), and the output again in each of four sample periods in a
  row (which the reset makes independent; without it the first period already differs);
* eevact's Lava graph (Lava's own ``Reset`` processes on each LIF) and netx's own
  ``hdf5.Network`` on Lava, with lava-dl's ``Reset`` processes and with netx's
  ``reset_interval`` (``LIFReset``), equal the reference in every layer's ``u``, ``v`` and
  spikes at every step, every layer firing, the resets zeroing non-zero states.
"""
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from eevact.cli import main
from eevact.deploy.artifact import read_artifact
from eevact.deploy.netx_import import read_netx, with_input_bias
from eevact.quantize.ir import resets_after
from eevact.sim.lava_runner import run_lava
from eevact.sim.netx_lava import run_netx
from eevact.sim.reference import decay, run_reference

NETX_TESTS = (Path(importlib.util.find_spec("lava.lib.dl.netx").origin).parents[4]
              / "tests" / "lava" / "lib" / "dl" / "netx")
GTS = NETX_TESTS / "gts" / "tinynet"
#: lava-dl's test_tinynet: steps_per_sample
SAMPLE = 17


def _gt(name: str) -> np.ndarray:
    """A tinynet ground truth as lava-dl's tests read it (``[0]``: the one sample), in the
    IR's layout ``(C, H, W, T)`` (lava-dl transposes it to Lava's ``(W, H, C, T)``)."""
    return np.load(GTS / f"{name}.npy")[0]


def _input_bias() -> np.ndarray:
    """``input_bias.npy`` (Lava's ``(W, H, C)``, float64 holding integers) in the IR's
    ``(C, H, W)``."""
    return np.load(GTS / "input_bias.npy").transpose(2, 1, 0)


@pytest.fixture(scope="module")
def tinynet(tmp_path_factory):
    """``tiny.net`` through ``eevact import-netx`` with lava-dl's reset schedule, read back."""
    out = tmp_path_factory.mktemp("tinynet") / "tiny.h5"
    assert main(["import-netx", str(NETX_TESTS / "tiny.net"), "--out", str(out),
                 "--reset-interval", str(SAMPLE), "--reset-offset", "0"]) == 0
    return read_artifact(out)


def _zeros(net, steps: int) -> np.ndarray:
    return np.zeros((steps,) + tuple(net.nodes[net.input_name].shape), dtype=np.int64)


def test_import_netx_records_the_reset_in_the_artifact(tinynet, capsys):
    """netx's ``hdf5.Network(reset_interval=17, reset_offset=0)`` zeroes block ``k`` before
    Lava step ``t`` with ``t mod 17 = (0 + 1 + k) mod 17``, i.e. after reference step
    ``(k − 1) mod 17``; lava-dl's test connects ``Reset(interval=17, offset=k − 1)``: the
    same. The artifact holds it per layer and in the metadata; the decoder has none."""
    assert tinynet.metadata["netx"]["reset"] == {"interval": 17, "offset": 0, "timing": "lava",
                                                 "period": 17}
    assert "--reset-interval 17 --reset-offset 0" in tinynet.metadata["provenance"]["command"]
    schedule = {n: (tinynet.nodes[n].reset_interval, tinynet.nodes[n].reset_offset)
                for n in ("layer0", "layer1", "layer2")}
    assert schedule == {"layer0": (17, 16), "layer1": (17, 0), "layer2": (17, 1)}
    assert np.flatnonzero(resets_after(tinynet.nodes["layer2"], 0, 40)).tolist() == [1, 18, 35]
    assert not hasattr(tinynet.nodes["decoder"], "reset_interval")
    assert read_netx(NETX_TESTS / "tiny.net").nodes["layer0"].reset_interval == 0  # default


def test_tinynet_ground_truth_reproduced_by_the_reference(tinynet):
    """lava-dl's assertion: ``|output[..., 2:17] − gt[..., 1:]|`` sums to 0, ``output`` the
    output layer's spikes over ``17 + len(net)`` steps (Lava's steps 1…20 are the
    reference's 0…19)."""
    net = with_input_bias(tinynet, _input_bias())
    steps = SAMPLE + 3
    gt = _gt("output").reshape(36, 16)                                    # (neuron, step)
    for engine, chunk in (("compiled", None), ("compiled", 1), ("compiled", 6), ("torch", None)):
        trace = run_reference(net, torch.from_numpy(_zeros(net, steps)[:, None]), record=True,
                              engine=engine, chunk_steps=chunk).trace
        output = trace["layer2"]["s"].reshape(steps, 36).numpy().T        # (neuron, step)
        assert int(np.abs(output[:, 2:17] - gt[:, 1:]).sum()) == 0, (engine, chunk)
        assert int(output[:, 2:17].sum()) == int(gt[:, 1:].sum()) == 92   # the output fires
    for layer in ("layer0", "layer1", "layer2"):
        assert int(trace[layer]["s"].sum()) > 0, layer

    # stricter: lava-dl's other tinynet ground truths, to the assertions of their own tests
    # (test_blocks.py). test_input: the input block driven by input_bias.npy gives
    # input.npy[..., 1:] over its 15 steps (the reference's steps 0…14).
    s0 = trace["layer0"]["s"][:, 0].numpy()                               # (T, C, H, W)
    assert np.array_equal(s0[:15], _gt("input")[..., 1:].transpose(3, 0, 1, 2))
    # test_conv: layer 1's current is 64 × current.npy at all 16 steps and its spikes are
    # layer1.npy with its step 0 zeroed (ours fires on its bias alone there).
    u1, s1 = (trace["layer1"][k][:16, 0].numpy() for k in ("u", "s"))
    assert np.array_equal(u1, 64 * _gt("current").transpose(3, 0, 1, 2))
    s1[0] = 0
    assert np.array_equal(s1, _gt("layer1").transpose(3, 0, 1, 2))
    assert int(s1.sum()) == int(_gt("layer1").sum()) == 1633


def test_the_reset_makes_every_sample_period_reproduce_the_ground_truth(tinynet):
    """With the reset every period of 17 steps starts each layer from zero, so the output
    reproduces the ground truth in each of four periods in a row; without the reset (the
    same bias, netx's default) it misses it already in the first."""
    periods = 4
    steps = SAMPLE * periods + 3
    gt = _gt("output").reshape(36, 16)[:, 1:]
    errors = {}
    for label, net in (("reset", tinynet), ("none", read_netx(NETX_TESTS / "tiny.net"))):
        net = with_input_bias(net, _input_bias())
        out = run_reference(net, torch.from_numpy(_zeros(net, steps)[:, None]),
                            record=True).trace["layer2"]["s"].reshape(steps, 36).numpy().T
        errors[label] = [int(np.abs(out[:, 2 + SAMPLE * k:17 + SAMPLE * k] - gt).sum())
                         for k in range(periods)]
    assert errors["reset"] == [0] * periods
    assert errors["none"][0] > 0 and all(e > 0 for e in errors["none"])


def _assert_same(ref: dict, other: dict, layers, what: str) -> int:
    compared = 0
    for name in layers:
        for var in ("u", "v", "s"):
            a, b = ref[name][var].numpy(), other[name][var].numpy()
            assert a.shape == b.shape, (what, name, var)
            assert int((a != b).sum()) == 0, f"{what}: {name}.{var}: {int((a != b).sum())} differ"
            compared += a.size
    return compared


def test_tinynet_with_reset_and_bias_is_bit_exact_on_lava_and_in_netx(tinynet):
    """The network with lava-dl's reset schedule and bias, for two sample periods and the
    pipeline (37 steps: every layer's reset comes twice with a step after it): eevact's
    Lava graph and netx's own hdf5.Network (lava-dl's Reset processes, and netx's
    reset_interval) each equal the reference in every u, v, s at every step; every layer
    fires; and in netx's own run each reset zeroes a non-zero state: the step after it is
    what the rule gives from u = v = 0, not from the state before."""
    net = with_input_bias(tinynet, _input_bias())
    layers = net.metadata["netx"]["layers"]
    steps = 2 * SAMPLE + 3
    ref = run_reference(net, torch.from_numpy(_zeros(net, steps)[:, None]), record=True).trace
    ours = run_lava(net, _zeros(net, steps), record=True).trace
    for name, values in ref.items():     # every node, the decoder's too
        for var, want in values.items():
            assert torch.equal(want, ours[name][var]), (name, var)
    runs = {mode: run_netx(NETX_TESTS / "tiny.net", net, None, steps=steps, input_bias=_input_bias(),
                           reset_interval=SAMPLE, reset_offset=0, resets=mode).trace
            for mode in ("processes", "network")}
    for mode, theirs in runs.items():
        assert sorted(theirs) == sorted(layers)
        assert _assert_same(ref, theirs, layers, mode) == 3 * steps * (3 * 16 * 16 + 24 * 6 * 6 + 36)
    spikes = {n: int(runs["processes"][n]["s"].sum()) for n in layers}
    assert all(count > 0 for count in spikes.values()), spikes

    theirs = runs["processes"]
    zeroed = 0
    for name in layers:
        node = net.nodes[name]
        bias = np.asarray(node.bias_mant) << int(node.bias_exp)     # scalar, (C,) or full
        if bias.ndim == 1 and bias.shape != tuple(node.shape):
            bias = bias.reshape(-1, 1, 1)
        u, v, s = (theirs[name][k][:, 0].numpy() for k in ("u", "v", "s"))
        for t in np.flatnonzero(resets_after(node, 0, steps - 1)):
            assert int(np.abs(v[t]).sum()) > 0, (name, t)          # a non-zero state ...
            fresh = np.where(s[t + 1] != 0, 0, u[t + 1] + bias)     # ... then from zero
            carried = decay(torch.from_numpy(v[t]), 4096 - int(node.dv)).numpy() + u[t + 1] + bias
            assert np.array_equal(v[t + 1], fresh), (name, t)
            assert np.any((carried != fresh) & (s[t + 1] == 0)), (name, t)
            zeroed += 1
    assert zeroed == 8  # layer0 after steps 16, 33; layer1 after 0, 17, 34; layer2 after 1, 18, 35


@pytest.mark.parametrize("argv, needle", [
    (["--reset-interval", "0"], "--reset-interval must be at least 1, got 0"),
    (["--reset-offset", "2"], "--reset-offset needs --reset-interval"),
])
def test_import_netx_reset_flags_refuse_with_one_line(argv, needle, tmp_path, capsys):
    out = tmp_path / "out.h5"
    assert main(["import-netx", str(NETX_TESTS / "tiny.net"), "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not out.exists()


def _netx_without_input_neurons(path: Path) -> Path:
    """A netx file whose input layer has no neurons: input (8,) -> dense 3 CUBA."""
    import h5py

    with h5py.File(path, "w") as f:
        g = f.create_group("layer/0")
        g["type"], g["shape"] = np.array([b"input"], dtype="S10"), np.array([8])
        g = f.create_group("layer/1")
        g["type"], g["shape"] = np.array([b"dense"], dtype="S10"), np.array([3])
        g["weight"] = np.ones((3, 8), dtype=np.float32)
        n = g.create_group("neuron")
        n["type"], n["iDecay"], n["vDecay"], n["vThMant"] = np.array(b"CUBA", dtype=object), 4096, 0, 10
    return path


def test_input_bias_refuses_what_no_input_neurons_can_take(tinynet, tmp_path):
    from eevact.errors import InputError

    with pytest.raises(InputError, match="input bias has shape"):
        with_input_bias(tinynet, np.zeros((16, 16, 3)))              # Lava's layout, untransposed
    with pytest.raises(InputError, match="13-bit bias mantissa"):
        with_input_bias(tinynet, np.full((3, 16, 16), 5000))
    with pytest.raises(InputError, match="non-integer"):
        with_input_bias(tinynet, np.full((3, 16, 16), 0.5))
    with pytest.raises(InputError, match="no input layer of neurons"):
        with_input_bias(read_netx(_netx_without_input_neurons(tmp_path / "plain.net")), 1)
    assert tinynet.nodes["layer0"].bias_mant.shape == ()   # the copy, not the network, changed
    assert with_input_bias(tinynet, _input_bias()).nodes["layer0"].bias_mant.shape == (3, 16, 16)


def test_export_netx_of_an_import_with_a_reset_prints_the_netx_arguments(tinynet, tmp_path, capsys):
    """The reset is no field of a netx file; export-netx prints the hdf5.Network arguments
    that give it back (netx with them is the ``resets="network"`` run above)."""
    from eevact.deploy.artifact import write_artifact

    artifact = write_artifact(tmp_path / "tiny.h5", tinynet, report=None)
    out = tmp_path / "again.net"
    assert main(["export-netx", str(artifact), "--out", str(out)]) == 0
    assert "reset_interval=17, reset_offset=0)" in capsys.readouterr().out


# --- lava-dl's Loihi 2 chip traces of PilotNet LIF (test_hdf5_nx.py::test_pilotnet_lif) ----
PILOT = NETX_TESTS / "gts" / "pilotnet_lif"
#: the chip run's hdf5.Network(reset_interval=16) and its 24 recorded steps
PILOT_INTERVAL, PILOT_STEPS = 16, 24
#: chip trace file stem -> the IR node of that netx layer (layer6 is netx's flatten)
PILOT_LAYERS = {"input": "layer0", "conv-0": "layer1", "conv-1": "layer2", "conv-2": "layer3",
                "conv-3": "layer4", "conv-4": "layer5", "fc-0": "layer7", "fc-1": "layer8",
                "fc-2": "layer9"}


def _chip(stem: str) -> np.ndarray:
    """A chip trace in the IR's layout, int64: conv and input files are Lava's ``(W, H, C,
    T)`` → ``(T, C, H, W)``, dense ones ``(N, T)`` → ``(T, N)``; index ``t`` is the state
    after step ``t`` (lava-dl compares ``u`` after 15 steps with ``[..., 14]``)."""
    raw = np.load(PILOT / f"{stem}.npy")
    return (raw.transpose(3, 2, 1, 0) if raw.ndim == 4 else raw.T).astype(np.int64)


def _pilot(tmp_path, timing: str):
    out = tmp_path / f"pilot-{timing}.h5"
    assert main(["import-netx", str(PILOT / "network.net"), "--out", str(out), "--reset-interval",
                 str(PILOT_INTERVAL), "--reset-timing", timing]) == 0
    return with_input_bias(read_artifact(out), np.load(PILOT / "image.npy").transpose(2, 1, 0))


def _chip_mismatches(trace) -> dict:
    """Differing values per (layer, var) between a trace (recording 0) and the chip's."""
    bad = {}
    for stem, node in PILOT_LAYERS.items():
        files = {"s": stem} if stem == "input" else {"u": f"{stem}-u", "v": f"{stem}-v", "s": stem}
        for var, f in files.items():
            chip, ours = _chip(f), trace[node][var][:, 0].numpy()
            if var == "s":
                chip, ours = chip != 0, ours != 0
            assert chip.shape == ours.shape, (stem, var, chip.shape, ours.shape)
            bad[stem, var] = int((chip != ours).sum())
    return bad


def test_pilotnet_lif_chip_traces_reproduced_in_every_layer_and_step(tmp_path, capsys):
    """The chip run, as ``test_pilotnet_lif`` sets it up (``reset_interval=16``, the sample
    ``image.npy`` as the input layer's ``bias_mant`` at ``bias_exp`` 6, no input spikes),
    through ``import-netx --reset-interval 16 --reset-timing loihi2`` and the reference with
    ``probes="loihi2"``: every one of the 9,511,776 values (the input layer's spikes; u, v
    and spikes of conv-0 … fc-2) at every one of the 24 steps equals the chip's, lava-dl's
    own check (fc-1's u after 15 steps) among them, every layer firing and reset within the
    24 steps (the input layer and fc-2 once, the others twice), each time from a non-zero
    state. Each of the two chip conventions is
    needed: Lava's reset timing or Lava's probe view each leave mismatches, the probe view
    exactly on the spike steps' v. fc-3 is left out (next test)."""
    net = _pilot(tmp_path, "loihi2")
    assert "periodic reset every 17 steps (loihi2 timing of netx reset_interval 16" in capsys.readouterr().out
    frames = np.zeros((PILOT_STEPS, 1) + tuple(net.nodes[net.input_name].shape), dtype=np.int64)
    result = run_reference(net, frames, record=True, probes="loihi2")
    bad = _chip_mismatches(result.trace)
    assert sum(bad.values()) == 0, {k: n for k, n in bad.items() if n}
    compared = sum(_chip(stem if var == "s" else f"{stem}-{var}").size for stem, var in bad)
    assert compared == 9_511_776
    assert np.array_equal(result.trace["layer8"]["u"][14, 0].numpy(), _chip("fc-1-u")[14])  # lava-dl's
    for k, (stem, node) in enumerate(PILOT_LAYERS.items()):
        spikes = int((result.trace[node]["s"] != 0).sum())
        # netx's k-th neuron layer (its flatten is none) starts from zero at steps
        # k + 17·j, so it resets after steps k − 1 + 17·j within the 24
        expected = [t for t in (k - 1, k + 16) if 0 <= t < PILOT_STEPS]
        resets = np.flatnonzero(resets_after(net.nodes[node], 0, PILOT_STEPS)).tolist()
        assert spikes >= 8 and resets == expected, (stem, spikes, resets, expected)
        if stem != "input":   # the state zeroed after each reset step was not zero
            assert all(bool(result.trace[node]["v"][t].any()) for t in resets), stem
    # Lava's conventions instead: its probes (v 0 on a spike step) differ exactly there ...
    lava_view = run_reference(net, frames, record=True).trace
    spike_v = sum(int((lava_view[n]["s"] != 0).sum()) for s, n in PILOT_LAYERS.items() if s != "input")
    assert spike_v == 275_436 and sum(_chip_mismatches(lava_view).values()) == spike_v
    # ... and its reset timing (a period of 16) breaks the traces from the second reset on
    lava_timed = _pilot(tmp_path, "lava")
    late = _chip_mismatches(run_reference(lava_timed, frames, record=True, probes="loihi2").trace)
    assert late["conv-0", "v"] > 60_000 and late["fc-1", "v"] == 50


def test_pilotnet_lif_fc3_chip_files_are_left_out_for_the_measured_reason(tmp_path):
    """fc-3's files are not from the chip run the others record: float64 with 25 steps
    where the other files hold 24, and its u does not follow the chip's own
    fc-2 spikes (which the reference reproduces exactly) through fc-3's weights: with
    ``iDecay`` 4096 the current keeps nothing of the step before, so by hand ``u[t] =
    (W·s_fc2[t − 1]) << 6``; the file breaks that at steps 8, 11, 18, 20 and 22."""
    for stem in ("fc-3-u", "fc-3-v", "fc-3-s"):
        raw = np.load(PILOT / f"{stem}.npy")
        assert raw.shape == (1, 25) and raw.dtype == np.float64
    assert all(np.load(PILOT / f"{s}.npy").shape[-1] == PILOT_STEPS for s in ("fc-2", "fc-2-u", "conv-0-v"))
    net = _pilot(tmp_path, "loihi2")
    synapse = net.nodes["layer10.synapse"]
    assert int(synapse.weight_exp) == 0 and int(net.nodes["layer10"].du) == 4095
    fc2 = _chip("fc-2").astype(np.int64)
    expected = np.zeros((PILOT_STEPS, 1), dtype=np.int64)
    expected[1:] = (fc2[:-1] @ np.asarray(synapse.weight, np.int64).T) << 6
    recorded = _chip("fc-3-u")[:PILOT_STEPS]
    breaks = np.flatnonzero((recorded != expected).any(1)).tolist()
    assert breaks == [8, 11, 18, 20, 22]
    assert (int(recorded[8, 0]), int(expected[8, 0])) == (0, -1536)


def test_chip_convention_options_refuse_what_they_do_not_know(tmp_path, capsys, tinynet):
    from eevact.errors import InputError
    with pytest.raises(InputError, match="probes must be one of lava, loihi2, got 'chip'"):
        run_reference(tinynet, _zeros(tinynet, 2)[:, None], record=True, probes="chip")
    assert main(["import-netx", str(NETX_TESTS / "tiny.net"), "--out", str(tmp_path / "t.h5"),
                 "--reset-timing", "loihi2"]) == 2
    assert capsys.readouterr().err == "eevact: error: --reset-timing needs --reset-interval\n"
    assert not (tmp_path / "t.h5").exists()


def test_pilotnet_lif_spike_input_reproduces_the_chip_traces(capsys):
    """lava-dl's ``test_pilotnet_lif_spike_input`` (on a chip): ``hdf5.Network(network.net,
    num_layers=5, skip_layers=1, reset_interval=16, reset_offset=1)`` fed ``input-s.npy``'s
    spikes straight into conv-0's synapse for 16 steps; it asserts conv-3's ``u`` after them
    equals ``conv-3-u.npy[..., 15]``, the bias-driven chip run's. Here ``read_netx`` with
    those arguments (the skipped input layer takes no reset phase, so conv-0 keeps the bias
    run's schedule) and the reference with the chip's probes reproduce that, and more: every
    ``u``, ``v`` and spike of conv-0 … conv-3 at every one of the 16 steps, each layer firing."""
    net = read_netx(PILOT / "network.net", num_layers=5, skip_layers=1, reset_interval=PILOT_INTERVAL,
                    reset_offset=1, reset_timing="loihi2")
    assert net.metadata["netx"]["layers"] == ["layer1", "layer2", "layer3", "layer4"]
    assert "layer0" not in net.nodes and net.edges[0] == ("input", "layer1.synapse")
    assert net.metadata["netx"]["num_layers"] == 5 and net.metadata["netx"]["skip_layers"] == 1
    spikes = np.load(PILOT / "input-s.npy").transpose(3, 2, 1, 0).astype(np.int64)
    trace = run_reference(net, spikes[:16, None], record=True, probes="loihi2").trace
    assert np.array_equal(trace["layer4"]["u"][15, 0].numpy(), _chip("conv-3-u")[15])  # lava-dl's
    for stem, node in (("conv-0", "layer1"), ("conv-1", "layer2"), ("conv-2", "layer3"), ("conv-3", "layer4")):
        for var in ("u", "v", "s"):
            chip, ours = _chip(stem if var == "s" else f"{stem}-{var}")[:16], trace[node][var][:, 0].numpy()
            if var == "s":
                chip, ours = chip != 0, ours != 0
            assert int((chip != ours).sum()) == 0, (stem, var)
        assert int((trace[node]["s"] != 0).sum()) > 9_000, stem
    for bad, needle in ((["--skip-layers", "2"], "skip_layers 2: eevact skips netx's input layer"),
                        (["--num-layers", "1"], "num_layers must be at least 2")):
        assert main(["import-netx", str(PILOT / "network.net"), "--out", "/nonexistent/x.h5", *bad]) == 2
        assert needle in capsys.readouterr().err


def test_tinynet_chip_test_reproduced_with_the_chip_reset_timing():
    """lava-dl's chip version of test_tinynet (``test_hdf5_nx.py``): ``hdf5.Network(tiny.net,
    num_layers=3, reset_interval=16)`` on a Loihi 2 board, ``16 + len(net)`` steps, the same
    assertion against ``gts/tinynet/output.npy``, met by the reference with the chip's reset
    timing (every 17 steps, measured on the PilotNet chip traces:
    ``test_pilotnet_lif_chip_traces…``). The compared window (steps 2…16) ends before any
    periodic reset can reach the output (the input layer's, after step 15 on Lava or 16 on
    the chip, reaches layer 2 at step 17 at the earliest), so Lava's timing of the same
    arguments meets it too: this test cannot tell the two apart, the PilotNet traces do."""
    gt = _gt("output").reshape(36, 16)
    errors = {}
    for timing in ("loihi2", "lava"):
        net = with_input_bias(read_netx(NETX_TESTS / "tiny.net", num_layers=3, reset_interval=16,
                                        reset_timing=timing), _input_bias())
        steps = 16 + len(net.metadata["netx"]["layers"])
        output = run_reference(net, _zeros(net, steps)[:, None], record=True).trace["layer2"]["s"]
        output = output.reshape(steps, 36).numpy().T
        errors[timing] = int(np.abs(output[:, 2:17] - gt[:, 1:]).sum())
        if timing == "loihi2":
            assert int(output[:, 2:17].sum()) == 92
    assert errors == {"loihi2": 0, "lava": 0}, errors
