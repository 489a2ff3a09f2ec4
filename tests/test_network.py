"""The two-stream network and its variants: shapes, parameter counts, wiring, causality,
configs, checkpoint I/O."""
import copy
import tomllib
from pathlib import Path

import pytest
import torch

from eevact.errors import InputError
from eevact.train.gated import EGRU, EGU
from eevact.train.network import (CHECKPOINT_FORMAT, FUSION_WIDTHS, PRESETS, NetworkConfig, TwoStreamNet,
                                  count_parameters, load_checkpoint, network_config, preset_config,
                                  save_checkpoint)
from eevact.train.neurons import ADLIF, PLIF

ENCODING = {"sensor_size": [128, 128], "crop_size": [128, 128], "downsample": 4, "bin_us": 2000,
            "max_count": 15}


def counts(t, b, h, w, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 3, (t, b, 2, h, w), generator=g).float() * (torch.rand(t, b, 2, h, w, generator=g) < 0.3)


def test_tiny_preset_output_shape_and_record():
    model = TwoStreamNet(PRESETS["tiny"]).eval()
    v, inputs = model(counts(4, 3, 32, 32), record=True)
    assert v.shape == (4, 3, 10)
    # (C, H, W) each synapse layer receives: strides 2 | 2, 2, 2, 2 | 2, 1, 2, 1
    expected = {
        "common.conv": (2, 32, 32),
        "ventral.0.conv": (8, 16, 16), "ventral.1.conv": (16, 8, 8),
        "ventral.2.conv": (24, 4, 4), "ventral.3.conv": (32, 2, 2),
        "dorsal.0.conv": (8, 16, 16), "dorsal.1.conv": (8, 8, 8),
        "dorsal.2.conv": (12, 8, 8), "dorsal.3.conv": (12, 4, 4),
        "fusion.linear": (48 * 1 * 1 + 8 * 4 * 4,), "readout.linear": (64,),
    }
    assert {k: tuple(x.shape[2:]) for k, x in inputs.items()} == expected
    assert all(x.shape[:2] == (4, 3) for x in inputs.values())
    assert torch.equal(model(counts(4, 3, 32, 32)), v)
    seen = {}
    out = model(counts(4, 3, 32, 32), record=lambda name, x: seen.setdefault(name, x))
    assert torch.equal(out, v)                       # a callable gets each input, v comes alone
    assert list(seen) == list(inputs) and all(torch.equal(seen[k], inputs[k]) for k in inputs)


def test_paper_preset_shape_and_parameter_count():
    config = PRESETS["paper"]
    model = TwoStreamNet(config).eval()
    with torch.no_grad():
        v = model(counts(2, 1, 100, 100))
    assert v.shape == (2, 1, 50)
    # By hand: conv k²·cin·cout, BN 2·c, one decay per PLIF layer; spatial sizes
    # ventral 100→50→25→13→7, dorsal 100→50→50→25→25.
    conv = 9 * (2 * 16 + 16 * 32 + 32 * 64 + 64 * 128 + 128 * 256 + 16 * 16 + 16 * 32 + 32 * 32 + 32 * 16)
    bn = 2 * (16 + 32 + 64 + 128 + 256 + 16 + 32 + 32 + 16)
    fusion_in = 256 * 7 * 7 + 16 * 25 * 25
    dense = fusion_in * 40 + 40 + 40 * 50 + 50
    decays = 9 + 1 + 50
    assert count_parameters(model) == conv + bn + dense + decays == 1_317_798
    assert abs(count_parameters(model) - 1.31e6) / 1.31e6 < 0.15


def test_fusion_input_is_ventral_then_dorsal_flattened_chw():
    # a low threshold and 10 steps: both streams' last layers spike (at θ = 1 and 3 steps the
    # untrained net is silent past its first layer, and the equalities below held on zeros)
    torch.manual_seed(0)
    model = TwoStreamNet(PRESETS["tiny"].replace(theta=0.05)).eval()
    x = counts(10, 2, 32, 32, seed=1)
    _, inputs = model(x, record=True)
    with torch.no_grad():
        s = model.common(x)
        ven, dor = s, s
        for layer in model.ventral:
            ven = layer(ven)
        for layer in model.dorsal:
            dor = layer(dor)
    manual = torch.cat([ven.reshape(10, 2, -1), dor.reshape(10, 2, -1)], dim=2)
    assert torch.equal(inputs["fusion.linear"], manual)
    assert ven.sum() > 0 and dor.sum() > 0 and not torch.equal(ven[:, 0], ven[:, 1])
    # element (c, y, x) of the (8, 4, 4) dorsal output sits after the 48 ventral values
    # at c·H·W + y·W + x
    assert torch.equal(inputs["fusion.linear"][:, :, 48 + 1 * 16 + 2 * 4 + 3], dor[:, :, 1, 2, 3])
    assert dor[:, :, 1, 2, 3].sum() > 0


