"""Training: CEM loss by hand, a real (tiny) end-to-end run on the synthetic benchmark,
determinism (also across DataLoader worker counts), resume, TET/Comb runs, encoding
overrides, restored global state, learning on a separable batch, configs and the CLI."""
import hashlib
import json
import math
from pathlib import Path

import pytest
import torch

from eevact.cli import main
from eevact.errors import InputError
from eevact.train.network import PRESETS, NetworkConfig, TwoStreamNet, count_parameters, load_checkpoint
from eevact.eventdata.synth import CLASS_NAMES, generate
from eevact.train.training import (TRAIN_PRESETS, calibrate_fusion, cem_loss, load_train_config,
                                   mean_membrane, train_model)

REPO = Path(__file__).resolve().parents[1]
#: A network small enough for 16×16 frames and 50-step crops to train in a second or two.
SMALL = {"common": 2, "ventral": [4, 4, 6, 6], "dorsal": [2, 3, 3, 2], "fusion": 16}
FAST = {"epochs": 1, "batch_size": 8, "crop_ms": 100, "network": SMALL, "progress": False, "threads": 1}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    # 12 classes × 3 subjects × 1 repeat; subject s02 is the test split: 24 train, 12 test
    return generate(tmp_path_factory.mktemp("synth") / "data", seed=3, n_subjects=3, test_subjects=1,
                    repeats=1, duration_us=(200_000, 260_000), frame_size=16)


def test_cem_loss_by_hand():
    v = torch.tensor([[[1.0, 0.0]], [[3.0, 1.0]], [[100.0, -100.0]]])    # (T=3, B=1, n=2)
    lengths = torch.tensor([2])                                          # step 2 is padding
    assert mean_membrane(v, lengths).tolist() == [[2.0, 0.5]]
    # CE of logits (2, 0.5) for label 1: −log(e^0.5 / (e^2 + e^0.5))
    expected = -math.log(math.exp(0.5) / (math.exp(2.0) + math.exp(0.5)))
    assert cem_loss(v, torch.tensor([1]), lengths).item() == pytest.approx(expected)


def test_one_epoch_end_to_end_writes_loadable_model(data, tmp_path):
    threads, rng = torch.get_num_threads(), torch.random.get_rng_state()
    deterministic = torch.are_deterministic_algorithms_enabled()
    path = train_model(data, out_dir=tmp_path / "run", seed=5, **FAST)
    # the caller's torch settings and global RNG are untouched
    assert torch.get_num_threads() == threads
    assert torch.are_deterministic_algorithms_enabled() == deterministic
    assert torch.equal(torch.random.get_rng_state(), rng)

    assert path == tmp_path / "run" / "model.pt"
    model, checkpoint = load_checkpoint(path)
    assert checkpoint["class_names"] == list(CLASS_NAMES)
    assert checkpoint["config"]["input_size"] == [16, 16] and checkpoint["config"]["n_classes"] == 12
    assert checkpoint["config"]["ventral"] == SMALL["ventral"]
    assert checkpoint["encoding"] == json.loads((data / "dataset.json").read_text())["encoding"]
    meta = checkpoint["metadata"]
    assert meta["seed"] == 5 and meta["epochs"] == 1 and meta["train_samples"] == 24
    assert meta["parameters"] == count_parameters(model)
    digest = hashlib.sha256(b"index.csv" + (data / "index.csv").read_bytes()
                            + b"dataset.json" + (data / "dataset.json").read_bytes()).hexdigest()
    assert meta["dataset_sha256"] == digest
    log = json.loads((tmp_path / "run" / "train_log.json").read_text())
    assert [e["epoch"] for e in log] == [1]
    assert meta["final_train_acc"] == log[0]["train_acc"] and 0 <= log[0]["train_acc"] <= 1
    assert math.isfinite(log[0]["loss"])
    assert {"loss", "train_acc", "lr", "seconds", "samples", "samples_per_s", "samples_per_rank"} <= set(log[0])
    assert log[0]["samples"] == 24 and log[0]["samples_per_rank"] == [24] and "cem" not in log[0]
    assert meta["loss"] == "cem" and meta["tet_every"] is None and meta["world_size"] == 1
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["model.pt", "train_log.json",
                                                                   "train_state.pt"]
    with torch.no_grad():
        assert model(torch.zeros(3, 1, 2, 16, 16)).shape == (3, 1, 12)


def test_same_seed_same_weights_other_seed_other_weights(data, tmp_path):
    a = torch.load(train_model(data, out_dir=tmp_path / "a", seed=1, **FAST), weights_only=True)
    b = torch.load(train_model(data, out_dir=tmp_path / "b", seed=1, **FAST), weights_only=True)
    c = torch.load(train_model(data, out_dir=tmp_path / "c", seed=2, **FAST), weights_only=True)
    assert a["state_dict"].keys() == b["state_dict"].keys()
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    assert not torch.equal(a["state_dict"]["fusion.linear.weight"], c["state_dict"]["fusion.linear.weight"])


