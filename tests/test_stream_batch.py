"""Several cameras served by one ``ReferenceStream`` (``make bench-stream``'s ``cameras``
runs): batch item k is camera k's stream run alone, bit for bit, so that batching cannot
mix cameras (state, the trigger's arming, the engine's per-call choices)."""
import numpy as np
import torch

from eevact.eventdata.streams import render_stream
from eevact.quantize.convert import quantize_checkpoint
from eevact.sim.reference import ReferenceStream
from eevact.trigger.calibrate import apply_trigger
from eevact.trigger.stream import frame_windows

SHORT = dict(gap_s=(0.2, 0.3), action_us=(300_000, 400_000))


def test_each_camera_of_a_batched_stream_reads_out_as_it_does_alone(active_tiny_model):
    """Three different 0.8-s streams (400 steps, 50-step windows) through one stream of
    batch 3 and each through a stream of its own: every readout value (membranes, sums,
    both triggers) of item k equals camera k's, and the cameras' readouts differ from one
    another and trigger, so that a mix-up would show."""
    root, data, model_path, model, encoding = active_tiny_model
    net, _ = quantize_checkpoint(model_path)
    recordings = [render_stream(seed, 1 + seed % 2, seed, 800_000, (128, 128), **SHORT)[0]
                  for seed in (3, 4, 5)]
    cameras = [list(frame_windows(iter([r]), encoding, 50, t0_us=0, steps=400)) for r in recordings]
    frames = np.concatenate(cameras[0])
    top = ReferenceStream(net, 1, count_synops=False).feed(frames[:, None]).readout["v"][:, 0] \
        .numpy().max(axis=1)
    apply_trigger(net, {"vth_early": int(np.quantile(top, 0.8)) >> 6,
                        "vth_mean": int(np.quantile(top, 0.6)), "M_rest": 0,
                        "rule": {"rest_steps": 15, "top_k": 3}})

    alone = []
    for windows in cameras:
        stream = ReferenceStream(net, 1, count_synops=False)
        pieces = [stream.feed(w[:, None]).readout for w in windows]
        alone.append({k: torch.cat([p[k] for p in pieces])[:, 0] for k in pieces[0]})
    batched = ReferenceStream(net, 3, count_synops=False)
    pieces = [batched.feed(np.stack(w, axis=1)).readout for w in zip(*cameras)]
    together = {k: torch.cat([p[k] for p in pieces]) for k in pieces[0]}

    assert together["v"].shape[:2] == (400, 3)
    for k, camera in enumerate(alone):
        for key, values in camera.items():
            assert torch.equal(together[key][:, k], values), (k, key)
    for key in ("v", "S"):
        assert not torch.equal(alone[0][key], alone[1][key]) and \
            not torch.equal(alone[1][key], alone[2][key]), key
    assert all(int(camera["early"].sum()) + int(camera["mean"].sum()) > 0 for camera in alone)
