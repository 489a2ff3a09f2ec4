"""SynOps over time: cumulative per-sample MACs/ACs, held after a recording's end, by hand."""
import torch

from eevact.train.network import PRESETS, TwoStreamNet
from eevact.early.synops import SynOpsCounter, cumulative_macs_acs, layer_call_ops, split_macs_acs, dense_fanout


def test_cumulative_macs_acs_hand_example():
    # ops per call (T=4, B=2); sample 1 ends after 2 steps, so its steps 2, 3 add nothing.
    ops = torch.tensor([[3.0, 1.0], [2.0, 4.0], [5.0, 7.0], [1.0, 9.0]])
    binary = torch.tensor([[True, False], [False, True], [True, True], [True, False]])
    macs, acs = cumulative_macs_acs(ops, binary, lengths=torch.tensor([4, 2]))
    assert macs.tolist() == [[0, 1], [2, 1], [2, 1], [2, 1]]
    assert acs.tolist() == [[3, 0], [3, 4], [8, 4], [9, 4]]
    # the totals are the last row
    total_macs, total_acs = split_macs_acs(ops, binary, lengths=torch.tensor([4, 2]))
    assert total_macs.tolist() == [2, 1] and total_acs.tolist() == [9, 4]


def test_counter_over_time_sums_layers_and_matches_totals():
    w = torch.tensor([[1.0, 0, 2], [0, 0, 3]])            # fan-out per input column: 1, 0, 2
    x = torch.tensor([[[1.0, 1, 1]], [[0.0, 0, 2]], [[1.0, 0, 0]]])   # (T=3, B=1, 3)
    ops, binary = layer_call_ops(x, dense_fanout(w))
    assert ops[:, 0].tolist() == [3, 2, 1] and binary[:, 0].tolist() == [True, False, True]
    macs, acs = cumulative_macs_acs(ops, binary)
    assert macs[:, 0].tolist() == [0, 2, 2] and acs[:, 0].tolist() == [3, 3, 4]

    torch.manual_seed(0)
    config = PRESETS["tiny"].replace(input_size=(8, 8), common=2, ventral=(3, 4, 4, 4), dorsal=(2, 2, 2, 2),
                                     fusion=5, n_classes=3, theta=0.1)
    model = TwoStreamNet(config).eval()
    counter = SynOpsCounter(model, torch.tensor([4, 2]))
    with torch.no_grad():
        model(torch.randint(0, 3, (4, 2, 2, 8, 8)).float(), record=counter)
    out = counter.result()
    assert out["macs_over_time"].shape == (4, 2) == out["acs_over_time"].shape
    assert torch.equal(out["macs_over_time"][-1], out["macs"]) and torch.equal(out["acs_over_time"][-1], out["acs"])
    # non-decreasing, and sample 1 (2 steps) holds its total from step 1 on
    assert (out["acs_over_time"].diff(dim=0) >= 0).all() and (out["macs_over_time"].diff(dim=0) >= 0).all()
    assert torch.equal(out["acs_over_time"][1:, 1], out["acs"][1].expand(3))
    assert float(out["macs"].sum()) > 0 and float(out["acs"].sum()) > 0
