"""The observer's counts (``eevact.sim.observe``) on a network small enough to work out by hand."""
import numpy as np
import torch

from eevact.quantize.ir import Dense, Flatten, Input, IntNetwork, LIF, LIReadout
from eevact.sim.observe import Observer
from eevact.sim.reference import run_reference


def hand_network() -> IntNetwork:
    """255 events per step into two LIF neurons (no decay, no bias, threshold 131071 << 6):

    * neuron 0: a = 16·255·8 = 32640, u = a << 6 = 2088960: v reaches 4·2088960 = 8355840
      (below vth << 6 = 8388544), the fifth input clips it to 2²³ − 1, which fires: one
      saturation and one spike every fifth input step, never a wrap;
    * neuron 1: a = 127·255·8 = 259080, a << 6 = 16581120 > 2²³: Lava wraps u to
      16581120 − 2²⁴ = −196096 at every input step; v = −196096·k clips from k = 43 on
      (42·196096 = 8236032, 43·196096 = 8432128 > 2²³ − 1).

    The readout's class 0 has bias 838860 and no decay, and receives neuron 0's spike of t = 5
    at t = 6 (127 << 6 = 8128): v = 10·838860 + 8128 = 8396728 passes 2²³ − 1 at t = 9 and
    stays clipped (8388600 alone would not); class 1 has neither bias nor input.
    """
    nodes = {
        "input": Input(shape=(1, 1, 1), max_count=255),
        "flat": Flatten(in_shape=(1, 1, 1)),
        "dense": Dense(weight=np.array([[16], [127]]), weight_exp=3, num_message_bits=8),
        "lif": LIF(shape=(2,), du=4095, dv=0, vth=131071, bias_mant=np.zeros(2, np.int64)),
        "ro.dense": Dense(weight=np.array([[127, 0], [0, 127]]), weight_exp=0),
        "ro": LIReadout(n_classes=2, dv=np.zeros(2, np.int64), bias=np.array([838860, 0]),
                        vth_early=0, vth_mean=0, early_on=0, mean_on=0),
    }
    edges = [("input", "flat"), ("flat", "dense"), ("dense", "lif"), ("lif", "ro.dense"),
             ("ro.dense", "ro")]
    return IntNetwork(nodes=nodes, edges=edges, dt_us=1000, class_names=["a", "b"])


def test_counts_match_the_hand_worked_run():
    net = hand_network()
    frames = torch.full((50, 2, 1, 1, 1), 255, dtype=torch.int64)
    lengths = torch.tensor([50, 30])          # the second recording ends at step 30
    observer = Observer(net, lengths)
    result = run_reference(net, frames, observe=observer, chunk_steps=7)   # chunks cross steps
    counts = observer.result()
    # input steps t = 1..49 (the Dense delays by one step); recording 2 up to t = 29
    # neuron 0 saturates at t = 5, 10, …, 45 (9) and 5..25 (5); neuron 1 from t = 43 (7), never in 30
    assert counts["lif"]["v_saturations"] == 9 + 7 + 5
    assert counts["lif"]["u_wraps"] == 49 + 29
    assert counts["lif"]["events"] == 9 + 5 and counts["lif"]["steps"] == 2 * (50 + 30)
    assert counts["lif"]["rate"] == 14 / 160
    # readout class 0 clipped at t = 9..49 and 9..29
    assert counts["ro"]["v_saturations"] == 41 + 21
    # SynOps: one input pixel meets 2 weights per valid step; each spike meets 1 weight
    assert counts["dense"]["synops"] == 2 * (50 + 30) and counts["dense"]["wraps"] is None
    assert counts["ro.dense"]["synops"] == 9 + 5
    assert counts["input"]["events"] == 80
    # the observed run is the plain run: observing changes no value
    plain = run_reference(net, frames)
    assert torch.equal(result.readout["S"], plain.readout["S"])
    # and the trace shows the same spikes the observer counted
    trace = run_reference(net, frames, record=True).trace["lif"]["s"]
    valid = torch.arange(50)[:, None] < lengths[None, :]
    assert int((trace.bool() & valid[..., None]).sum()) == 14


def _one_unit_network(dense: Dense, unit, readout_bits: int) -> IntNetwork:
    nodes = {"input": Input(shape=(1, 1, 1), max_count=255), "flat": Flatten(in_shape=(1, 1, 1)),
             "dense": dense, "unit": unit,
             "ro.dense": Dense(weight=np.zeros((2, 1), np.int64), num_message_bits=readout_bits),
             "ro": LIReadout(n_classes=2, dv=np.zeros(2, np.int64), bias=np.zeros(2, np.int64),
                             vth_early=0, vth_mean=0, early_on=0, mean_on=0)}
    edges = [("input", "flat"), ("flat", "dense"), ("dense", "unit"), ("unit", "ro.dense"),
             ("ro.dense", "ro")]
    return IntNetwork(nodes=nodes, edges=edges, dt_us=1000, class_names=["a", "b"])


def _observe(net):
    frames = torch.full((50, 2, 1, 1, 1), 255, dtype=torch.int64)
    observer = Observer(net, torch.tensor([50, 30]))
    run_reference(net, frames, observe=observer, chunk_steps=7)
    return observer.result()["unit"]


