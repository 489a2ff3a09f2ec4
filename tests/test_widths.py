"""Narrower integer widths (``eevact.quantize.widths``): the rounding rules by hand, the
quantizer's use of them, and a narrowed network still bit-exact on Lava."""
import json
from pathlib import Path

import numpy as np
import pytest

from eevact.errors import InputError
from eevact.quantize.widths import Widths, decay_mantissa, parse_layer_bits, threshold_mantissa

ROOT = Path(__file__).resolve().parents[1]
#: the trained tiny adLIF + EGU model committed with the integer-tiny results
ADLIF_EGU = next((ROOT / "docs/results/integer-tiny/models").glob("ee77e351*/model.pt"))


def test_decay_mantissa_keeps_the_leading_bits():
    # 1 − α = 0.1: 409.6 → 410 (12 bits); 25.6 → 26 → 26·16 = 416 (8 bits); 6.4 → 6 → 384 (6);
    # 0.4 → 0 (2 bits: the decay is gone)
    assert [int(decay_mantissa(0.1, d)) for d in (12, 8, 6, 2)] == [410, 416, 384, 0]
    # the largest decay stays below unity at every width: 4095 at 12 bits, 3·1024 at 2
    assert [int(decay_mantissa(0.9999, d)) for d in (12, 2)] == [4095, 3072]


def test_threshold_mantissa_shares_the_smallest_exponent():
    # 70000 needs 2^9 at 8 bits (70000/256 = 273.4 > 255; 70000/512 = 136.7 → 137)
    values, k = threshold_mantissa(np.array([1000, 70000]), 8)
    assert k == 9 and values.tolist() == [2 << 9, 137 << 9]
    values, k = threshold_mantissa(np.array([1000, 70000]), None)
    assert k == 0 and values.tolist() == [1000, 70000]


@pytest.mark.parametrize("kwargs, message", [
    ({"decay_bits": 13}, "decay bits must be an integer in 2..12"),
    ({"decay_bits": 1}, "decay bits must be an integer in 2..12"),
    ({"threshold_bits": 18}, "threshold bits must be an integer in 2..17"),
    ({"weight_bits": 9}, "weight bits must be an integer in 2..8"),
    ({"weight_percentile": 0}, "weight percentile must be in (0, 100]"),
    ({"layer_weight_bits": {"fusion": 1}}, "weight bits of layer fusion must be an integer in 2..8"),
])
def test_widths_refuse_what_no_deployment_has(kwargs, message):
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Widths.of(**kwargs)


def test_layer_bits_parse_and_label():
    assert parse_layer_bits("fusion=4, readout=6", "--layer-bits") == {"fusion": 4, "readout": 6}
    for bad in ("fusion", "fusion=x", "=4", "fusion=4,fusion=5"):
        with pytest.raises(InputError, match="--layer-bits"):
            parse_layer_bits(bad, "--layer-bits")
    w = Widths.of(weight_bits=6, decay_bits=8, layer_weight_bits={"readout": 4, "fusion": 3})
    assert w.label() == "6 bits, P100, decays 8, fusion 3, readout 4"
    assert w.weight_bits_of("fusion") == 3 and w.weight_bits_of("common") == 6
    assert Widths.from_dict(w.to_dict()) == w


def test_quantizer_applies_every_width():
    from eevact.quantize.convert import quantize_checkpoint
    from eevact.quantize.ir import ADLIF, EGU, LIReadout

    base, _ = quantize_checkpoint(ADLIF_EGU)
    widths = Widths.of(decay_bits=6, threshold_bits=8, layer_weight_bits={"fusion": 4, "common": 3})
    net, report = quantize_checkpoint(ADLIF_EGU, widths=widths)
    assert report.widths == widths and net.metadata["quantization"]["widths"]["decay_bits"] == 6
    for name, node in net.nodes.items():
        if isinstance(node, ADLIF):
            assert np.all(node.dv % 64 == 0) and np.all(node.dw % 64 == 0)
            assert node.vth <= 255
        if isinstance(node, LIReadout):
            assert np.all(node.dv % 64 == 0)
        if isinstance(node, EGU):
            k = report.layers["fusion"].details["vth_exponent"]
            assert np.all(node.vth % (1 << k) == 0) and np.all(node.vth >> k <= 255)
    # the decays really moved (not all already multiples of 64)
    assert any(np.any(n.dv % 64) for n in base.nodes.values() if isinstance(n, ADLIF))
    # per-layer weight bits: common at 3 bits, fusion at 4, every other layer still 8
    assert np.abs(net.nodes["common.conv"].weight).max() <= 4
    assert np.abs(net.nodes["fusion.dense"].weight).max() <= 8
    assert np.abs(net.nodes["ventral.0.conv"].weight).max() > 64
    with pytest.raises(InputError, match="no layer named fusio .*layers: common, ventral.0"):
        quantize_checkpoint(ADLIF_EGU, widths=Widths.of(layer_weight_bits={"fusio": 4}))


