"""``eevact train --streams``: training for the trigger on untrimmed streams (issue 22 part 1).

Real runs on small synthetic streams: the windows the run reports are those the segment
lists hold (counted here from the CSVs), the hinge rest objective lowers the class membranes
at rest against the same run without it (same seed, same windows: only the rest term
differs), the background class is trained and then dropped from the saved readout, and bad
input is one line and exit code 2."""
import json

import pytest
import torch

from eevact.cli import main
from eevact.eventdata.stream_windows import StreamWindows, collate_windows
from eevact.eventdata.streams import generate_streams, read_segments, read_streams
from eevact.train.network import load_checkpoint
from eevact.train.stream_objective import StreamTraining
from eevact.train.training import train_model

SMALL = {"common": 2, "ventral": [4, 4, 6, 6], "dorsal": [2, 3, 3, 2], "fusion": 16}
FAST = {"epochs": 4, "batch_size": 8, "crop_ms": 200, "network": SMALL, "progress": False,
        "threads": 1, "lr": 5e-2}


@pytest.fixture(scope="module")
def streams(tmp_path_factory):
    # 3 subjects of 24 s streams, the last one held out: 2 train streams
    return generate_streams(tmp_path_factory.mktemp("streams") / "streams", seed=2, n_subjects=3,
                            test_subjects=1, duration_s=24, frame_size=16)


def train_actions(root) -> int:
    """The action segments of the train-split streams, counted from their CSV files."""
    meta, entries = read_streams(root)
    return sum(s.is_action for e in entries if e["split"] == "train"
               for s in read_segments(e["segments"]))


def rest_level(model_path, root) -> float:
    """Mean over the rest windows' steps of Σ_c max(0, v)², the float network's membranes."""
    net, ckpt = load_checkpoint(model_path)
    ds = StreamWindows(root, "train", window_us=200_000, max_lead_us=100_000, rest_per_action=1)
    frames, labels, _ = collate_windows([ds[i] for i in range(len(ds)) if i >= len(ds.actions)])
    net.eval()
    with torch.no_grad():
        v = net(frames.float())
    return float((torch.relu(v) ** 2).sum(dim=2).mean())


def test_hinge_run_counts_its_windows_and_lowers_the_rest_level(streams, tmp_path):
    actions = train_actions(streams)
    assert actions >= 4
    runs = {}
    for weight in (0.0, 10.0):
        runs[weight] = train_model(streams, preset="tiny", out_dir=tmp_path / f"w{weight}", seed=1,
                                   streams=StreamTraining(rest="hinge", rest_weight=weight,
                                                          max_lead_ms=100), **FAST)
    model = torch.load(runs[10.0], map_location="cpu", weights_only=True)
    info = model["metadata"]["streams"]
    assert info["action_windows"] == actions and info["rest_windows"] == actions
    assert info["rest"] == "hinge" and info["max_lead_us"] == 100_000
    assert model["config"]["n_classes"] == 12
    log = json.loads((tmp_path / "w10.0" / "train_log.json").read_text())
    assert {"loss", "action", "rest"} <= set(log[0]) and log[0]["samples"] == 2 * actions
    assert log[-1]["loss"] == pytest.approx(log[-1]["action"] + 10.0 * log[-1]["rest"], rel=1e-6)
    # the rest term is what differs between the two runs: with it the membranes sit lower
    without, with_hinge = rest_level(runs[0.0], streams), rest_level(runs[10.0], streams)
    assert without > 0.01 and with_hinge < 0.1 * without


def test_background_class_is_trained_then_dropped(streams, tmp_path):
    path = train_model(streams, preset="tiny", out_dir=tmp_path / "bg", seed=1,
                       streams=StreamTraining(rest="background", rest_per_action=0.5), **FAST)
    net, ckpt = load_checkpoint(path)
    state = torch.load(tmp_path / "bg" / "train_state.pt", map_location="cpu", weights_only=True)
    trained = state["model"]
    assert trained["readout.linear.weight"].shape[0] == 13 and state["settings"]["network"]["n_classes"] == 13
    assert net.config.n_classes == 12 and list(ckpt["class_names"]) == list(read_streams(streams)[0]["class_names"])
    for key in ("readout.linear.weight", "readout.linear.bias", "readout.li.raw_alpha"):
        assert torch.equal(net.state_dict()[key], trained[key][:12])
    assert ckpt["metadata"]["streams"]["rest_windows"] == round(0.5 * train_actions(streams))


def test_cli_streams_and_bad_input(streams, tmp_path, capsys):
    config = tmp_path / "run.toml"
    config.write_text('[network]\ncommon = 2\nventral = [4, 4, 6, 6]\ndorsal = [2, 3, 3, 2]\nfusion = 16\n'
                      '[train]\nepochs = 1\ncrop_ms = 100\n[streams]\nrest = "background"\nrest_per_action = 0.5\n')
    out = tmp_path / "run"
    assert main(["train", "--streams", str(streams), "--out", str(out), "--config", str(config),
                 "--rest", "hinge", "--quiet", "--threads", "1"]) == 0
    meta = torch.load(out / "model.pt", map_location="cpu", weights_only=True)["metadata"]["streams"]
    assert meta["rest"] == "hinge" and meta["rest_per_action"] == 0.5     # the flag over the file
    capsys.readouterr()
    bad = [
        (["--data", str(streams), "--streams", str(streams)], "one of them"),
        ([], "one of them"),
        (["--data", str(streams), "--rest", "hinge"], "need --streams"),
        (["--streams", str(tmp_path / "nowhere")], "nowhere"),
        (["--streams", str(streams), "--max-lead-ms", "5000"], "max_lead_ms"),
    ]
    for k, (args, words) in enumerate(bad):
        assert main(["train", "--out", str(tmp_path / f"bad{k}"), "--quiet", *args]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], (args, err)
    config.write_text('[streams]\nrest = "zero"\n')
    assert main(["train", "--streams", str(streams), "--out", str(tmp_path / "bad"), "--config", str(config),
                 "--quiet"]) == 2
    assert "rest objective" in capsys.readouterr().err
