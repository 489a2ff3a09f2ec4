"""The reference's torch engine (every rule's torch step function, dense synapses: what runs
on a GPU) gives the compiled engine's integers, on every variant of the family."""
from pathlib import Path

import numpy as np
import pytest
import torch

from eevact.errors import InputError
from eevact.eventdata.events import Encoding
from eevact.eventdata.streams import render_stream
from eevact.quantize.convert import quantize_checkpoint
from eevact.sim.reference import ReferenceStream, run_reference
from eevact.trigger.stream import frame_windows

MODELS = Path(__file__).parents[1] / "docs/results/integer-tiny/models"
VARIANTS = {"plif": "e8d0f976", "plif+egu": "8df6dc83", "plif+egru": "ac179ecf",
            "adlif": "71dc10a5", "adlif+egu": "ee77e351", "adlif+egru": "c36712fc"}


def _net_and_frames(key):
    net, _ = quantize_checkpoint(next(MODELS.glob(f"{key}*/model.pt")))
    events, _ = render_stream(3, 1, 0, 1_000_000, (128, 128), gap_s=(0.1, 0.1),
                              action_us=(400_000, 400_000))
    frames = np.concatenate(list(frame_windows(iter([events]), Encoding.from_dict(net.encoding), 100)))
    x = torch.from_numpy(frames[:200]).unsqueeze(1)
    return net, torch.cat([x, x.flip(0)], dim=1)  # two different recordings


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_the_torch_engine_computes_the_same_integers(variant):
    net, x = _net_and_frames(VARIANTS[variant])
    compiled = run_reference(net, x, record=True)
    torch_engine = run_reference(net, x, record=True, engine="torch")
    for node, vars_ in compiled.trace.items():
        for var, values in vars_.items():
            assert torch.equal(torch_engine.trace[node][var], values), (node, var)
    for node, ops in compiled.synops.items():
        assert all(torch.equal(torch_engine.synops[node][k], ops[k]) for k in ops), node
    fired = {n: int((d["s"] != 0).sum()) for n, d in compiled.trace.items() if "s" in d}
    assert all(fired.values()), fired
    # unrecorded, streamed in pieces: the same readout
    stream = ReferenceStream(net, 2, engine="torch")
    parts = [stream.feed(x[a:b]).readout for a, b in ((0, 33), (33, 200))]
    for k in compiled.readout:
        assert torch.equal(torch.cat([p[k] for p in parts]), compiled.readout[k]), k


def test_cuda_runs_the_torch_engine_or_is_refused_in_one_line():
    net, x = _net_and_frames(VARIANTS["plif+egu"])
    if torch.cuda.is_available():
        on_gpu = run_reference(net, x, device="cuda")
        for k, values in run_reference(net, x).readout.items():
            assert torch.equal(on_gpu.readout[k], values), k
    else:
        with pytest.raises(InputError, match="CUDA is not available"):
            run_reference(net, x, device="cuda")
    with pytest.raises(InputError, match="compiled engine runs on the CPU only"):
        run_reference(net, x, device="meta", engine="compiled")
    with pytest.raises(InputError, match="unknown device"):
        run_reference(net, x, device="gpu0")
