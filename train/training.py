"""Training the float two-stream network with the CEM loss (paper, "Classification layer and loss").

``L_CEM = CE((1/T)·Σ_t v[t], y)``: cross-entropy of the readout membrane averaged over the
valid (unpadded) steps of each training crop. Adam, cosine learning-rate decay per batch,
gradient-norm clipping, augmentation on. A run is deterministic for a given seed: the
model initialisation, dropout and DataLoader shuffling draw from seeded generators, the
dataset's crops and augmentations from its own ``seed``/``set_epoch``; the global torch
RNG, thread count and determinism flag are restored when training returns.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import time
import tomllib
from pathlib import Path
from typing import Callable

import torch
from torch.nn import functional as F

import eevact
from eevact.atomic import write_text
from eevact.errors import InputError
from eevact.train.network import TwoStreamNet, count_parameters, preset_config, save_checkpoint
from eevact.train.synops import valid_steps

#: Optimisation defaults per preset. ``tiny``: sized so the default synthetic benchmark
#: trains in a few minutes on 2 CPU cores; ``paper``: the paper's 80 epochs.
TRAIN_PRESETS: dict[str, dict] = {
    "tiny": {"epochs": 16, "batch_size": 8, "lr": 1e-2, "crop_ms": 1000},
    "paper": {"epochs": 80, "batch_size": 16, "lr": 1e-3, "crop_ms": 1000},
}
TRAIN_KEYS = ("epochs", "batch_size", "lr", "crop_ms")
GRAD_CLIP_NORM = 1.0
#: Target std of the fusion layer's input current at init, in units of its threshold.
FUSION_CURRENT_STD = 2.0
MODEL_FILE = "model.pt"
LOG_FILE = "train_log.json"


def mean_membrane(v: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Mean of ``v (T, B, n)`` over each sample's valid steps → ``(B, n)``."""
    mask = valid_steps(lengths, v.shape[0], v.shape[1], device=v.device).unsqueeze(-1)
    return (v * mask).sum(dim=0) / lengths.clamp(min=1).unsqueeze(-1).to(v.dtype)