def test_single_stream_variant():
    config = PRESETS["tiny"].replace(streams=("ventral",))
    model = TwoStreamNet(config).eval()
    assert len(model.dorsal) == 0
    assert model.fusion.linear.in_features == 48 * 1 * 1
    v, inputs = model(counts(3, 2, 32, 32), record=True)
    assert v.shape == (3, 2, 10)
    assert not any(k.startswith("dorsal") for k in inputs)
    two = TwoStreamNet(PRESETS["tiny"])
    # the single stream lacks the dorsal convs, BNs, decays and their fusion columns
    dorsal = 9 * (8 * 8 + 8 * 12 + 12 * 12 + 12 * 8) + 2 * (8 + 12 + 12 + 8) + 4
    assert count_parameters(two) - count_parameters(model) == dorsal + 8 * 4 * 4 * 64


def test_attribute_contract():
    model = TwoStreamNet(PRESETS["tiny"])
    layer = model.ventral[1]
    assert isinstance(layer.conv, torch.nn.Conv2d) and layer.conv.bias is None
    assert layer.conv.padding == (1, 1) and layer.conv.stride == (2, 2)
    assert isinstance(layer.bn, torch.nn.BatchNorm2d)
    assert [m.conv.stride for m in model.dorsal] == [(2, 2), (1, 1), (2, 2), (1, 1)]
    assert model.common.conv.stride == (2, 2)
    assert TwoStreamNet(PRESETS["paper"]).common.conv.stride == (1, 1)
    assert isinstance(model.fusion.linear, torch.nn.Linear) and model.fusion.linear.bias is not None
    assert isinstance(model.readout.linear, torch.nn.Linear)
    assert model.readout.li.raw_alpha.shape == (10,)
    assert model.common.plif.raw_alpha.shape == ()
    assert float(model.common.plif.theta) == 1.0
    assert torch.sigmoid(model.readout.li.raw_alpha).detach() == pytest.approx(torch.full((10,), 0.9))


def test_output_is_causal_in_time():
    # Two inputs that differ from step 3 on: every layer must see the same input, and the
    # readout give the same membrane, at steps 0-2, and see the change later. The weights
    # are seeded: with a low threshold this untrained net's activity reaches every layer,
    # the readout included, within 3 steps, so no equality below is one of all-zero
    # tensors. (Unseeded, about 3 inits in 100 left the 4th conv layers silent for both
    # inputs, and the check that the change reaches them failed; equality at steps 0-2 held
    # exactly for all 100.)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = TwoStreamNet(PRESETS["tiny"].replace(theta=0.1)).eval()
    g = torch.Generator().manual_seed(2)
    x = torch.randint(0, 3, (6, 2, 2, 32, 32), generator=g).float()   # dense enough to reach layer 4
    y = x.clone()
    y[3:] = torch.randint(0, 3, (3, 2, 2, 32, 32), generator=g).float()
    with torch.no_grad():
        (vx, ix), (vy, iy) = model(x, record=True), model(y, record=True)
    assert torch.equal(vx[:3], vy[:3])
    assert not torch.equal(vx[3:], vy[3:])
    assert "ventral.3.conv" in ix and "dorsal.3.conv" in ix and "readout.linear" in ix
    for name in ix:
        assert ix[name][:3].any(), f"{name} receives nothing at steps 0-2: the check is empty"
        assert torch.equal(ix[name][:3], iy[name][:3]), name
        assert not torch.equal(ix[name][3:], iy[name][3:]), f"the change does not reach {name}"


def test_dropout_mask_shared_over_time_and_off_in_eval():
    config = PRESETS["tiny"].replace(dropout=0.5)
    model = TwoStreamNet(config)
    drop = model.common.dropout
    ones = torch.ones(5, 2, 3, 4, 4)
    torch.manual_seed(0)
    out = drop(ones)
    assert set(out.unique().tolist()) == {0.0, 2.0}
    assert torch.equal(out, out[:1].expand_as(out))
    drop.eval()
    assert torch.equal(drop(ones), ones)


