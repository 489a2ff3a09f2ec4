"""Gradient through time of a trained checkpoint: is backpropagation through the recurrence stable?

For one training batch (the checkpoint's own encoding, training-mode forward, the given
loss) this records ``‖∂L/∂x[t]‖``, the gradient norm of the loss with respect to the fusion
layer's input at every step ``t``, and the total parameter-gradient norm before clipping.
Through a stable recurrence the curve is flat or decays toward early steps; if it grows
toward ``t = 0`` the step Jacobian has gain above 1 and long sequences blow up (what the
EGRU's old ``− e[t−1]`` reset did: docs/units.md).

    python benchmarks/gradient_probe.py RUN/model.pt --data DIR [--format F] [--label L] [--json OUT]

``benchmarks/results/gradient_probe.json`` holds the tiny study's checkpoints probed this way
(their labels say which code trained and probed them).

Expected numbers, not timings: nothing here depends on the machine.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

#: Steps at which the per-step gradient norm is reported (negative: counted from the end).
REPORT_STEPS = (0, 50, 100, 200, 300, 400, -1)


def probe(checkpoint: str, data: str, data_format: str, loss: str, batch: int, seed: int, crop_ms: int) -> dict:
    import torch

    from eevact.eventdata.dataset import EventDataset, collate_padded
    from eevact.eventdata.formats import open_dataset
    from eevact.train.losses import make_loss
    from eevact.train.network import load_checkpoint

    torch.manual_seed(seed)
    torch.set_num_threads(2)
    net, meta = load_checkpoint(checkpoint)
    source = open_dataset(data, data_format)
    dataset = EventDataset(source, "train", source.encoding, crop_us=crop_ms * 1000, augment=True, seed=seed)
    dataset.set_epoch(0)
    picks = torch.linspace(0, len(dataset) - 1, min(batch, len(dataset))).long().tolist()
    frames, labels, lengths = collate_padded([dataset[i] for i in picks])

    seen = {}

    def keep_input(module, args):
        x = args[0].detach().requires_grad_(True)
        seen["x"] = x
        return (x, *args[1:])

    handle = net.fusion.register_forward_pre_hook(keep_input)
    net.train()
    parts = make_loss(loss)(net(frames.float()), labels, lengths)
    parts["loss"].backward()
    handle.remove()
    per_step = seen["x"].grad.flatten(1).norm(dim=1)
    total = torch.sqrt(sum(p.grad.pow(2).sum() for p in net.parameters() if p.grad is not None))
    steps = per_step.shape[0]
    finite = torch.isfinite(per_step)

    def number(x) -> float | None:      # JSON has no inf/NaN: an overflow is null
        x = float(x)
        return x if math.isfinite(x) else None

    return {
        "checkpoint": str(checkpoint), "fusion_unit": net.config.fusion_unit, "neuron": net.config.neuron,
        "loss": loss, "batch": len(picks), "steps": steps, "loss_value": float(parts["loss"].detach()),
        "grad_norm_total": number(total),
        "grad_norm_at_step": {str(t % steps): number(per_step[t]) for t in REPORT_STEPS if -steps <= t < steps},
        "non_finite_steps": int((~finite).sum()),
        "first_finite_step": int(finite.nonzero()[0]) if finite.any() else None,
        "grad_norm_max_finite": number(per_step[finite].max()) if finite.any() else None,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", help="a model.pt written by eevact train")
    p.add_argument("--data", required=True, help="dataset folder (its train split is used)")
    p.add_argument("--format", default="folder", help="dataset format (default folder)")
    p.add_argument("--loss", default="cem", help="loss to differentiate (default cem)")
    p.add_argument("--batch", type=int, default=8, help="recordings in the batch (default 8)")
    p.add_argument("--crop-ms", type=int, default=1000, help="training crop length in ms (default 1000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--label", default="", help="a note stored with the result (e.g. the code's commit)")
    p.add_argument("--json", help="append the result to this JSON list file")
    args = p.parse_args(argv)
    result = probe(args.checkpoint, args.data, args.format, args.loss, args.batch, args.seed, args.crop_ms)
    result = {"label": args.label, **result}
    print(json.dumps(result, indent=2, allow_nan=False))
    if args.json:
        from eevact.atomic import write_text
        path = Path(args.json)
        rows = json.loads(path.read_text()) if path.is_file() else []
        write_text(path, json.dumps(rows + [result], indent=2, allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
