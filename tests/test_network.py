"""The two-stream network: shapes, parameter counts, wiring, causality, checkpoint I/O."""
import copy

import pytest
import torch

from eevact.errors import InputError
from eevact.train.network import (CHECKPOINT_FORMAT, PRESETS, NetworkConfig, TwoStreamNet,
                                  count_parameters, load_checkpoint, preset_config, save_checkpoint)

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
    model = TwoStreamNet(PRESETS["tiny"]).eval()
    x = counts(3, 2, 32, 32, seed=1)
    _, inputs = model(x, record=True)
    with torch.no_grad():
        s = model.common(x)
        ven, dor = s, s
        for layer in model.ventral:
            ven = layer(ven)
        for layer in model.dorsal:
            dor = layer(dor)
    manual = torch.cat([ven.reshape(3, 2, -1), dor.reshape(3, 2, -1)], dim=2)
    assert torch.equal(inputs["fusion.linear"], manual)
    # element (c, y, x) of the (8, 4, 4) dorsal output sits after the 48 ventral values
    # at c·H·W + y·W + x
    assert torch.equal(inputs["fusion.linear"][:, :, 48 + 1 * 16 + 2 * 4 + 3], dor[:, :, 1, 2, 3])


def test_single_stream_variant():
    config = PRESETS["tiny"].replace(two_stream=False)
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
    # a low threshold lets an untrained net's activity reach its deep layers within 3 steps
    model = TwoStreamNet(PRESETS["tiny"].replace(theta=0.1)).eval()
    g = torch.Generator().manual_seed(2)
    x = torch.randint(0, 3, (6, 2, 2, 32, 32), generator=g).float()   # dense enough to reach layer 4
    y = x.clone()
    y[3:] = torch.randint(0, 3, (3, 2, 2, 32, 32), generator=g).float()
    with torch.no_grad():
        (vx, ix), (vy, iy) = model(x, record=True), model(y, record=True)
    assert torch.equal(vx[:3], vy[:3])
    for name in ix:
        assert torch.equal(ix[name][:3], iy[name][:3]), name
    # the change does reach the deepest conv layers later on
    assert not torch.equal(ix["ventral.3.conv"][3:], iy["ventral.3.conv"][3:])
    assert not torch.equal(ix["dorsal.3.conv"][3:], iy["dorsal.3.conv"][3:])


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
    config = PRESETS["tiny"].replace(n_classes=4)
    model = TwoStreamNet(config)
    with torch.no_grad():  # non-default BN statistics and decays must survive too
        model.common.bn.running_mean.uniform_(-0.5, 0.5)
        model.common.bn.running_var.uniform_(0.5, 2.0)
        model.fusion.plif.raw_alpha.fill_(0.3)
    model.eval()
    x = counts(5, 2, 32, 32, seed=4)
    with torch.no_grad():
        expected = model(x)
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
