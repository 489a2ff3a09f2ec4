"""Float backend of the early-recognition evaluation: the PyTorch model's scores.

The metrics, the table and the plots are the framework's (:mod:`eevact.early.evaluate`),
shared with the integer backends; this module only runs the float network over a test
split and hands its scores, labels, lengths and SynOps to them.
"""
from __future__ import annotations

from pathlib import Path

import torch

from eevact.early.evaluate import (DEFAULT_KS, READOUTS, early_recognition_report, readout_scores,
                                   write_report)
from eevact.errors import InputError


@torch.no_grad()
def float_outputs(model, dataset, batch_size: int = 8, *, readouts=("mean",),
                  progress: bool = True, count_synops: bool = True
                  ) -> tuple[dict, torch.Tensor, torch.Tensor, dict | None, dict | None]:
    """Runs the float model (eval mode) once over a dataset of whole recordings.

    The batches run on the model's device. Returns ``(scores, labels (N,), lengths (N,),
    synops, synops_over_time)`` on the CPU: ``scores``
    maps each of ``readouts`` to ``(T_max, N, n)`` float32 scores, zero-padded after each
    recording's end, all from the same forward pass; ``synops`` the per-sample mean
    ``{"macs", "acs", "layers": {name: {"macs", "acs"}}}``; ``synops_over_time`` the
    per-sample mean cumulative counts ``{"macs": (T_max,), "acs": (T_max,)}`` float64
    (module docstring). ``count_synops=False`` skips the counting (both None): on the tiny
    net it takes three quarters of the time, and scores alone need none of it.
    """
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from eevact.eventdata.dataset import collate_padded
    from eevact.early.synops import SynOpsCounter

    if batch_size < 1:
        raise InputError(f"batch size must be positive, got {batch_size}")
    readouts = tuple(dict.fromkeys(readouts))
    for readout in readouts:
        if readout not in READOUTS:
            raise InputError(f"unknown readout {readout!r} (choose from {', '.join(READOUTS)})")
    if len(dataset) == 0:
        raise InputError("the evaluation split holds no recordings")
    was_training = model.training
    model.eval()
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_padded)
    chunks = {r: [] for r in readouts}
    all_labels, all_lengths, sums, curves = [], [], None, []
    device = next(model.parameters()).device
    for frames, labels, lengths in tqdm(loader, desc="evaluate", unit="batch", disable=not progress):
        all_labels.append(labels)
        all_lengths.append(lengths)
        counter = SynOpsCounter(model, lengths.to(device)) if count_synops else None
        v = model(frames.to(device).float(), record=counter if counter is not None else False)
        for readout in readouts:
            chunks[readout].append(readout_scores(v, readout).float().cpu())
        if counter is None:
            continue
        ops = counter.result()
        batch = {"macs": ops["macs"].sum(), "acs": ops["acs"].sum(),
                 "layers": {n: {"macs": o["macs"].sum(), "acs": o["acs"].sum()} for n, o in ops["layers"].items()}}
        sums = batch if sums is None else _add(sums, batch)
        curves.append({key: ops[f"{key}_over_time"].sum(dim=1).cpu() for key in ("macs", "acs")})
    model.train(was_training)
    t_max = max(c.shape[0] for c in chunks[readouts[0]])
    scores = {r: torch.cat([torch.nn.functional.pad(c, (0, 0, 0, 0, 0, t_max - c.shape[0])) for c in cs], dim=1)
              for r, cs in chunks.items()}
    if not count_synops:
        return scores, torch.cat(all_labels), torch.cat(all_lengths), None, None
    n = sum(int(x.numel()) for x in all_labels)
    # a batch's counts stop growing at its end: pad each batch's curve with its last value
    over_time = {key: sum(torch.cat([c[key], c[key][-1:].expand(t_max - c[key].shape[0])]) for c in curves) / n
                 for key in ("macs", "acs")}
    return scores, torch.cat(all_labels), torch.cat(all_lengths), _scale(sums, 1.0 / n), over_time