@pytest.fixture(scope="module")
def benchmark(tmp_path_factory):
    """The synthetic benchmark (seed 0) the committed tiny models were trained on."""
    from eevact.eventdata.synth import generate
    return generate(tmp_path_factory.mktemp("synth") / "data", seed=0)


def test_narrowed_network_is_bit_exact_on_lava_with_every_node_active(benchmark, tmp_path,
                                                                      single_threaded):
    from eevact.cli import export_lava_main, main

    data = benchmark
    assert export_lava_main([str(ADLIF_EGU), "--out", str(tmp_path / "net.h5"), "--decay-bits", "6",
                             "--threshold-bits", "8", "--layer-bits", "fusion=4,readout=5"]) == 0
    code = main(["verify", str(tmp_path / "net.h5"), "--data", str(data), "--samples", "1",
                 "--steps", "400", "--json", str(tmp_path / "verify.json"), "--fast"])
    report = json.loads((tmp_path / "verify.json").read_text())
    assert code == 0 and report["bit_exact"] and report["mismatches"] == 0
    assert report["silent_nodes"] == [] and report["values_compared"] > 1_000_000
    assert report["activity"]["fusion.egu"]["events"] > 0


def _observed_saturations(model, widths, data, steps):
    """The observer's counts on the first test recording's first ``steps`` steps (what
    ``verify --samples 1 --steps steps`` runs)."""
    from torch.utils.data import DataLoader

    from eevact.eventdata.dataset import collate_padded
    from eevact.quantize.convert import quantize_checkpoint
    from eevact.sim.evaluate_cli import open_test_split
    from eevact.sim.observe import Observer
    from eevact.sim.reference import run_reference

    net, _ = quantize_checkpoint(model, widths=widths)
    frames, _, lengths = next(iter(DataLoader(open_test_split(net, data), batch_size=1,
                                              collate_fn=collate_padded)))
    observer = Observer(net, lengths.clamp(max=steps))
    run_reference(net, frames[:steps], observe=observer)
    return net, observer.result()


@pytest.mark.parametrize("variant, key, steps", [("plif", "e8d0f976", 200),
                                                 ("adlif+egu", "ee77e351", 400)])
def test_narrow_states_saturate_and_stay_bit_exact_on_lava(variant, key, steps, benchmark,
                                                          tmp_path, single_threaded):
    """16-bit states (no Loihi 2 setting: the report's what-if) on Lava, the stock LIF model at
    that width and our units', against the reference, in a window where the states do
    saturate and the LIF current does wrap (counted by the observer, so the clip and the
    wrap are what is compared; the adLIF's ``w`` and the EGU's ``c`` first clip after 300
    steps, the PLIF's clips and wraps number hundreds by step 200)."""
    from eevact.cli import export_lava_main, main

    model = next((ROOT / "docs/results/integer-tiny/models").glob(f"{key}*/model.pt"))
    data = benchmark
    net, counts = _observed_saturations(model, Widths.of(state_bits=16), data, steps)
    assert all(int(n.state_bits) == 16 for n in net.nodes.values() if hasattr(n, "state_bits"))
    assert counts["readout.li"]["v_saturations"] > 0
    if variant == "plif":
        assert counts["common.lif"]["u_wraps"] > 0 and counts["fusion.lif"]["v_saturations"] > 0
    else:
        assert counts["common.adlif"]["v_saturations"] > 0
        assert counts["common.adlif"]["w_saturations"] > 0
        assert counts["fusion.egu"]["c_saturations"] > 0
    assert export_lava_main([str(model), "--out", str(tmp_path / "net.h5"), "--state-bits", "16"]) == 0
    code = main(["verify", str(tmp_path / "net.h5"), "--data", str(data), "--samples", "1",
                 "--steps", str(steps), "--json", str(tmp_path / "verify.json"), "--fast"])
    report = json.loads((tmp_path / "verify.json").read_text())
    assert code == 0 and report["bit_exact"] and report["mismatches"] == 0
    assert report["silent_nodes"] == [] and report["values_compared"] > 1_000_000
