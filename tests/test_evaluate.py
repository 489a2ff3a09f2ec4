"""Early-recognition metrics, SynOps counting and the report files, on hand-computed cases."""
import json

import pytest
import torch
from torch import nn

from eevact.errors import InputError
from eevact.early.evaluate import DEFAULT_KS, cumulative_mean, early_recognition_report, plot_accuracy_over_synops, plot_comparison, readout_scores, topk_over_time, write_report
from eevact.train.network import PRESETS, TwoStreamNet
from eevact.early.synops import (conv_fanout, dense_fanout, layer_call_ops, model_synops,
                                 split_macs_acs)


# --- SynOps ----------------------------------------------------------------------------

def brute_force_conv_ops(x, weight, stride, padding):
    """Counts (non-zero input, non-zero weight) pairs by walking every output and tap."""
    cout, cin, kh, kw = weight.shape
    _, h, w = x.shape
    oh = (h + 2 * padding - kh) // stride + 1
    ow = (w + 2 * padding - kw) // stride + 1
    n = 0
    for o in range(cout):
        for oy in range(oh):
            for ox in range(ow):
                for i in range(cin):
                    for ky in range(kh):
                        for kx in range(kw):
                            y, xx = oy * stride + ky - padding, ox * stride + kx - padding
                            if 0 <= y < h and 0 <= xx < w and weight[o, i, ky, kx] != 0 and x[i, y, xx] != 0:
                                n += 1
    return n