def float_scores(model, dataset, batch_size: int = 8, *, readout: str = "mean",
                 progress: bool = True, count_synops: bool = True
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict | None]:
    """:func:`float_outputs` for one readout: ``(scores (T_max, N, n), labels, lengths, synops)``."""
    scores, labels, lengths, synops, _ = float_outputs(model, dataset, batch_size, readouts=(readout,),
                                                       progress=progress, count_synops=count_synops)
    return scores[readout], labels, lengths, synops


def _add(a, b):
    return {k: _add(a[k], b[k]) for k in a} if isinstance(a, dict) else a + b


def _scale(a, f):
    return {k: _scale(v, f) for k, v in a.items()} if isinstance(a, dict) else float(a) * f


def resolve_device(name: str) -> torch.device:
    """``"auto"`` (CUDA when available, else CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise InputError(f"unknown device {name!r} (auto, cpu, cuda or cuda:N)") from None
    if device.type not in ("cpu", "cuda"):
        raise InputError(f"device {name!r} not supported (auto, cpu, cuda or cuda:N)")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {name!r} requested but CUDA is not available")
    return device


def evaluate_checkpoint(model_path: str | Path, data_dir: str | Path, *, readouts=("mean",),
                        batch_size: int = 8, progress: bool = True, data_format: str = "folder",
                        ks=DEFAULT_KS, device: str = "cpu", scores_out: dict | None = None
                        ) -> dict[str, dict]:
    """Float evaluation of ``model.pt`` on a dataset's test split, one report per readout.

    Loads the checkpoint, opens the dataset in ``data_format``
    (:func:`eevact.eventdata.formats.open_dataset`), builds the test split with the
    checkpoint's encoding (whole recordings, no augmentation), runs the network once and
    returns ``{readout: report}`` (:func:`early_recognition_report`); writes nothing.
    ``device``: where the network runs (:func:`resolve_device`); the metrics do not depend on it
    beyond float rounding. ``scores_out``: a dict that receives each readout's scores
    ``(T, N, n)`` (for comparing predictions with an integer network).
    """
    from eevact.eventdata.dataset import EventDataset
    from eevact.eventdata.events import Encoding
    from eevact.eventdata.formats import open_dataset
    from eevact.train.network import count_parameters, load_checkpoint

    dev = resolve_device(device)
    model, checkpoint = load_checkpoint(model_path)
    source = open_dataset(data_dir, data_format)
    data_classes = list(source.class_names)
    if data_classes != list(checkpoint["class_names"]):
        raise InputError(f"dataset {data_dir} has classes {data_classes}, but model {model_path} "
                         f"was trained on {checkpoint['class_names']}")
    encoding = Encoding.from_dict(checkpoint["encoding"])
    dataset = EventDataset(source, "test", encoding)
    scores, labels, lengths, synops, over_time = float_outputs(model.to(dev), dataset, batch_size,
                                                               readouts=readouts, progress=progress)
    if scores_out is not None:
        scores_out.update(scores)
    params = count_parameters(model)
    info = {"model": str(model_path), "data": str(data_dir), "format": data_format, "split": "test"}
    return {readout: early_recognition_report(
        s, labels, lengths, dt_s=encoding.bin_us * 1e-6, ks=ks, params=params, synops=synops,
        synops_over_time=over_time, backend="float", readout=readout, class_names=data_classes, info=info)
        for readout, s in scores.items()}


def run_float_evaluation(model_path: str | Path, data_dir: str | Path, out_dir: str | Path,
                         batch_size: int = 8, *, readout: str = "mean", progress: bool = True,
                         data_format: str = "folder") -> dict:
    """The whole float evaluation: ``model.pt`` + dataset → ``eval.json`` + PNG in ``out_dir``.

    :func:`evaluate_checkpoint` for the one ``readout``, then :func:`write_report`.
    """
    report = evaluate_checkpoint(model_path, data_dir, readouts=(readout,), batch_size=batch_size,
                                 progress=progress, data_format=data_format)[readout]
    write_report(report, out_dir)
    return report