def test_config_round_trip_and_validation():
    config = PRESETS["paper"]
    d = config.to_dict()
    assert d["ventral"] == [32, 64, 128, 256] and d["input_size"] == [100, 100]
    assert NetworkConfig.from_dict(d) == config
    assert preset_config("tiny") == PRESETS["tiny"] and preset_config("tiny") is not PRESETS["tiny"]
    with pytest.raises(InputError, match="kernel"):
        NetworkConfig(kernel=4)
    with pytest.raises(InputError, match="dropout"):
        NetworkConfig(dropout=1.0)
    with pytest.raises(InputError, match="ventral"):
        NetworkConfig(ventral=(16, 0))
    with pytest.raises(InputError, match="widths"):
        NetworkConfig.from_dict({"widths": 3})
    with pytest.raises(InputError, match="preset"):
        preset_config("huge")


def test_checkpoint_round_trip_identical_outputs(tmp_path):
    torch.manual_seed(0)
    config = PRESETS["tiny"].replace(n_classes=4, theta=0.05)  # active up to the readout
    model = TwoStreamNet(config)
    with torch.no_grad():  # non-default BN statistics and decays must survive too
        model.common.bn.running_mean.uniform_(-0.5, 0.5)
        model.common.bn.running_var.uniform_(0.5, 2.0)
        model.fusion.plif.raw_alpha.fill_(0.3)
    model.eval()
    x = counts(6, 2, 32, 32, seed=4)
    with torch.no_grad():
        expected, inputs = model(x, record=True)
    # outputs driven by spikes, not by the readout's bias alone: they differ between recordings
    assert inputs["readout.linear"].sum() > 0 and not torch.equal(expected[:, 0], expected[:, 1])
    path = save_checkpoint(tmp_path / "run" / "model.pt", model, config, ["a", "b", "c", "d"],
                           ENCODING, {"seed": 0, "note": "test"})
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == CHECKPOINT_FORMAT
    assert raw["class_names"] == ["a", "b", "c", "d"] and raw["encoding"] == ENCODING
    assert raw["config"] == config.to_dict()
    loaded, checkpoint = load_checkpoint(path)
    assert not loaded.training
    assert checkpoint["metadata"] == {"seed": 0, "note": "test"}
    with torch.no_grad():
        assert torch.equal(loaded(x), expected)
    assert list(tmp_path.joinpath("run").iterdir()) == [path]   # no temp files left


