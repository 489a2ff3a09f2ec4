"""Early event-based recognition evaluation (paper, section "Early Event-based Recognition").

The score function ``f(E_S)`` is evaluated after every time step ``S`` of a recording; a
sample is Top-k correct at ``S`` when its label is among the k best-scoring classes. The
metrics here take plain tensors (scores ``(T, B, n)``, labels ``(B,)``, lengths ``(B,)``)
so the float model and the integer backends are measured by the same code.

Conventions:

* Output ``t`` (0-based) has seen bins ``0..t``, so its observation time is
  ``(t + 1)·dt``.
* A recording shorter than the longest one keeps its last output (step ``length − 1``)
  for every later ``t``: after its end the system has nothing new to say, and what it
  said last stands. Steps at and after ``length`` are padding and are never read.
* Ties count against the sample: the label is Top-k correct only when fewer than ``k``
  *other* classes score at least as high as it. A network that has not yet produced any
  output (all scores equal) is therefore wrong, not lucky.
* "Mean membrane" readout: the score at ``t`` is the mean of the readout membrane over
  steps ``0..t`` (:func:`cumulative_mean`); "last membrane" readout uses ``v[t]``.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from eevact.atomic import atomic_path, write_text
from eevact.errors import InputError

#: Observation times (s) of the paper's tables.
TABLE_TIMES_S = (0.3, 0.6, 1.0, 1.5, 2.0)
READOUTS = ("mean", "last")
EVAL_JSON = "eval.json"
EVAL_PNG = "accuracy_over_time.png"


def cumulative_mean(v: torch.Tensor) -> torch.Tensor:
    """``m[t] = (1/(t+1)) · Σ_{τ≤t} v[τ]`` along the leading time axis."""
    steps = torch.arange(1, v.shape[0] + 1, dtype=v.dtype, device=v.device)
    return v.cumsum(dim=0) / steps.view(-1, *([1] * (v.dim() - 1)))


def readout_scores(v: torch.Tensor, readout: str = "mean") -> torch.Tensor:
    """Scores ``(T, B, n)`` from readout membranes by the named readout (``mean``/``last``)."""
    if readout == "mean":
        return cumulative_mean(v)
    if readout == "last":
        return v
    raise InputError(f"unknown readout {readout!r} (choose from {', '.join(READOUTS)})")


def held_scores(scores: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Scores with each sample's last valid output repeated after its recording ends."""
    t = scores.shape[0]
    lengths = torch.as_tensor(lengths, device=scores.device)
    if (lengths < 1).any() or (lengths > t).any():
        raise InputError(f"recording lengths must lie in [1, {t}] steps, got {lengths.tolist()}")
    steps = torch.arange(t, device=scores.device).unsqueeze(1)
    index = torch.minimum(steps, (lengths - 1).unsqueeze(0))           # (T, B)
    return scores.gather(0, index.unsqueeze(-1).expand_as(scores))


def topk_over_time(scores: torch.Tensor, labels: torch.Tensor, lengths: torch.Tensor,
                   ks=(1, 5)) -> dict[int, torch.Tensor]:
    """Top-k accuracy at every output update: ``{k: (T,) float64}``, averaged over samples.

    ``scores``: ``(T, B, n)``; ``labels``, ``lengths``: ``(B,)``. Sample ``b`` is correct at
    ``t`` when fewer than ``k`` other classes score ≥ its label (ties count against it),
    using its output at ``min(t, length_b − 1)``.
    """
    if scores.dim() != 3:
        raise InputError(f"scores must be (T, B, n_classes), got shape {tuple(scores.shape)}")
    labels = torch.as_tensor(labels, device=scores.device).long()
    if labels.shape != (scores.shape[1],):
        raise InputError(f"labels must be ({scores.shape[1]},), got {tuple(labels.shape)}")
    held = held_scores(scores, lengths)
    own = held.gather(2, labels.view(1, -1, 1).expand(held.shape[0], -1, 1))   # (T, B, 1)
    rivals = (held >= own).sum(dim=2) - 1                                          # (T, B)
    return {int(k): (rivals < int(k)).double().mean(dim=1) for k in ks}


def time_key(seconds: float) -> str:
    """The table's key for an observation time: ``0.3 → "0.3"``, ``1 → "1.0"``."""
    return str(float(seconds))


def early_recognition_report(scores: torch.Tensor, labels: torch.Tensor, lengths: torch.Tensor, *,
                             dt_s: float, ks=(1, 5), table_times_s=TABLE_TIMES_S,
                             params: int | None = None, synops: dict | None = None,
                             backend: str = "float", readout: str = "mean",
                             class_names: list[str] | None = None, info: dict | None = None) -> dict:
    """The evaluation as a JSON-ready dict.

    ``observation_times_s``: ``(t + 1)·dt`` for every step up to the longest recording;
    ``topk``: ``{"1": [...], "5": [...]}`` over those times; ``table``: accuracies at the
    ``table_times_s`` that lie within the longest recording; ``final``: at its last step;
    ``params``; ``synops``: per-sample ``{"macs", "acs"}`` averaged over samples (plus a
    per-layer breakdown when given); ``backend``, ``readout``, ``info``: provenance.
    """
    if dt_s <= 0:
        raise InputError(f"time step must be positive, got {dt_s} s")
    lengths = torch.as_tensor(lengths)
    t_max = int(lengths.max())
    curves = topk_over_time(scores[:t_max], labels, lengths, ks)
    table = {}
    for seconds in table_times_s:
        step = round(seconds / dt_s) - 1
        if 0 <= step < t_max:
            table[time_key(seconds)] = {str(k): float(c[step]) for k, c in curves.items()}
    report = {
        "backend": backend,
        "readout": readout,
        "n_samples": int(lengths.numel()),
        "dt_s": float(dt_s),
        "observation_times_s": [(t + 1) * dt_s for t in range(t_max)],
        "topk": {str(k): [float(a) for a in c] for k, c in curves.items()},
        "table": table,
        "final": {str(k): float(c[-1]) for k, c in curves.items()},
        "params": None if params is None else int(params),
        "synops": _plain(synops) if synops is not None else None,
    }
    if class_names is not None:
        report["class_names"] = list(class_names)
    report["info"] = dict(info or {})
    return report