def cem_loss(v: torch.Tensor, labels: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """``CE(mean_t v[t], y)``, averaged over the batch."""
    return F.cross_entropy(mean_membrane(v, lengths), labels)


@torch.no_grad()
def calibrate_fusion(model: TwoStreamNet, frames: torch.Tensor, lengths: torch.Tensor,
                     target: float = FUSION_CURRENT_STD) -> float:
    """Data-dependent init (LSUV style) of the one synapse layer without batch norm before a PLIF.

    The conv layers are normalised by BN, but the fusion layer sees a few percent of
    spiking inputs through default-initialised weights, so its current is far below
    threshold and the readout would start from silence. This rescales
    ``fusion.linear.weight`` so that its weighted input ``W·s`` over the valid steps of a
    batch has standard deviation ``target · θ``; returns the factor applied. Runs in
    training mode (batch statistics, as the first training step sees them); BN running
    statistics and the RNG state are left as they were.
    """
    buffers = {k: b.clone() for k, b in model.named_buffers()}
    was_training = model.training
    model.train()
    with torch.random.fork_rng(devices=[]):
        _, inputs = model(frames.float(), record=True)
    current = inputs["fusion.linear"] @ model.fusion.linear.weight.T     # the part the factor scales
    mask = valid_steps(lengths, *current.shape[:2], device=current.device)
    std = float(current[mask].std())
    factor = target * float(model.fusion.plif.theta) / std if std > 0 else 1.0
    model.fusion.linear.weight.mul_(factor)
    for k, b in model.named_buffers():
        b.copy_(buffers[k])
    model.train(was_training)
    return factor


def load_train_config(path: str | Path) -> dict:
    """Reads a run config TOML: optional ``preset = "..."``, ``[network]`` (NetworkConfig
    fields) and ``[train]`` (``epochs``, ``batch_size``, ``lr``, ``crop_ms``)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"config file {path} does not exist") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"config file {path} is not valid TOML ({exc})") from None
    unknown = sorted(set(data) - {"preset", "network", "train"})
    if unknown:
        raise InputError(f"config file {path}: unknown key(s) {', '.join(unknown)} (known: preset, network, train)")
    for table in ("network", "train"):
        if not isinstance(data.get(table, {}), dict):
            raise InputError(f"config file {path}: [{table}] must be a table")
    bad = sorted(set(data.get("train", {})) - set(TRAIN_KEYS))
    if bad:
        raise InputError(f"config file {path}: unknown [train] key(s) {', '.join(bad)} (known: {', '.join(TRAIN_KEYS)})")
    if "preset" in data and not isinstance(data["preset"], str):
        raise InputError(f"config file {path}: preset must be a string")
    return {"preset": data.get("preset"), "network": dict(data.get("network", {})),
            "train": dict(data.get("train", {}))}


def dataset_fingerprint(data_dir: str | Path) -> str:
    """sha256 over the dataset's ``index.csv`` and ``dataset.json`` (which recordings, which labels)."""
    h = hashlib.sha256()
    for name in ("index.csv", "dataset.json"):
        p = Path(data_dir) / name
        if p.is_file():
            h.update(name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@contextlib.contextmanager
def _torch_settings(threads: int):
    """Deterministic ``threads``-thread torch with a private copy of the CPU RNG inside;
    the caller's threads, determinism flag and RNG state after."""
    old_threads = torch.get_num_threads()
    old_det = torch.are_deterministic_algorithms_enabled()
    old_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    with torch.random.fork_rng(devices=[]):
        torch.set_num_threads(threads)
        # warn_only: an op without a deterministic kernel warns instead of failing the run.
        torch.use_deterministic_algorithms(True, warn_only=True)
        try:
            yield
        finally:
            torch.set_num_threads(old_threads)
            torch.use_deterministic_algorithms(old_det, warn_only=old_warn)


def _check_positive(name: str, value, kind=int):
    if value is None or isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0 \
            or (kind is int and int(value) != value):
        raise InputError(f"{name} must be a positive {'integer' if kind is int else 'number'}, got {value!r}")
    return kind(value)


def _device(name: str) -> torch.device:
    try:
        device = torch.device(name)
    except RuntimeError:
        raise InputError(f"unknown device {name!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {name!r} requested but CUDA is not available")
    return device


def train_model(data_dir: str | Path, *, preset: str = "tiny", out_dir: str | Path, seed: int = 0,
                epochs: int | None = None, batch_size: int | None = None, lr: float | None = None,
                crop_ms: float | None = None, network: dict | None = None, device: str = "cpu",
                threads: int = 2, log: Callable[[str], None] | None = None,
                progress: bool = True) -> Path:
    """Trains a float model on ``data_dir``'s train split and writes ``out_dir/model.pt``.

    ``preset`` picks the network widths (:data:`eevact.train.network.PRESETS`) and the
    optimisation defaults (:data:`TRAIN_PRESETS`); ``epochs``, ``batch_size``, ``lr``,
    ``crop_ms`` override the latter, ``network`` (NetworkConfig fields) the former. The
    input size, channel count and class count always come from the dataset. Every epoch
    is appended to ``out_dir/train_log.json``. Returns the path of ``model.pt``.
    """
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from eevact.train.dataset import EventDataset, collate_padded, read_meta
    from eevact.train.events import Encoding

    if preset not in TRAIN_PRESETS:
        raise InputError(f"unknown preset {preset!r} (choose from {', '.join(TRAIN_PRESETS)})")
    defaults = TRAIN_PRESETS[preset]
    epochs = _check_positive("epochs", defaults["epochs"] if epochs is None else epochs)
    batch_size = _check_positive("batch size", defaults["batch_size"] if batch_size is None else batch_size)
    lr = _check_positive("learning rate", defaults["lr"] if lr is None else lr, float)
    crop_ms = _check_positive("crop length (ms)", defaults["crop_ms"] if crop_ms is None else crop_ms, float)
    threads = _check_positive("threads", threads)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise InputError(f"seed must be an integer, got {seed!r}")
    dev = _device(device)
    say = log or (lambda msg: None)

    data_dir, out_dir = Path(data_dir), Path(out_dir)
    if not data_dir.is_dir():
        raise InputError(f"dataset folder {data_dir} does not exist")
    meta = read_meta(data_dir)
    class_names = list(meta["class_names"])
    encoding = Encoding.from_dict(meta["encoding"])
    frame_shape = tuple(encoding.frame_shape)
    derived = {"in_channels": frame_shape[0], "input_size": list(frame_shape[1:]),
               "n_classes": len(class_names)}
    overrides = dict(network or {})
    for key, value in derived.items():
        given = overrides.get(key, value)
        if (list(given) if isinstance(given, (list, tuple)) else given) != value:
            raise InputError(f"network {key} = {given!r} contradicts the dataset {data_dir} "
                             f"({value!r}); it is taken from the data")
    config = preset_config(preset).replace(**{**overrides, **derived})

    with _torch_settings(threads):
        torch.manual_seed(seed)
        model = TwoStreamNet(config).to(dev)
        dataset = EventDataset(data_dir, "train", encoding, crop_us=int(round(crop_ms * 1000)),
                               augment=True, seed=seed)
        if len(dataset) == 0:
            raise InputError(f"dataset {data_dir} has no recordings in its train split")
        loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, collate_fn=collate_padded,
                            generator=torch.Generator().manual_seed(seed))
        dataset.set_epoch(0)
        spread = torch.linspace(0, len(dataset) - 1, min(batch_size, len(dataset))).long().tolist()
        frames, _, lengths = collate_padded([dataset[i] for i in spread])
        calibrate_fusion(model, frames.to(dev), lengths.to(dev))
        optimizer = torch.optim.Adam(model.parameters(), lr=lr)
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=epochs * len(loader))
        say(f"training {preset} ({count_parameters(model):,} parameters) on {len(dataset)} "
            f"recordings, {epochs} epochs")
        history = []
        for epoch in range(epochs):
            dataset.set_epoch(epoch)
            model.train()
            started = time.monotonic()
            total_loss, correct, seen = 0.0, 0, 0
            bar = tqdm(loader, desc=f"epoch {epoch + 1}/{epochs}", unit="batch", disable=not progress,
                       leave=False)
            for frames, labels, lengths in bar:
                frames, labels, lengths = frames.to(dev), labels.to(dev), lengths.to(dev)
                v = model(frames.float())
                loss = cem_loss(v, labels, lengths)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), GRAD_CLIP_NORM)
                optimizer.step()
                scheduler.step()
                n = labels.numel()
                total_loss += loss.item() * n
                correct += int((mean_membrane(v.detach(), lengths).argmax(dim=1) == labels).sum())
                seen += n
                bar.set_postfix(loss=f"{total_loss / seen:.3f}", acc=f"{correct / seen:.3f}")
            if not math.isfinite(total_loss):
                raise InputError(f"training diverged in epoch {epoch + 1} (loss {total_loss}); "
                                 f"try a lower learning rate than {lr}")
            history.append({"epoch": epoch + 1, "loss": total_loss / seen, "train_acc": correct / seen,
                            "lr": optimizer.param_groups[0]["lr"],
                            "seconds": round(time.monotonic() - started, 3)})
            write_text(out_dir / LOG_FILE, json.dumps(history, indent=2) + "\n")
            say(f"epoch {epoch + 1}/{epochs}: loss {history[-1]['loss']:.4f}, "
                f"train acc {history[-1]['train_acc']:.3f}")

    metadata = {
        "eevact_version": eevact.__version__, "torch_version": torch.__version__,
        "preset": preset, "seed": seed, "epochs": epochs, "batch_size": batch_size, "lr": lr,
        "crop_ms": crop_ms, "final_train_acc": history[-1]["train_acc"],
        "final_train_loss": history[-1]["loss"], "train_samples": len(dataset),
        "parameters": count_parameters(model), "data_dir": str(data_dir.resolve()),
        "dataset_sha256": dataset_fingerprint(data_dir),
    }
    return save_checkpoint(out_dir / MODEL_FILE, model.cpu(), config, class_names,
                           encoding.to_dict(), metadata)