def test_conv_fanout_hand_example_plus_kernel():
    # plus-shaped kernel, stride 1, padding 1 on 3×3: a corner input meets taps
    # (1,1), (1,0), (0,1) [(0,0) is zero] → 3; an edge input 4; the centre all 5.
    w = torch.tensor([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=torch.float32).view(1, 1, 3, 3)
    f = conv_fanout(w, (1, 3, 3), stride=1, padding=1)
    assert f[0].tolist() == [[3, 4, 3], [4, 5, 4], [3, 4, 3]]
    x = torch.zeros(2, 1, 1, 3, 3)          # (T, B, C, H, W)
    x[0, 0, 0, 0, 0] = 1                    # spikes: corner + centre = 3 + 5 ACs
    x[0, 0, 0, 1, 1] = 1
    x[1, 0, 0, 0, 1] = 2                    # a count of 2 at an edge: 4 MACs
    ops, binary = layer_call_ops(x, f)
    assert ops[:, 0].tolist() == [8, 4] and binary[:, 0].tolist() == [True, False]
    macs, acs = split_macs_acs(ops, binary)
    assert macs.tolist() == [4] and acs.tolist() == [8]


def test_conv_fanout_stride_two_padding_hand_example():
    # 4×4 input, 3×3 all-non-zero kernel, stride 2, padding 1 → 2×2 output. Output row 0
    # reads input rows 0-1, output row 1 rows 1-3: rows are read [1, 2, 1, 1] times.
    w = torch.ones(1, 1, 3, 3)
    f = conv_fanout(w, (1, 4, 4), stride=2, padding=1)
    per_axis = torch.tensor([1.0, 2.0, 1.0, 1.0])
    assert torch.equal(f[0], per_axis[:, None] * per_axis[None, :])
    # all inputs on: 4 + 6 + 6 + 9 valid taps over the four outputs = 25
    assert float(f.sum()) == 25


def test_conv_fanout_matches_brute_force_on_sparse_random_case():
    g = torch.Generator().manual_seed(0)
    w = torch.randint(-2, 3, (3, 2, 3, 3), generator=g).float() * (torch.rand(3, 2, 3, 3, generator=g) < 0.6)
    x = (torch.rand(2, 5, 7, generator=g) < 0.4).float()
    for stride in (1, 2):
        f = conv_fanout(w, (2, 5, 7), stride=stride, padding=1)
        ops, _ = layer_call_ops(x.view(1, 1, 2, 5, 7), f)
        assert float(ops) == brute_force_conv_ops(x, w, stride, 1)
    # working through time in chunks changes nothing
    xs = (torch.rand(7, 3, 2, 5, 7, generator=g) < 0.4).float() * torch.randint(1, 3, (7, 3, 1, 1, 1), generator=g)
    whole, chunked = layer_call_ops(xs, f), layer_call_ops(xs, f, chunk=2)
    assert torch.equal(whole[0], chunked[0]) and torch.equal(whole[1], chunked[1])
    assert whole[1].any() and not whole[1].all()


def test_dense_synops_hand_example_with_lengths():
    w = torch.tensor([[1.0, 0, 2, 0], [0, 0, 3, 1], [4, 0, 0, 1]])
    f = dense_fanout(w)
    assert f.tolist() == [2, 0, 2, 2]           # non-zeros per column
    x = torch.tensor([[[1.0, 1, 0, 1], [-1, 0, 3, 0]],      # t = 0: 2+0+2 = 4 ACs | 2+2 = 4 MACs
                      [[0.0, 0, 1, 0], [1, 1, 1, 1]]])     # t = 1: 2 ACs | 6 ACs (b=1 ended)
    ops, binary = layer_call_ops(x, f)
    assert ops.tolist() == [[4, 4], [2, 6]]
    assert binary.tolist() == [[True, False], [True, True]]
    macs, acs = split_macs_acs(ops, binary, lengths=torch.tensor([2, 1]))
    assert macs.tolist() == [0, 4] and acs.tolist() == [6, 0]


def test_model_synops_equals_layerwise_brute_force():
    torch.manual_seed(0)
    config = PRESETS["tiny"].replace(input_size=(8, 8), common=2, ventral=(3, 4, 4, 4), dorsal=(2, 2, 2, 2),
                                     fusion=5, n_classes=3, theta=0.2)
    model = TwoStreamNet(config).eval()
    with torch.no_grad():
        model.ventral[0].conv.weight[0, 0] = 0      # some zero weights must not count
    x = torch.randint(0, 3, (3, 2, 2, 8, 8)).float()
    with torch.no_grad():
        _, inputs = model(x, record=True)
    lengths = torch.tensor([3, 2])
    ops = model_synops(model, inputs, lengths)
    expected_macs, expected_acs = torch.zeros(2), torch.zeros(2)
    for name, inp in inputs.items():
        layer = model.get_submodule(name)
        for b in range(2):
            for t in range(int(lengths[b])):
                xi = inp[t, b]
                if isinstance(layer, nn.Conv2d):
                    n = brute_force_conv_ops(xi, layer.weight, layer.stride[0], layer.padding[0])
                else:
                    n = int(((xi != 0).float() @ (layer.weight != 0).float().T).sum())
                binary = bool(((xi == 0) | (xi == 1)).all())
                (expected_acs if binary else expected_macs)[b] += n
    assert ops["macs"].tolist() == expected_macs.tolist()
    assert ops["acs"].tolist() == expected_acs.tolist()
    assert float(ops["macs"].sum()) > 0 and float(ops["acs"].sum()) > 0
    assert ops["layers"]["common.conv"]["acs"].sum() + ops["layers"]["common.conv"]["macs"].sum() > 0


# --- Top-k over time --------------------------------------------------------------------

def test_cumulative_mean_and_readouts():
    v = torch.tensor([1.0, 3.0, 5.0, -1.0]).view(4, 1, 1)
    assert cumulative_mean(v).flatten().tolist() == [1.0, 2.0, 3.0, 2.0]
    assert torch.equal(readout_scores(v, "last"), v)
    with pytest.raises(InputError, match="readout"):
        readout_scores(v, "max")


def test_topk_over_time_hand_example():
    # 3 classes, 2 samples. Sample 0 (label 0) is seen for 3 steps; sample 1 (label 2)
    # only for 1 step, so its t = 0 output stands for t = 1, 2.
    scores = torch.tensor([
        [[0.0, 0.0, 0.0], [0.1, 0.2, 0.9]],    # t=0: s0 all tied → wrong at k=1, 2
        [[0.5, 0.7, 0.1], [9.0, 9.0, 0.0]],    # t=1: s0 label second; s1 row is padding
        [[0.8, 0.7, 0.1], [9.0, 9.0, 0.0]],    # t=2: s0 label first
    ])
    labels = torch.tensor([0, 2])
    lengths = torch.tensor([3, 1])
    acc = topk_over_time(scores, labels, lengths, ks=(1, 2, 5))
    assert acc[1].tolist() == [0.5, 0.5, 1.0]
    assert acc[2].tolist() == [0.5, 1.0, 1.0]
    assert acc[5].tolist() == [1.0, 1.0, 1.0]     # k ≥ n: always correct


def test_top3_hand_example_with_ties_and_held_outputs():
    # 5 classes. Sample 0 (label 3): t=0 label 4th → wrong; t=1 tied with two others for 2nd
    # → rivals ≥ it: the leader and both ties = 3 → still wrong; t=2 label 3rd → right.
    # Sample 1 (label 0), 1 step: 2nd at t=0 → right at k=3 from then on (held).
    scores = torch.tensor([
        [[5.0, 4.0, 3.0, 2.0, 1.0], [4.0, 5.0, 0.0, 0.0, 0.0]],
        [[5.0, 2.0, 2.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0, 9.0]],
        [[5.0, 4.0, 0.0, 3.0, 0.0], [0.0, 0.0, 0.0, 0.0, 9.0]],
    ])
    acc = topk_over_time(scores, torch.tensor([3, 0]), torch.tensor([3, 1]))
    assert DEFAULT_KS == (1, 3, 5) and set(acc) == {1, 3, 5}
    assert acc[1].tolist() == [0.0, 0.0, 0.0]
    assert acc[3].tolist() == [0.5, 0.5, 1.0]
    assert acc[5].tolist() == [1.0, 1.0, 1.0]


def test_report_synops_over_time_table_and_reference_time():
    # dt = 0.5 s, 5 steps (2.5 s): table times map to steps round(t/dt) − 1: 1.0 s → 1,
    # 1.5 s → 2, 2.0 s → 3 (0.3 s and 0.6 s both round to step 0).
    scores = torch.zeros(5, 2, 2)
    scores[:, :, 0] = 1.0
    over = {"macs": torch.tensor([1.0, 2, 3, 4, 5]), "acs": torch.tensor([10.0, 20, 30, 40, 50])}
    report = early_recognition_report(scores, torch.tensor([0, 1]), torch.tensor([5, 3]), dt_s=0.5,
                                      synops_over_time=over)
    assert report["synops_over_time"] == {"macs": [1, 2, 3, 4, 5], "acs": [10, 20, 30, 40, 50]}
    assert report["synops_table"]["1.0"] == {"macs": 2.0, "acs": 20.0}
    assert report["synops_table"]["2.0"] == {"macs": 4.0, "acs": 40.0}
    assert report["synops_at"] == {"time_s": 2.0, "macs": 4.0, "acs": 40.0, "note": ""}
    # a longest recording of 1.5 s: SynOps at its end, and the report says so
    short = early_recognition_report(scores[:3], torch.tensor([0, 1]), torch.tensor([3, 2]), dt_s=0.5,
                                     synops_over_time=over)
    assert short["synops_over_time"]["macs"] == [1, 2, 3]
    assert short["synops_at"]["time_s"] == 1.5 and short["synops_at"]["macs"] == 3.0
    assert "before 2 s" in short["synops_at"]["note"]
    assert "2.0" not in short["synops_table"]
    plain = early_recognition_report(scores, torch.tensor([0, 1]), torch.tensor([5, 3]), dt_s=0.5)
    assert plain["synops_over_time"] is None and plain["synops_at"] is None


def test_comparison_plots_write_png(tmp_path):
    scores = torch.rand(6, 3, 4, generator=torch.Generator().manual_seed(0))
    over = {"macs": torch.arange(1.0, 7.0) * 1e6, "acs": torch.arange(1.0, 7.0) * 1e8}
    reports = {name: early_recognition_report(scores, torch.tensor([0, 1, 2]), torch.tensor([6, 6, 4]),
                                              dt_s=0.002, synops_over_time=over, readout=name)
               for name in ("mean", "last")}
    path = plot_accuracy_over_synops(reports, tmp_path / "s.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot_comparison(reports["mean"], tmp_path / "t.png", k=3).read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(InputError, match="Top-2"):
        plot_comparison(reports, tmp_path / "u.png", k=2)
    with pytest.raises(InputError, match="SynOps"):
        plot_accuracy_over_synops({"a": {**reports["mean"], "synops_over_time": None}}, tmp_path / "v.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.png", "t.png"]


def test_topk_rejects_bad_shapes():
    with pytest.raises(InputError, match="scores"):
        topk_over_time(torch.zeros(3, 2), torch.zeros(2), torch.ones(2))
    with pytest.raises(InputError, match="lengths"):
        topk_over_time(torch.zeros(3, 2, 4), torch.zeros(2), torch.tensor([1, 4]))


def test_early_recognition_report_table_and_files(tmp_path):
    t, dt = 12, 0.1
    scores = torch.zeros(t, 2, 3)
    # sample 0 (label 1): correct from step 4 on; sample 1 (label 0), 10 steps long: correct
    # at steps 2-5 only, then class 2 wins (so its held output from step 9 on is wrong).
    scores[4:, 0, 1] = 1.0
    scores[2:6, 1, 0] = 1.0
    scores[6:, 1, 2] = 1.0
    report = early_recognition_report(scores, torch.tensor([1, 0]), torch.tensor([12, 10]), dt_s=dt,
                                      ks=(1, 5), params=123, synops={"macs": torch.tensor(2.0), "acs": 5.0},
                                      class_names=["a", "b", "c"], info={"model": "m.pt"})
    assert report["observation_times_s"] == pytest.approx([0.1 * (k + 1) for k in range(12)])
    assert report["topk"]["1"] == [0, 0, 0.5, 0.5, 1, 1, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5]
    # 0.3 s is output step 2, 0.6 s step 5, 1.0 s step 9; 1.5 s and 2.0 s lie beyond 1.2 s
    assert report["table"] == {"0.3": {"1": 0.5, "5": 1.0}, "0.6": {"1": 1.0, "5": 1.0},
                               "1.0": {"1": 0.5, "5": 1.0}}
    assert report["final"] == {"1": 0.5, "5": 1.0}
    assert report["synops"] == {"macs": 2.0, "acs": 5.0} and report["params"] == 123
    assert report["n_samples"] == 2 and report["backend"] == "float"
    json_path, png_path = write_report(report, tmp_path / "eval")
    assert json.loads(json_path.read_text()) == report
    assert png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in (tmp_path / "eval").iterdir()) == ["accuracy_over_time.png", "eval.json"]


# --- whole-dataset float evaluation ------------------------------------------------------

@pytest.fixture(scope="module")
def data_and_model(tmp_path_factory):
    import numpy as np

    from eevact.train.network import save_checkpoint
    from eevact.eventdata.synth import CLASS_NAMES, generate

    root = tmp_path_factory.mktemp("evaluate")
    data = generate(root / "data", seed=1, n_subjects=2, test_subjects=1, repeats=1,
                    duration_us=(120_000, 200_000), frame_size=16)
    torch.manual_seed(0)
    # a low threshold keeps an untrained net (eval-mode BN) spiking, so every layer has SynOps
    config = PRESETS["tiny"].replace(n_classes=12, input_size=(16, 16), common=2, ventral=(4, 4, 6, 6),
                                     dorsal=(2, 3, 3, 2), fusion=16, theta=0.1)
    model = TwoStreamNet(config)
    meta = json.loads((data / "dataset.json").read_text())
    path = save_checkpoint(root / "model.pt", model, config, list(CLASS_NAMES), meta["encoding"], {})
    lengths = []
    for line in (data / "index.csv").read_text().splitlines()[1:]:
        rel, _, _, split = line.split(",")
        if split == "test":
            t = np.load(data / rel)["t"]
            lengths.append(-(-(int(t[-1]) - int(t[0]) + 1) // meta["encoding"]["bin_us"]))
    return data, path, lengths


def test_float_scores_batched_equals_one_by_one(data_and_model):
    from eevact.eventdata.dataset import EventDataset
    from eevact.eventdata.events import Encoding
    from eevact.train.float_eval import float_scores
    from eevact.train.network import load_checkpoint

    data, path, expected_lengths = data_and_model
    model, checkpoint = load_checkpoint(path)
    dataset = EventDataset(data, "test", Encoding.from_dict(checkpoint["encoding"]))
    scores, labels, lengths, synops = float_scores(model, dataset, batch_size=5, progress=False)
    assert lengths.tolist() == expected_lengths
    assert labels.tolist() == dataset.labels
    assert scores.shape == (max(expected_lengths), len(dataset), 12)
    macs = acs = 0.0
    with torch.no_grad():
        for i in range(len(dataset)):
            frames, label = dataset[i]
            v, inputs = model(frames[:, None].float(), record=True)
            assert torch.allclose(scores[: lengths[i], i], cumulative_mean(v)[:, 0], atol=1e-5)
            ops = model_synops(model, inputs)         # one recording: no padding, no mask
            macs += float(ops["macs"].sum())
            acs += float(ops["acs"].sum())
    assert synops["macs"] == pytest.approx(macs / len(dataset))
    assert synops["acs"] == pytest.approx(acs / len(dataset))
    # without the counting: the same scores, labels and lengths, no SynOps
    plain = float_scores(model, dataset, batch_size=5, progress=False, count_synops=False)
    assert torch.equal(plain[0], scores) and torch.equal(plain[1], labels) and torch.equal(plain[2], lengths)
    assert plain[3] is None
    assert synops["macs"] > 0 and synops["acs"] > 0
    assert sum(layer["acs"] + layer["macs"] for layer in synops["layers"].values()) == pytest.approx(
        synops["macs"] + synops["acs"])


def test_run_float_evaluation_writes_report(data_and_model, tmp_path):
    from eevact.train.float_eval import run_float_evaluation
    from eevact.train.network import count_parameters, load_checkpoint

    data, path, lengths = data_and_model
    report = run_float_evaluation(path, data, tmp_path / "eval", batch_size=4, progress=False)
    on_disk = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert on_disk == report
    assert (tmp_path / "eval" / "accuracy_over_time.png").read_bytes()[:4] == b"\x89PNG"
    assert report["n_samples"] == 12 and report["backend"] == "float" and report["readout"] == "mean"
    assert len(report["observation_times_s"]) == max(lengths)
    assert report["observation_times_s"][0] == pytest.approx(0.002)
    # recordings of 0.12-0.2 s: none of the table's observation times lies within them
    assert report["table"] == {}
    assert report["params"] == count_parameters(load_checkpoint(path)[0])
    assert set(report["topk"]) == {"1", "3", "5"} and all(0 <= a <= 1 for a in report["topk"]["5"])
    # SynOps over time: non-decreasing, ending at the whole-recording mean; recordings end
    # before 2.0 s, so the table's SynOps are at the longest one's end, with a note
    over = report["synops_over_time"]
    assert len(over["macs"]) == len(over["acs"]) == max(lengths)
    assert all(b >= a for a, b in zip(over["acs"], over["acs"][1:]))
    assert over["acs"][-1] == pytest.approx(report["synops"]["acs"])
    assert over["macs"][-1] == pytest.approx(report["synops"]["macs"])
    assert report["synops_at"]["time_s"] == pytest.approx(max(lengths) * 0.002)
    assert report["synops_at"]["acs"] == pytest.approx(report["synops"]["acs"]) and report["synops_at"]["note"]
    assert all(a5 >= a3 >= a1 for a1, a3, a5 in zip(report["topk"]["1"], report["topk"]["3"], report["topk"]["5"]))


def test_both_readouts_from_one_forward_pass(data_and_model):
    from eevact.eventdata.dataset import EventDataset
    from eevact.eventdata.events import Encoding
    from eevact.train.float_eval import evaluate_checkpoint, float_outputs, float_scores
    from eevact.train.network import load_checkpoint

    data, path, _ = data_and_model
    model, checkpoint = load_checkpoint(path)
    dataset = EventDataset(data, "test", Encoding.from_dict(checkpoint["encoding"]))
    calls = []
    hook = model.readout.register_forward_hook(lambda *a: calls.append(1))
    scores, labels, lengths, synops, over = float_outputs(model, dataset, batch_size=12,
                                                          readouts=("mean", "last"), progress=False)
    hook.remove()
    assert len(calls) == 1 and set(scores) == {"mean", "last"}
    for readout in ("mean", "last"):
        alone = float_scores(model, dataset, batch_size=5, readout=readout, progress=False)[0]
        assert torch.allclose(scores[readout], alone, atol=1e-6)
    # the mean readout is the running mean of the last-membrane scores within each recording
    for i, n in enumerate(lengths.tolist()):
        assert torch.allclose(scores["mean"][:n, i], cumulative_mean(scores["last"][:n, i]), atol=1e-5)
    reports = evaluate_checkpoint(path, data, readouts=("mean", "last"), batch_size=6, progress=False)
    assert [r["readout"] for r in reports.values()] == ["mean", "last"]
    assert reports["mean"]["synops_over_time"] == reports["last"]["synops_over_time"]
    assert reports["mean"]["synops_over_time"]["acs"] == pytest.approx(over["acs"].tolist())


def test_run_float_evaluation_rejects_other_classes(data_and_model, tmp_path):
    from eevact.train.float_eval import run_float_evaluation

    data, path, _ = data_and_model
    checkpoint = torch.load(path, weights_only=True)
    checkpoint["class_names"] = [f"class {i}" for i in range(12)]
    other = tmp_path / "other.pt"
    torch.save(checkpoint, other)
    with pytest.raises(InputError, match="trained on"):
        run_float_evaluation(other, data, tmp_path / "eval", progress=False)
    with pytest.raises(InputError, match="does not exist"):
        run_float_evaluation(tmp_path / "none.pt", data, tmp_path / "eval", progress=False)
    assert not (tmp_path / "eval").exists()


def test_resolve_device():
    from eevact.train.float_eval import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(InputError, match="unknown device"):
        resolve_device("gpu0")
    with pytest.raises(InputError, match="not supported"):
        resolve_device("meta")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="CUDA is not available"):
            resolve_device("cuda")


def test_prediction_agreement_aligns_by_latency_by_hand():
    """Float predictions [0, 1, 1, 2] and integer ones delayed by 2 steps: the pairs are
    (float τ, integer τ + 2) for τ < length − 2; ties go to the lowest class."""
    from eevact.early.evaluate import predicted_classes, prediction_agreement

    def one_hot(classes, n=3):
        out = torch.zeros(len(classes), 1, n)
        for t, c in enumerate(classes):
            if c is not None:
                out[t, 0, c] = 1.0
        return out

    float_scores = torch.cat([one_hot([0, 1, 1, 2]), one_hot([2, 2, 0, 0])], dim=1)
    # recording 0: integer steps 2, 3 predict 0, 1 -> pairs (0, 0) and (1, 1) agree
    # recording 1: integer steps 2, 3 predict 0 (a tie of all zeros -> class 0), 2 -> (2 vs 0) no, (2 vs 2) yes
    fixed_scores = torch.cat([one_hot([None, None, 0, 1]), one_hot([0, 0, None, 2])], dim=1)
    assert predicted_classes(fixed_scores)[2].tolist() == [0, 0]
    result = prediction_agreement(float_scores, fixed_scores, torch.tensor([4, 4]), latency=2)
    assert result == {"agreement": 3 / 4, "pairs": 4, "latency_steps": 2}
    # a recording no longer than the latency contributes no pair
    short = prediction_agreement(float_scores, fixed_scores, torch.tensor([2, 4]), latency=2)
    assert short["pairs"] == 2 and short["agreement"] == 1 / 2
    assert prediction_agreement(float_scores, float_scores, torch.tensor([4, 4]), 0)["agreement"] == 1.0