def test_bad_checkpoints_are_input_errors(tmp_path):
    missing = tmp_path / "none.pt"
    with pytest.raises(InputError, match="none.pt"):
        load_checkpoint(missing)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"this is not a checkpoint")
    with pytest.raises(InputError, match="corrupt.pt"):
        load_checkpoint(corrupt)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    with pytest.raises(InputError, match="unknown format"):
        load_checkpoint(foreign)
    config = PRESETS["tiny"]
    model = TwoStreamNet(config)
    path = save_checkpoint(tmp_path / "good.pt", model, config, [str(i) for i in range(10)], ENCODING, {})
    checkpoint = torch.load(path, weights_only=True)
    bad = copy.deepcopy(checkpoint)
    bad["config"]["fusion"] = 32
    torch.save(bad, tmp_path / "mismatch.pt")
    with pytest.raises(InputError, match="mismatch.pt.*do not match"):
        load_checkpoint(tmp_path / "mismatch.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(InputError, match="truncated.pt"):
        load_checkpoint(truncated)


def test_checkpoint_metadata_is_stored_as_plain_types(tmp_path):
    import numpy as np
    from pathlib import Path

    config = PRESETS["tiny"]
    model = TwoStreamNet(config)
    metadata = {"torch": torch.__version__, "n": np.int64(3), "acc": np.float32(0.5), "flag": np.bool_(True),
                "shape": (2, 3), "data": Path("/data/x")}
    path = save_checkpoint(tmp_path / "m.pt", model, config, [str(i) for i in range(10)], ENCODING, metadata)
    stored = torch.load(path, weights_only=True)["metadata"]
    assert stored == {"torch": str(torch.__version__), "n": 3, "acc": 0.5, "flag": True, "shape": [2, 3],
                      "data": "/data/x"}
    assert [type(stored[k]) for k in ("torch", "n", "acc", "flag")] == [str, int, float, bool]
    with pytest.raises(TypeError, match="object"):
        save_checkpoint(tmp_path / "bad.pt", model, config, ["a"], ENCODING, {"x": object()})
    assert not (tmp_path / "bad.pt").exists()


# ---------------------------------------------------------------------------------------
# Variants: neuron (plif | adlif), fusion unit (dense | egu | egru), streams.

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
VARIANTS = [(n, f) for n in ("plif", "adlif") for f in ("dense", "egu", "egru")]
#: Table I "Params (M)" of the six two-path rows.
TABLE_I = {("plif", "dense"): 1.31, ("plif", "egu"): 2.49, ("plif", "egru"): 4.46,
           ("adlif", "dense"): 1.32, ("adlif", "egu"): 2.50, ("adlif", "egru"): 4.47}


def test_paper_variant_parameter_counts_match_table_one():
    # By hand (paper preset, fusion input N = 256·7·7 + 16·25·25 = 22,544):
    # backbone = convs + BNs = 413,888 (see test_paper_preset_shape_and_parameter_count);
    # PLIF: +1 decay per conv layer (9); adLIF: +4 per channel (592 channels: 2,368);
    # readout H·50 + 50 + 50 decays;  dense: N·H + H + neuron params (PLIF 1, adLIF 4H);
    # EGU: N·2H + 2H + H thresholds;  EGRU: N·3H + 3H + H·3H + 3H + H thresholds.
    n, backbone = 22_544, 413_888
    neuron_params = {"plif": 9, "adlif": 4 * 592}

    def by_hand(neuron, fusion_unit):
        h = FUSION_WIDTHS["paper"][fusion_unit]
        fusion = {"dense": n * h + h + (1 if neuron == "plif" else 4 * h),
                  "egu": n * 2 * h + 2 * h + h,
                  "egru": n * 3 * h + 3 * h + h * 3 * h + 3 * h + h}[fusion_unit]
        return backbone + neuron_params[neuron] + fusion + h * 50 + 50 + 50

    counts = {}
    for neuron, fusion_unit in VARIANTS:
        config = network_config("paper", {"neuron": neuron, "fusion_unit": fusion_unit})
        counts[neuron, fusion_unit] = count_parameters(TwoStreamNet(config))
        assert counts[neuron, fusion_unit] == by_hand(neuron, fusion_unit)
    assert counts == {("plif", "dense"): 1_317_798, ("plif", "egu"): 2_490_483, ("plif", "egru"): 4_486_137,
                      ("adlif", "dense"): 1_320_316, ("adlif", "egu"): 2_492_842,
                      ("adlif", "egru"): 4_488_496}
    for key, millions in TABLE_I.items():
        assert abs(counts[key] - millions * 1e6) / (millions * 1e6) < 0.15, key
        assert abs(counts[key] - millions * 1e6) / (millions * 1e6) < 0.01, key     # in fact within 1 %


@pytest.mark.parametrize("neuron,fusion_unit", VARIANTS)
def test_every_tiny_variant_runs_records_and_learns(neuron, fusion_unit, one_thread):
    torch.manual_seed(0)
    config = network_config("tiny", {"neuron": neuron, "fusion_unit": fusion_unit, "n_classes": 2,
                                     "theta": 0.5, "event_theta": 0.05})
    model = TwoStreamNet(config)
    x = counts(6, 4, 32, 32, seed=5)
    labels = torch.tensor([0, 1, 0, 1])
    x[:, 1::2, 0] += 2 * (torch.arange(32) < 16).float()          # class 1: extra events on the left
    v, inputs = model.eval()(x, record=True)
    assert v.shape == (6, 4, 2)
    names = ["common.conv"] + [f"ventral.{i}.conv" for i in range(4)] + [f"dorsal.{i}.conv" for i in range(4)]
    names += ["fusion.linear"] + (["fusion.recurrent"] if fusion_unit == "egru" else []) + ["readout.linear"]
    assert list(inputs) == names
    for name in names:                               # every recorded name is an nn.Conv2d / nn.Linear
        assert isinstance(model.get_submodule(name), (torch.nn.Conv2d, torch.nn.Linear)), name
    assert inputs["readout.linear"].shape == (6, 4, config.fusion)
    if fusion_unit == "egru":
        assert inputs["fusion.recurrent"].shape == (6, 4, config.fusion)
        assert torch.equal(inputs["fusion.recurrent"][0], torch.zeros(4, config.fusion))
        assert torch.equal(inputs["fusion.recurrent"][1:], inputs["readout.linear"][:-1])  # eval: no dropout
    unit = {"plif": PLIF, "adlif": ADLIF}[neuron]
    assert isinstance(model.common.get_submodule(neuron), unit)
    assert isinstance(model.fusion, {"dense": type(model.fusion), "egu": EGU, "egru": EGRU}[fusion_unit])
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(12):
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(model(x).mean(0), labels)
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
        opt.step()
        losses.append(loss.item())
    assert min(losses[-3:]) < losses[0]


def test_single_stream_variants_and_width_scale():
    x = counts(3, 2, 32, 32)
    for stream, other in (("ventral", "dorsal"), ("dorsal", "ventral")):
        config = network_config("tiny", {"streams": [stream], "fusion_unit": "egru"})
        model = TwoStreamNet(config).eval()
        assert len(getattr(model, other)) == 0 and len(getattr(model, stream)) == 4
        _, inputs = model(x, record=True)
        assert not any(k.startswith(other) for k in inputs)
        c, h, w = config.stream_output_shape(getattr(config, stream), getattr(config, f"{stream}_strides"))
        assert model.fusion.linear.in_features == c * h * w
    doubled = network_config("tiny", {"streams": ["ventral"], "width_scale": 2})
    assert (doubled.common, doubled.ventral, doubled.dorsal) == (16, (32, 48, 64, 96), (16, 24, 24, 16))
    assert doubled.fusion == 64 and doubled.streams == ("ventral",)
    assert TwoStreamNet(doubled)(x).shape == (3, 2, 10)
    paper_d = network_config("paper", {"streams": ["dorsal"], "width_scale": 2, "fusion_unit": "egru"})
    assert paper_d.dorsal == (32, 64, 64, 32) and paper_d.common == 32 and paper_d.fusion == 60


def test_network_config_fusion_widths_and_errors():
    assert network_config("paper", {}) == PRESETS["paper"]
    assert network_config("tiny", {}) == preset_config("tiny")
    assert [network_config("paper", {"fusion_unit": f}).fusion for f in ("dense", "egu", "egru")] == [40, 46, 60]
    assert network_config("paper", {"fusion_unit": "egu", "fusion": 12}).fusion == 12   # explicit wins
    assert network_config("tiny", {"two_stream": False}).streams == ("ventral",)
    with pytest.raises(InputError, match="width_scale"):
        network_config("tiny", {"width_scale": 0})
    with pytest.raises(InputError, match="width_scale"):
        network_config("tiny", {"width_scale": 1.5})
    with pytest.raises(InputError, match="unknown field.*colour"):
        network_config("tiny", {"colour": "red"})
    with pytest.raises(InputError, match="preset"):
        network_config("huge", {})
    with pytest.raises(InputError, match="neuron"):
        network_config("tiny", {"neuron": "lif"})
    with pytest.raises(InputError, match="fusion_unit"):
        network_config("tiny", {"fusion_unit": "gru"})
    with pytest.raises(InputError, match="streams"):
        network_config("tiny", {"streams": ["dorsal", "ventral"]})
    with pytest.raises(InputError, match="streams"):
        network_config("tiny", {"streams": "ventral"})
    with pytest.raises(InputError, match="event_theta"):
        network_config("tiny", {"event_theta": 0.0})


def test_legacy_two_stream_field():
    old = PRESETS["tiny"].to_dict()
    del old["streams"], old["neuron"], old["fusion_unit"], old["event_theta"]
    assert NetworkConfig.from_dict({**old, "two_stream": True}) == PRESETS["tiny"]
    single = NetworkConfig.from_dict({**old, "two_stream": False})
    assert single.streams == ("ventral",) and not single.two_stream and PRESETS["tiny"].two_stream
    assert PRESETS["tiny"].replace(two_stream=False) == single
    assert NetworkConfig.from_dict({**old, "two_stream": True, "streams": ["ventral", "dorsal"]}) == PRESETS["tiny"]
    with pytest.raises(InputError, match="two_stream.*contradicts"):
        NetworkConfig.from_dict({**old, "two_stream": False, "streams": ["ventral", "dorsal"]})
    with pytest.raises(InputError, match="two_stream"):
        NetworkConfig.from_dict({**old, "two_stream": "yes"})


def test_old_checkpoint_without_variant_fields_loads_as_plif_dense(tmp_path):
    config = PRESETS["tiny"].replace(n_classes=3, theta=0.05)   # spikes reach the readout
    model = TwoStreamNet(config).eval()
    path = save_checkpoint(tmp_path / "new.pt", model, config, ["a", "b", "c"], ENCODING, {})
    ckpt = torch.load(path, weights_only=True)
    for key in ("streams", "neuron", "fusion_unit", "event_theta"):
        del ckpt["config"][key]
    ckpt["config"]["two_stream"] = True                # as written before the variants existed
    torch.save(ckpt, tmp_path / "old.pt")
    loaded, _ = load_checkpoint(tmp_path / "old.pt")
    assert loaded.config == config and isinstance(loaded.fusion.plif, PLIF)
    x = counts(6, 2, 32, 32, seed=6)
    with torch.no_grad():
        expected, inputs = model(x, record=True)
        assert torch.equal(loaded(x), expected)
    assert inputs["readout.linear"].sum() > 0 and not torch.equal(expected[:, 0], expected[:, 1])


def test_egru_adlif_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    config = network_config("tiny", {"neuron": "adlif", "fusion_unit": "egru", "n_classes": 4, "theta": 0.2,
                                     "event_theta": 0.05, "dropout": 0.0})
    model = TwoStreamNet(config)
    x = counts(20, 2, 32, 32, seed=7)
    with torch.no_grad():                        # non-default values must survive
        for bn in (m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)):
            bn.momentum = 1.0                    # running statistics := this batch's
        model.train()(x)
        model.fusion.theta.uniform_(0.0, 0.1)
        model.common.adlif.a.uniform_(-1, 1)
        model.fusion.recurrent.weight.mul_(3.0)
    model.eval()
    with torch.no_grad():
        expected, inputs = model(x, record=True)
    assert inputs["readout.linear"].abs().sum() > 0              # the EGRU emitted events
    assert not torch.equal(expected[:, 0], expected[:, 1])      # outputs differ between recordings
    path = save_checkpoint(tmp_path / "m.pt", model, config, ["a", "b", "c", "d"], ENCODING, {})
    raw = torch.load(path, weights_only=True)
    assert raw["config"]["fusion_unit"] == "egru" and raw["config"]["neuron"] == "adlif"
    assert raw["config"]["streams"] == ["ventral", "dorsal"]
    assert {"fusion.linear.weight", "fusion.recurrent.weight", "fusion.theta", "common.adlif.beta"} <= set(
        raw["state_dict"])
    loaded, _ = load_checkpoint(path)
    assert isinstance(loaded.fusion, EGRU) and loaded.config == config
    with torch.no_grad():
        assert torch.equal(loaded(x), expected)


