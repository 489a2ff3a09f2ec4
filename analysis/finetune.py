"""Quantization-aware fine-tuning: train a float model through its own integer network.

:func:`finetune` starts from a trained ``model.pt`` and trains it with the forward pass of
:class:`eevact.analysis.fakequant.FakeQuantNet` at the given widths: every batch is quantized by
``export-lava``'s own quantizer and run by the bit-exact integer reference (weights,
decays, thresholds, gates and the pipeline's delays all as on the chip), and the gradient is
the float units' (straight-through). The loop is :func:`eevact.train.training.train_model`'s
(Adam, cosine decay, gradient clipping, augmentation, resume, ``torchrun``), with the
optimisation defaults of :data:`FINETUNE_DEFAULTS`.

The written ``model.pt`` records the widths under ``metadata["finetune"]``; ``export-lava``
and ``eevact evaluate --backend fixed`` quantize such a model at those widths unless told
otherwise, so they produce exactly the integers the last fine-tuning step's forward pass used
for the same weights. Fine-tuning runs on the CPU (the integer reference is a CPU
interpreter); a batch costs one recorded reference run plus the float units' backward pass.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

from eevact.errors import InputError
from eevact.quantize.widths import Widths

#: Shorter and gentler than training: the weights are already trained.
FINETUNE_DEFAULTS = {"epochs": 4, "lr": 1e-3}


def finetune(model: str | Path, data_dir: str | Path, out_dir: str | Path, widths: Widths, *,
             epochs: int | None = None, lr: float | None = None, batch_size: int | None = None,
             crop_ms: float | None = None, loss: str = "cem", tet_every: int | None = None,
             seed: int = 0, threads: int = 2, workers: int = 0, resume: bool = False,
             data_format: str = "folder", log: Callable[[str], None] | None = None,
             progress: bool = True) -> Path:
    """Fine-tunes ``model`` (a float ``model.pt``) at ``widths`` on the train split of
    ``data_dir``; writes ``out_dir/model.pt``, ``train_log.json``, ``train_state.pt``
    (:func:`eevact.train.training.train_model`) and returns the model's path. Batch size and
    crop default to the checkpoint's training preset. ``resume``: continue after the last
    finished epoch of ``out_dir/train_state.pt`` (the same settings, epochs included: the
    result is bit for bit that of a run never interrupted); with no ``train_state.pt`` there,
    ``log`` gets the one line ``nothing to resume in OUT (no train_state.pt): fine-tuning
    MODEL from its start`` and the fine-tuning starts from ``model``, as without ``resume``."""
    from eevact.quantize.convert import sha256_of
    from eevact.analysis.fakequant import FakeQuantNet
    from eevact.train.network import load_checkpoint
    from eevact.train.training import STATE_FILE, TRAIN_PRESETS, Start, train_model

    model = Path(model)
    _, checkpoint = load_checkpoint(model)
    preset = checkpoint["metadata"].get("preset", "tiny")
    if preset not in TRAIN_PRESETS:
        raise InputError(f"model checkpoint {model} names an unknown training preset {preset!r}")
    class_names, encoding = list(checkpoint["class_names"]), dict(checkpoint["encoding"])
    source = {"source": str(model), "source_sha256": sha256_of(model), "widths": widths.to_dict()}
    start = Start(checkpoint=model,
                  wrap=lambda net: FakeQuantNet(net, widths, class_names, encoding),
                  settings={"widths": widths.to_dict()},
                  metadata={"finetune": source})
    if resume and not (Path(out_dir) / STATE_FILE).is_file():
        # said here, naming where it starts, rather than train_model's "training from the
        # start"; under torchrun by rank 0 alone, as train_model's messages are
        if log is not None and int(os.environ.get("RANK", "0")) == 0:
            log(f"nothing to resume in {out_dir} (no {STATE_FILE}): fine-tuning {model} from its start")
        resume = False
    return train_model(data_dir, preset=preset, out_dir=out_dir, seed=seed,
                       epochs=FINETUNE_DEFAULTS["epochs"] if epochs is None else epochs,
                       lr=FINETUNE_DEFAULTS["lr"] if lr is None else lr, batch_size=batch_size,
                       crop_ms=crop_ms, loss=loss, tet_every=tet_every, data_format=data_format,
                       device="cpu", threads=threads, workers=workers, resume=resume, log=log,
                       progress=progress, from_model=start)