def same_weights(a: Path, b: Path) -> bool:
    sa = torch.load(a, weights_only=True)["state_dict"]
    sb = torch.load(b, weights_only=True)["state_dict"]
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_worker_count_does_not_change_the_model(data, tmp_path):
    two = {**FAST, "epochs": 2}
    a = train_model(data, out_dir=tmp_path / "w0", seed=3, workers=0, **two)
    b = train_model(data, out_dir=tmp_path / "w2", seed=3, workers=2, **two)
    assert same_weights(a, b)
    la, lb = (json.loads((p.parent / "train_log.json").read_text()) for p in (a, b))
    assert [e["loss"] for e in la] == [e["loss"] for e in lb]


class Interrupt(Exception):
    pass


def test_resume_is_bit_identical_to_a_straight_run(data, tmp_path):
    two = {**FAST, "epochs": 2, "loss": "comb", "tet_every": 5}
    straight = train_model(data, out_dir=tmp_path / "straight", seed=7, **two)

    def stop_after_first_epoch(msg):
        if msg.startswith("epoch 1/2"):
            raise Interrupt(msg)

    with pytest.raises(Interrupt):
        train_model(data, out_dir=tmp_path / "cut", seed=7, log=stop_after_first_epoch, **two)
    assert not (tmp_path / "cut" / "model.pt").exists()
    assert [e["epoch"] for e in json.loads((tmp_path / "cut" / "train_log.json").read_text())] == [1]
    messages = []
    resumed = train_model(data, out_dir=tmp_path / "cut", seed=7, resume=True, log=messages.append, **two)
    assert any("resuming" in m and "after epoch 1/2" in m for m in messages)
    assert same_weights(straight, resumed)
    log_a = json.loads((tmp_path / "straight" / "train_log.json").read_text())
    log_b = json.loads((tmp_path / "cut" / "train_log.json").read_text())
    assert [e["epoch"] for e in log_b] == [1, 2]
    assert [(e["loss"], e["cem"], e["tet"]) for e in log_a] == [(e["loss"], e["cem"], e["tet"]) for e in log_b]
    assert all(e["loss"] == pytest.approx(e["cem"] + e["tet"]) for e in log_a)

    # resuming with a different setting names it; nothing is overwritten
    before = (tmp_path / "cut" / "model.pt").read_bytes()
    with pytest.raises(InputError, match="loss was 'comb', now 'cem'"):
        train_model(data, out_dir=tmp_path / "cut", seed=7, resume=True, **{**two, "loss": "cem"})
    with pytest.raises(InputError, match="network was"):
        train_model(data, out_dir=tmp_path / "cut", seed=7, resume=True,
                    **{**two, "network": {**SMALL, "fusion": 12}})
    with pytest.raises(InputError, match="seed was 7, now 8"):
        train_model(data, out_dir=tmp_path / "cut", seed=8, resume=True, **two)
    assert (tmp_path / "cut" / "model.pt").read_bytes() == before
    # a finished run resumes to the same model; no state at all starts afresh
    again = train_model(data, out_dir=tmp_path / "cut", seed=7, resume=True, **two)
    assert same_weights(straight, again)
    fresh = train_model(data, out_dir=tmp_path / "fresh", seed=7, resume=True, **two)
    assert same_weights(straight, fresh)


def test_tet_loss_and_encoding_override(data, tmp_path):
    path = train_model(data, out_dir=tmp_path / "tet", seed=1, loss="tet", tet_every=4,
                       encoding={"bin_us": 4000}, device="auto", **FAST)
    _, checkpoint = load_checkpoint(path)
    base = json.loads((data / "dataset.json").read_text())["encoding"]
    assert checkpoint["encoding"] == {**base, "bin_us": 4000}
    meta = checkpoint["metadata"]
    assert meta["loss"] == "tet" and meta["tet_every"] == 4
    assert meta["device"] == ("cuda:0" if torch.cuda.is_available() else "cpu")
    log = json.loads((tmp_path / "tet" / "train_log.json").read_text())
    assert math.isfinite(log[0]["loss"]) and "tet" not in log[0]
    with pytest.raises(InputError, match="sensor_size"):
        train_model(data, out_dir=tmp_path / "x", encoding={"sensor_size": [8, 8]}, **FAST)
    with pytest.raises(InputError, match="bin_us"):
        train_model(data, out_dir=tmp_path / "x", encoding={"bin_us": 0}, **FAST)
    with pytest.raises(InputError, match="loss"):
        train_model(data, out_dir=tmp_path / "x", loss="mse", **FAST)
    with pytest.raises(InputError, match="workers"):
        train_model(data, out_dir=tmp_path / "x", workers=-1, **FAST)
    with pytest.raises(InputError, match="device"):
        train_model(data, out_dir=tmp_path / "x", device="tpu", **FAST)
    with pytest.raises(InputError, match="format"):
        train_model(data, out_dir=tmp_path / "x", data_format="zip", **FAST)
    assert not (tmp_path / "x").exists()