def test_adlif_counts_by_hand():
    """v̂ as neuron 0 above (no decay: saturates and fires at every fifth input step); each
    spike adds kb = 2²² to w, which never decays: w passes 2²³ − 1 at the second spike
    (t = 10) and at every spike after it."""
    from eevact.quantize.ir import ADLIF

    zero = np.zeros(1, np.int64)
    unit = ADLIF(shape=(1,), dv=zero, dw=zero, ka=zero, kb=np.array([1 << 22]), bias=zero,
                 vth=131071)
    counts = _observe(_one_unit_network(Dense(weight=np.array([[16]]), weight_exp=3,
                                              num_message_bits=8), unit, 0))
    assert counts["v_saturations"] == 9 + 5 and counts["events"] == 9 + 5
    assert counts["w_saturations"] == 8 + 4            # t = 10, 15, …, 45 and 10..25


def test_egu_counts_by_hand():
    """Gate 0 everywhere (c' = z − e), z = 127·255·8 << 6 = 16581120 from t = 1: c' clips to
    2²³ − 1 and fires (vth = 2²³ − 1) at t = 1, then 16581120 − 8388607 = 8192513 does not
    clip or fire at t = 2, and so on: a saturation and an event at every odd step."""
    from eevact.quantize.ir import EGU

    unit = EGU(1, gate_lo=0, gate_shift=0, gate_table=np.array([0, 0]), bias_u=np.zeros(1, np.int64),
               bias_z=np.zeros(1, np.int64), vth=np.array([(1 << 23) - 1]))
    counts = _observe(_one_unit_network(Dense(weight=np.array([[0], [127]]), weight_exp=3,
                                              num_message_bits=8), unit, 24))
    assert counts["c_saturations"] == 25 + 15 and counts["events"] == 25 + 15


def test_a_periodic_reset_starts_the_next_step_from_zero():
    """A LIF's periodic reset (``reset_interval``) leaves the trace before it, so the
    observer must recompute the step after it from 0. Neuron 0 of ``hand_network`` gains
    2088960 per input step (inputs from t = 1 on) and clips at its fifth; reset every 4
    steps it integrates at most 4 inputs (8355840, below 2²³ − 1) and never clips, and
    neuron 1's wrapped current never reaches its clip (43 inputs): no saturation, whichever
    the phase (offset 3: after t = 3, 7, …; offset 0: after t = 0, 4, …), though the
    recorded 8355840 plus the next input would look like one. Without the reset the hand
    run's counts come back."""
    net = hand_network()
    frames = torch.full((50, 1, 1, 1, 1), 255, dtype=torch.int64)
    for offset in (3, 0):
        net.nodes["lif"].reset_interval, net.nodes["lif"].reset_offset = 4, offset
        observer = Observer(net, torch.tensor([50]))
        trace = run_reference(net, frames, observe=observer, chunk_steps=3, record=True).trace
        counts = observer.result()
        assert int(trace["lif"]["v"][:, 0, 0].max()) == 8355840, offset
        assert counts["lif"]["v_saturations"] == 0, offset
        assert counts["lif"]["events"] == 0 and counts["lif"]["u_wraps"] == 49
    net.nodes["lif"].reset_interval = net.nodes["lif"].reset_offset = 0
    observer = Observer(net, torch.tensor([50]))
    run_reference(net, frames, observe=observer, chunk_steps=3)
    assert observer.result()["lif"]["v_saturations"] == 9 + 7   # the hand run's, without reset


def test_a_unit_without_saturations_says_why_and_the_report_prints_it():
    """The sigma-delta neurons clip nothing (Lava's models are unsaturated int32): their
    counts carry the rule's ``unobserved`` reason instead of saturation counts, with their
    events still counted, and the report's "Observed" section names them with the reason."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_netx_sdnn import HAND_X, _hand_net

    from eevact.analysis.report_render import _observed_table, _unobserved_text
    from eevact.sim.rules.sdnn import UNOBSERVED

    net = _hand_net()
    observer = Observer(net, torch.tensor([7]))
    run_reference(net, np.array(HAND_X).reshape(7, 1, 2, 1, 1), observe=observer)
    result = observer.result()
    for name in ("delta", "sd", "sigma"):
        assert result[name]["unobserved"] == UNOBSERVED
        assert not any(k.endswith("_saturations") for k in result[name])
    assert result["sd"]["events"] == 4          # (3, 2), (0, −2), (−3, 0): worked in the SDNN test
    assert "v_saturations" in result["out"] and "unobserved" not in result["out"]
    assert _unobserved_text(result) == (
        f"Saturations not counted (–): `delta`, `sd`, `sigma`: {UNOBSERVED}.")
    rows = {r[0]: r for r in _observed_table({"observed": result}, None)[1]}
    assert rows["`sd`"][2] == "–" and rows["`out`"][2] != "–"
    assert _unobserved_text(hand_network_counts()) is None


def hand_network_counts() -> dict:
    """The LIF hand network's counts: every unit there counts its saturations."""
    net = hand_network()
    observer = Observer(net, torch.tensor([3]))
    run_reference(net, np.full((3, 1, 1, 1, 1), 255), observe=observer)
    return observer.result()