def row_files():
    return sorted((CONFIGS / "paper").glob("*.toml")) + sorted((CONFIGS / "arch").glob("*.toml"))


def test_row_config_files_build_with_both_presets():
    rows = {p.name: p for p in row_files()}
    assert sorted(rows) == sorted([
        "01-two-path-plif.toml", "02-two-path-plif-egu.toml", "03-two-path-plif-egru.toml",
        "04-two-path-adlif.toml", "05-two-path-adlif-egu.toml", "06-two-path-adlif-egru.toml",
        "07-plif-egru-tet-mean.toml", "08-plif-egru-tet-last.toml", "09-plif-egru-comb-mean.toml",
        "10-plif-egru-comb-last.toml",
        "single-ventral.toml", "single-dorsal.toml", "single-ventral-d.toml", "single-dorsal-d.toml"])
    expected_rows = {  # file -> (neuron, fusion unit, loss, readout) per Table I
        "01": ("plif", "dense", "cem", "mean"), "02": ("plif", "egu", "cem", "mean"),
        "03": ("plif", "egru", "cem", "mean"), "04": ("adlif", "dense", "cem", "mean"),
        "05": ("adlif", "egu", "cem", "mean"), "06": ("adlif", "egru", "cem", "mean"),
        "07": ("plif", "egru", "tet", "mean"), "08": ("plif", "egru", "tet", "last"),
        "09": ("plif", "egru", "comb", "mean"), "10": ("plif", "egru", "comb", "last")}
    for name, path in rows.items():
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
        assert isinstance(doc["name"], str) and doc["name"], name
        assert set(doc) <= {"name", "preset", "network", "train", "eval", "encoding"}, name
        for preset in ("tiny", "paper"):
            config = network_config(preset, doc["network"])
            assert config.fusion == FUSION_WIDTHS[preset][config.fusion_unit], name
        paper = network_config("paper", doc["network"])
        key = name[:2]
        if key in expected_rows:
            neuron, fusion_unit, loss, readout = expected_rows[key]
            assert (paper.neuron, paper.fusion_unit, doc["train"]["loss"], doc["eval"]["readout"]) == (
                neuron, fusion_unit, loss, readout), name
            assert paper.streams == ("ventral", "dorsal")
            params = count_parameters(TwoStreamNet(paper))
            table = TABLE_I[neuron, fusion_unit]
            assert abs(params - table * 1e6) / (table * 1e6) < 0.15, name
        else:
            stream = "dorsal" if "dorsal" in name else "ventral"
            scale = 2 if name.endswith("-d.toml") else 1
            assert (paper.neuron, paper.fusion_unit, paper.streams) == ("plif", "egru", (stream,)), name
            assert paper.common == 16 * scale and paper.ventral[0] == 32 * scale, name