def test_loss_falls_on_a_trivially_separable_batch(one_thread):
    # class 0: events in the left half of the frame, class 1: in the right half
    torch.manual_seed(0)
    t, b = 30, 8
    frames = torch.zeros(t, b, 2, 16, 16)
    labels = torch.tensor([0, 1] * (b // 2))
    on = torch.rand(t, b, 16, 8) < 0.15
    for i in range(b):
        half = slice(0, 8) if labels[i] == 0 else slice(8, 16)
        frames[:, i, 1, :, half] = on[:, i].float() * 2
    lengths = torch.full((b,), t)
    config = PRESETS["tiny"].replace(n_classes=2, input_size=(16, 16), dropout=0.0, **SMALL)
    model = TwoStreamNet(config)
    factor = calibrate_fusion(model, frames, lengths)
    assert factor > 1      # default init leaves the fusion layer far below threshold
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-2)
    losses = []
    for _ in range(30):
        v = model(frames)
        loss = cem_loss(v, labels, lengths)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[0] == pytest.approx(math.log(2), abs=0.05)     # starts at chance
    assert losses[-1] < 0.1 * losses[0]
    with torch.no_grad():
        assert torch.equal(mean_membrane(model(frames), lengths).argmax(dim=1), labels)


def test_calibration_sets_fusion_current_scale():
    torch.manual_seed(1)
    config = PRESETS["tiny"].replace(n_classes=3, input_size=(16, 16), theta=0.5, dropout=0.0, **SMALL)
    model = TwoStreamNet(config)
    frames = (torch.rand(20, 4, 2, 16, 16) < 0.2).float() * 3
    lengths = torch.tensor([20, 20, 15, 10])
    bn_before = model.common.bn.running_mean.clone()
    weight_before = model.fusion.linear.weight.clone()
    factor = calibrate_fusion(model, frames, lengths, target=2.0)
    assert torch.equal(model.common.bn.running_mean, bn_before)
    assert torch.allclose(model.fusion.linear.weight, factor * weight_before)
    model.train()    # calibration saw batch statistics; without dropout that is reproducible
    with torch.no_grad():
        _, inputs = model(frames, record=True)
        drive = inputs["fusion.linear"] @ model.fusion.linear.weight.T
    valid = torch.cat([drive[: int(n), i] for i, n in enumerate(lengths)])
    assert valid.std().item() == pytest.approx(2.0 * 0.5, rel=1e-4)


def test_presets_configs_match_code():
    for name in ("tiny", "paper"):
        cfg = load_train_config(REPO / "configs" / f"{name}.toml")
        assert cfg["preset"] == name
        # the file on top of the field defaults gives the preset (the data decides the derived fields)
        derived = {"n_classes", "input_size", "in_channels"}
        spelled = NetworkConfig().replace(**cfg["network"]).to_dict()
        preset = PRESETS[name].to_dict()
        assert {k: v for k, v in spelled.items() if k not in derived} == \
            {k: v for k, v in preset.items() if k not in derived}
        assert not derived & set(cfg["network"])
        assert cfg["train"] == TRAIN_PRESETS[name]


def test_full_run_config_layout(tmp_path):
    path = tmp_path / "row.toml"
    path.write_text('name = "Two-Path PLIF + EGRU"\n[network]\nfusion = 12\n[train]\nloss = "comb"\n'
                    'tet_every = 5\nworkers = 2\n[eval]\nreadout = "last"\n[encoding]\nbin_us = 1000\n')
    assert load_train_config(path) == {"name": "Two-Path PLIF + EGRU", "preset": None, "network": {"fusion": 12},
                                       "train": {"loss": "comb", "tet_every": 5, "workers": 2},
                                       "eval": {"readout": "last"}, "encoding": {"bin_us": 1000},
                                       "streams": {}}
    for text, match in (("[streams]\nwindow_ms = 3\n", "window_ms"), ("[eval]\nthreshold = 1\n", "threshold"), ("[eval]\nreadout = \"max\"\n", "max"),
                        ("[encoding]\nsensor_size = [1, 1]\n", "sensor_size"),
                        ("[train]\nloss = \"mse\"\n", "mse"), ("name = 3\n", "name"), ("seed = 3\n", "seed")):
        path.write_text(text)
        with pytest.raises(InputError, match=match):
            load_train_config(path)


def test_bad_config_files(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_train_config(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[network\ncommon = 3\n")
    with pytest.raises(InputError, match="bad.toml"):
        load_train_config(bad)
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[train]\nepochs = 2\nmomentum = 0.9\n")
    with pytest.raises(InputError, match="momentum"):
        load_train_config(unknown)


def test_bad_arguments_are_input_errors(data, tmp_path):
    with pytest.raises(InputError, match="preset"):
        train_model(data, out_dir=tmp_path, preset="huge")
    with pytest.raises(InputError, match="epochs"):
        train_model(data, out_dir=tmp_path, epochs=0)
    with pytest.raises(InputError, match="input_size"):
        train_model(data, out_dir=tmp_path, network={"input_size": [32, 32]})
    with pytest.raises(InputError, match="kernel"):
        train_model(data, out_dir=tmp_path, network={"kernel": 2})
    assert not any(tmp_path.iterdir())


def test_cli_train(data, tmp_path, capsys):
    config = tmp_path / "small.toml"
    config.write_text('preset = "tiny"\n[network]\n' + "".join(f"{k} = {json.dumps(v)}\n" for k, v in SMALL.items())
                      + "[train]\nepochs = 1\nbatch_size = 8\n")
    out = tmp_path / "run"
    assert main(["train", "--data", str(data), "--out", str(out), "--config", str(config),
                 "--crop-ms", "100", "--seed", "4", "--threads", "1", "--quiet"]) == 0
    assert capsys.readouterr().out.strip() == str(out / "model.pt")
    _, checkpoint = load_checkpoint(out / "model.pt")
    assert checkpoint["metadata"]["seed"] == 4 and checkpoint["metadata"]["crop_ms"] == 100
    assert checkpoint["config"]["fusion"] == SMALL["fusion"]

    # the new flags reach train_model: loss, TET interval, time bin, workers, resume
    assert main(["train", "--data", str(data), "--out", str(out), "--config", str(config), "--crop-ms", "100",
                 "--seed", "4", "--loss", "comb", "--tet-every", "5", "--bin-ms", "4", "--workers", "0",
                 "--device", "cpu", "--threads", "1", "--quiet"]) == 0
    _, checkpoint = load_checkpoint(out / "model.pt")
    assert checkpoint["metadata"]["loss"] == "comb" and checkpoint["metadata"]["tet_every"] == 5
    assert checkpoint["encoding"]["bin_us"] == 4000
    capsys.readouterr()
    assert main(["train", "--data", str(data), "--out", str(out), "--config", str(config), "--crop-ms", "100",
                 "--seed", "4", "--loss", "cem", "--bin-ms", "4", "--resume", "--quiet"]) == 2
    assert "loss was 'comb', now 'cem'" in capsys.readouterr().err
    assert main(["train", "--data", str(data), "--out", str(out), "--bin-ms", "0.0005", "--quiet"]) == 2
    assert "bin-ms" in capsys.readouterr().err

    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r2"), "--quiet"]) == 2
    assert "missing" in capsys.readouterr().err
    assert not (tmp_path / "r2").exists()


def test_module_entry_point_shares_the_train_flags():
    import argparse

    from eevact.cli import build_parser
    from eevact.train.cli import build_parser as module_parser

    def flags(parser):
        return sorted(s for a in parser._actions for s in a.option_strings)

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert flags(module_parser()) == flags(sub.choices["train"])
    assert {"--loss", "--tet-every", "--format", "--workers", "--resume", "--bin-ms"} <= set(flags(module_parser()))
    assert module_parser().parse_args(["--data", "d", "--out", "o"]).device == "auto"


def test_a_step_with_a_non_finite_gradient_is_skipped_not_applied():
    from eevact.train.training import clipped_step
    layer = torch.nn.Linear(3, 2)
    optimizer = torch.optim.Adam(layer.parameters(), lr=0.1)
    before = [p.detach().clone() for p in layer.parameters()]
    layer(torch.ones(1, 3)).sum().backward()
    layer.weight.grad[0, 0] = float("inf")
    assert clipped_step(layer.parameters(), optimizer) is False
    assert all(torch.equal(p, b) for p, b in zip(layer.parameters(), before))
    assert all(p.grad is None for p in layer.parameters())
    # a finite gradient is clipped to norm 1 and applied: Adam's first step moves every
    # weight with a non-zero gradient by lr, whatever the gradient's scale
    (100 * layer(torch.ones(1, 3))).sum().backward()
    assert clipped_step(layer.parameters(), optimizer, max_norm=1.0) is True
    grad_norm = torch.cat([p.grad.flatten() for p in layer.parameters()]).norm()
    assert float(grad_norm) == pytest.approx(1.0, rel=1e-5)
    moved = torch.cat([(p - b).abs().flatten() for p, b in zip(layer.parameters(), before)])
    assert torch.allclose(moved, torch.full_like(moved, 0.1), rtol=1e-4)