def _plain(value):
    """Tensors and nested dicts of them → floats / lists, for JSON."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, torch.Tensor):
        return float(value) if value.numel() == 1 else [float(v) for v in value.flatten()]
    return value


def plot_accuracy_over_time(report: dict, path: str | Path) -> Path:
    """Accuracy-over-observation-time plot (one curve per Top-k, table times marked), PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.0), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    times = report["observation_times_s"]
    for k, curve in report["topk"].items():
        ax.plot(times, [100 * a for a in curve], label=f"Top-{k}")
    for key, accs in report["table"].items():
        ax.axvline(float(key), color="0.8", linewidth=0.8, zorder=0)
        for k, acc in accs.items():
            ax.plot(float(key), 100 * acc, "o", color="k", markersize=3)
    ax.set_xlabel("observation time (s)")
    ax.set_ylabel("accuracy (%)")
    ax.set_ylim(0, 100)
    ax.set_xlim(0, times[-1] if times else 1)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title(f"early recognition ({report['backend']}, {report['readout']} membrane)")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def write_report(report: dict, out_dir: str | Path) -> tuple[Path, Path]:
    """Writes ``eval.json`` and ``accuracy_over_time.png`` into ``out_dir`` (atomically)."""
    out_dir = Path(out_dir)
    json_path = out_dir / EVAL_JSON
    write_text(json_path, json.dumps(report, indent=2) + "\n")
    return json_path, plot_accuracy_over_time(report, out_dir / EVAL_PNG)


@torch.no_grad()
def float_scores(model, dataset, batch_size: int = 8, *, readout: str = "mean",
                 progress: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    """Runs the float model (eval mode) over a dataset of whole recordings.

    Returns ``(scores (T_max, N, n) float32, labels (N,), lengths (N,), synops)``: scores
    by the named readout, zero-padded after each recording's end; ``synops`` the per-sample
    mean ``{"macs", "acs", "layers": {name: {"macs", "acs"}}}``.
    """
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from eevact.train.dataset import collate_padded
    from eevact.train.synops import SynOpsCounter

    if batch_size < 1:
        raise InputError(f"batch size must be positive, got {batch_size}")
    if len(dataset) == 0:
        raise InputError("the evaluation split holds no recordings")
    was_training = model.training
    model.eval()
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_padded)
    chunks, all_labels, all_lengths, sums = [], [], [], None
    for frames, labels, lengths in tqdm(loader, desc="evaluate", unit="batch", disable=not progress):
        counter = SynOpsCounter(model, lengths)
        v = model(frames.float(), record=counter)
        chunks.append(readout_scores(v, readout).float())
        ops = counter.result()
        batch = {"macs": ops["macs"].sum(), "acs": ops["acs"].sum(),
                 "layers": {n: {"macs": o["macs"].sum(), "acs": o["acs"].sum()} for n, o in ops["layers"].items()}}
        sums = batch if sums is None else _add(sums, batch)
        all_labels.append(labels)
        all_lengths.append(lengths)
    model.train(was_training)
    t_max = max(c.shape[0] for c in chunks)
    scores = torch.cat([torch.nn.functional.pad(c, (0, 0, 0, 0, 0, t_max - c.shape[0])) for c in chunks], dim=1)
    n = scores.shape[1]
    return scores, torch.cat(all_labels), torch.cat(all_lengths), _scale(sums, 1.0 / n)


def _add(a, b):
    return {k: _add(a[k], b[k]) for k in a} if isinstance(a, dict) else a + b


def _scale(a, f):
    return {k: _scale(v, f) for k, v in a.items()} if isinstance(a, dict) else float(a) * f


def run_float_evaluation(model_path: str | Path, data_dir: str | Path, out_dir: str | Path,
                         batch_size: int = 8, *, readout: str = "mean", progress: bool = True) -> dict:
    """The whole float evaluation: ``model.pt`` + dataset folder → ``eval.json`` + PNG.

    Loads the checkpoint, builds the test split with the checkpoint's encoding (whole
    recordings, no augmentation), scores it, and writes the report into ``out_dir``.
    """
    from eevact.train.dataset import EventDataset, read_meta
    from eevact.train.events import Encoding
    from eevact.train.network import count_parameters, load_checkpoint

    model, checkpoint = load_checkpoint(model_path)
    meta = read_meta(data_dir)
    data_classes = list(meta["class_names"])
    if data_classes != list(checkpoint["class_names"]):
        raise InputError(f"dataset {data_dir} has classes {data_classes}, but model {model_path} "
                         f"was trained on {checkpoint['class_names']}")
    encoding = Encoding.from_dict(checkpoint["encoding"])
    dataset = EventDataset(data_dir, "test", encoding)
    scores, labels, lengths, synops = float_scores(model, dataset, batch_size, readout=readout,
                                                   progress=progress)
    report = early_recognition_report(
        scores, labels, lengths, dt_s=encoding.bin_us * 1e-6, params=count_parameters(model),
        synops=synops, backend="float", readout=readout, class_names=data_classes,
        info={"model": str(model_path), "data": str(data_dir), "split": "test"})
    write_report(report, out_dir)
    return report