def test_shipped_tiny_and_paper_configs_are_valid():
    for name, preset in (("tiny.toml", "tiny"), ("paper.toml", "paper")):
        with open(CONFIGS / name, "rb") as fh:
            doc = tomllib.load(fh)
        assert "two_stream" not in doc["network"]
        assert network_config(preset, doc["network"]) == PRESETS[preset]


@pytest.mark.parametrize("overrides", [{}, {"neuron": "adlif"}, {"fusion_unit": "egu"},
                                       {"fusion_unit": "egru"}, {"neuron": "adlif", "fusion_unit": "egu"},
                                       {"neuron": "adlif", "fusion_unit": "egru", "streams": ["dorsal"]},
                                       {"streams": ["ventral"]}, {"streams": ["dorsal"]}])
def test_quantize_maps_every_variant_of_the_model_family(overrides):
    """Every variant the training side builds has an integer mapping (IR valid; the unit
    node types are the expected ones)."""
    from eevact.quantize.convert import quantize_model

    config = network_config("tiny", {"input_size": [8, 8], **overrides})
    model = TwoStreamNet(config).eval()
    encoding = {"sensor_size": [8, 8], "crop_size": [8, 8], "downsample": 1, "bin_us": 2000, "max_count": 3}
    net, _ = quantize_model(model, class_names=[str(i) for i in range(10)], encoding=encoding,
                            dt_us=2000, provenance={})
    kinds = {type(n).__name__ for n in net.nodes.values()}
    assert ("ADLIF" if config.neuron == "adlif" else "LIF") in kinds
    assert {"dense": "LIF" if config.neuron == "plif" else "ADLIF", "egu": "EGU",
            "egru": "EGRU"}[config.fusion_unit] in kinds
    assert bool(net.recurrent_edges) == (config.fusion_unit == "egru")
    assert all(s in {n.split(".")[0] for n in net.nodes} for s in config.streams)


def test_quantize_refuses_a_layer_without_integer_mapping():
    from eevact.quantize.convert import quantize_model

    model = TwoStreamNet(network_config("tiny", {"input_size": [8, 8]})).eval()
    model.fusion.plif = torch.nn.Tanh()  # not a unit the integer side knows
    encoding = {"sensor_size": [8, 8], "crop_size": [8, 8], "downsample": 1, "bin_us": 2000, "max_count": 3}
    with pytest.raises(InputError, match="no integer mapping"):
        quantize_model(model, class_names=[str(i) for i in range(10)], encoding=encoding, dt_us=2000,
                       provenance={})


def test_adlif_order_reaches_every_adlif_layer_and_is_validated():
    net = TwoStreamNet(network_config("tiny", {"neuron": "adlif", "adlif_order": "sparch"}))
    orders = {m.order for m in net.modules() if isinstance(m, ADLIF)}
    assert orders == {"sparch"}
    assert {m.order for m in TwoStreamNet(network_config("tiny", {"neuron": "adlif"})).modules()
            if isinstance(m, ADLIF)} == {"paper"}
    with pytest.raises(InputError, match="adlif_order"):
        network_config("tiny", {"neuron": "adlif", "adlif_order": "soon"})
