"""Training the float two-stream network (paper, "Classification layer and loss", "Dataset and Setup").

The loss is CEM, TET or their sum Comb on the LI readout membrane (:mod:`eevact.train.losses`);
Adam, cosine learning-rate decay per batch, gradient-norm clipping (``GRAD_CLIP_NORM``),
augmentation on (random shift, zoom, horizontal flip, :mod:`eevact.eventdata.dataset`), random
``crop_ms`` training crops, the network's dropout after each spiking layer.

Reproducibility: a run is a function of its settings and seed. The model initialisation
and dropout draw from the seeded torch RNG; the crop and augmentation of item ``i`` in
epoch ``e`` from a generator seeded with ``(seed, e, i)``; the order of the items from a
``(seed + e)``-seeded permutation (:class:`EpochSampler`). None of these depend on the
DataLoader worker count, so ``workers`` changes speed, not results. The global torch RNG,
thread count and determinism flag are restored when training returns.

Resume: ``out_dir/train_state.pt`` (written atomically after every epoch) holds the model,
optimizer, scheduler, RNG states, history and settings; ``resume=True`` continues after the
last finished epoch and gives the same weights as an uninterrupted run.

Distributed (``torchrun``; ``WORLD_SIZE > 1`` in the environment): one process per GPU or
CPU slot, gloo on CPU, nccl on CUDA. Each process trains on its own ``1/WORLD_SIZE`` share
of every epoch (a ``DistributedSampler`` split of the same permutation) with ``batch_size``
samples per step, so the global batch is ``batch_size · WORLD_SIZE``; DistributedDataParallel
averages the gradients. Batch-norm statistics are per process (rank 0's running statistics
are the ones kept) except on CUDA, where BN becomes SyncBatchNorm. Rank 0 alone writes files
and shows the progress bar; the logged loss and accuracy are over all processes.
"""
from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import math
import os
import random
import time
import tomllib
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler

import eevact
from eevact.atomic import atomic_path, write_text
from eevact.paths import recorded_path
from eevact.errors import InputError
from eevact.eventdata.events import positive_int
from eevact.train.losses import DEFAULT_TET_EVERY, LOSSES, cem_loss, make_loss, mean_membrane
from eevact.train.network import TwoStreamNet, count_parameters, network_config, plain, save_checkpoint
from eevact.early.synops import valid_steps
from eevact.eventdata.stream_windows import StreamWindows
from eevact.train.stream_objective import STREAM_KEYS, StreamTraining, drop_background, stream_loss

__all__ = ["TRAIN_PRESETS", "TRAIN_KEYS", "EVAL_KEYS", "READOUTS", "ENCODING_KEYS", "EpochSampler",
           "calibrate_fusion", "calibration_batch", "cem_loss", "load_train_config",
           "mean_membrane", "train_model"]

#: Optimisation defaults per preset. ``tiny``: sized so the default synthetic benchmark
#: trains in a few minutes on 2 CPU cores; ``paper``: the paper's 80 epochs.
TRAIN_PRESETS: dict[str, dict] = {
    "tiny": {"epochs": 16, "batch_size": 8, "lr": 1e-2, "crop_ms": 1000},
    "paper": {"epochs": 80, "batch_size": 16, "lr": 1e-3, "crop_ms": 1000},
}
#: Keys of a run config's ``[train]`` table (and the matching train_model arguments).
TRAIN_KEYS = ("epochs", "batch_size", "lr", "crop_ms", "loss", "tet_every", "workers")
#: Keys of ``[eval]``: ``readout`` is how evaluation reads the membrane (``READOUTS``).
EVAL_KEYS = ("readout",)
READOUTS = ("mean", "last")
#: Encoding fields a run may override on top of the dataset's encoding (``[encoding]``).
ENCODING_KEYS = ("bin_us", "max_count", "crop_size", "downsample")
CONFIG_KEYS = ("name", "preset", "network", "train", "eval", "encoding", "streams")
GRAD_CLIP_NORM = 1.0
#: Target std of the fusion layer's input current at init, in units of its threshold.
FUSION_CURRENT_STD = 2.0
MODEL_FILE = "model.pt"
LOG_FILE = "train_log.json"
STATE_FILE = "train_state.pt"
STATE_FORMAT = "eevact-train-state/1"
#: Seconds a process waits in a collective for the others before failing (a crashed rank
#: must not leave the rest hanging); ``EEVACT_DIST_TIMEOUT_S`` overrides it.
DIST_TIMEOUT_S = 300


def _fusion_threshold(model: TwoStreamNet) -> float:
    """Firing threshold of the fusion layer's units: the spiking neuron's ``theta`` (dense
    unit; the mean for per-channel thresholds), the gated units' mean threshold, else the
    config's ``theta``."""
    for holder in (getattr(model.fusion, "neuron", None), model.fusion):
        theta = getattr(holder, "theta", None)
        if isinstance(theta, torch.Tensor):
            return float(theta.detach().float().mean())
        if isinstance(theta, (int, float)):
            return float(theta)
    return float(model.config.theta)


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
    devices = [frames.device.index or 0] if frames.device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        _, inputs = model(frames.float(), record=True)
    current = inputs["fusion.linear"] @ model.fusion.linear.weight.T     # the part the factor scales
    mask = valid_steps(lengths, *current.shape[:2], device=current.device)
    std = float(current[mask].std())
    factor = target * _fusion_threshold(model) / std if std > 0 else 1.0
    model.fusion.linear.weight.mul_(factor)
    for k, b in model.named_buffers():
        b.copy_(buffers[k])
    model.train(was_training)
    return factor


def clipped_step(parameters, optimizer: torch.optim.Optimizer, max_norm: float = GRAD_CLIP_NORM) -> bool:
    """Clips the gradients to total norm ``max_norm`` and steps ``optimizer``; returns True.

    A gradient whose norm is not finite (an overflow through hundreds of recurrent steps)
    would turn every weight into NaN through the clip's ``max_norm / inf`` factor; such a
    step is skipped instead, its gradients dropped, and False returned, as
    ``torch.amp.GradScaler`` does. Under DDP every rank sees the same averaged gradient, so
    all ranks skip together.
    """
    norm = torch.nn.utils.clip_grad_norm_(list(parameters), max_norm)
    if not bool(torch.isfinite(norm)):
        optimizer.zero_grad(set_to_none=True)
        return False
    optimizer.step()
    return True


def calibration_batch(dataset, batch_size: int, collate=None):
    """The batch :func:`calibrate_fusion` sees: ``min(batch_size, N)`` items spread evenly
    over the dataset, epoch 0's crops; ``collate`` (default :func:`collate_padded`'s
    ``(frames, labels, lengths)``) batches them."""
    from eevact.eventdata.dataset import collate_padded
    dataset.set_epoch(0)
    spread = torch.linspace(0, len(dataset) - 1, min(batch_size, len(dataset))).long().tolist()
    return (collate or collate_padded)([dataset[i] for i in spread])


def _clip_batch(items):
    """Clips as a training batch ``(frames, labels, lengths, starts = 0)``."""
    from eevact.eventdata.dataset import collate_padded
    frames, labels, lengths = collate_padded(items)
    return frames, labels, lengths, torch.zeros_like(lengths)


def _window_batch(items):
    """Stream windows as a training batch ``(frames, labels, lengths = T, starts = onsets)``."""
    from eevact.eventdata.stream_windows import collate_windows
    frames, labels, onsets = collate_windows(items)
    return frames, labels, torch.full_like(labels, frames.shape[0]), onsets


class _StreamSource:
    """What training reads of a stream folder: its classes, encoding and fingerprint (sha256
    over ``streams.json`` and every segment list, names and bytes)."""

    def __init__(self, root):
        from eevact.eventdata.events import Encoding
        from eevact.eventdata.streams import read_streams

        self.root = Path(root)
        meta, self.entries = read_streams(root)
        self.class_names = list(meta["class_names"])
        self.encoding = Encoding.from_dict(meta["encoding"])

    def fingerprint(self) -> str:
        import hashlib
        from eevact.eventdata.streams import META_FILE
        h = hashlib.sha256()
        for p in [self.root / META_FILE, *(e["segments"] for e in self.entries)]:
            h.update(Path(p).name.encode())
            h.update(Path(p).read_bytes())
        return h.hexdigest()


def load_train_config(path: str | Path) -> dict:
    """Reads a run config TOML into ``{"name", "preset", "network", "train", "eval", "encoding",
    "streams"}``.

    ``name`` (str, a label such as the paper's "Two-Path PLIF + EGRU") and ``preset`` (str)
    are optional top-level keys (None when absent); ``[network]`` holds NetworkConfig
    fields (checked when the network is built), ``[train]`` :data:`TRAIN_KEYS`,
    ``[eval]`` :data:`EVAL_KEYS`, ``[encoding]`` :data:`ENCODING_KEYS`, ``[streams]``
    :data:`~eevact.train.stream_objective.STREAM_KEYS` (how ``train --streams`` trains;
    absent tables: {}).
    Unknown keys raise InputError naming the file.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"config file {path} does not exist") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"config file {path} is not valid TOML ({exc})") from None
    unknown = sorted(set(data) - set(CONFIG_KEYS))
    if unknown:
        raise InputError(f"config file {path}: unknown key(s) {', '.join(unknown)} "
                         f"(known: {', '.join(CONFIG_KEYS)})")
    for key in ("name", "preset"):
        if key in data and not isinstance(data[key], str):
            raise InputError(f"config file {path}: {key} must be a string")
    out = {"name": data.get("name"), "preset": data.get("preset")}
    for table, known in (("network", None), ("train", TRAIN_KEYS), ("eval", EVAL_KEYS),
                         ("encoding", ENCODING_KEYS), ("streams", STREAM_KEYS)):
        value = data.get(table, {})
        if not isinstance(value, dict):
            raise InputError(f"config file {path}: [{table}] must be a table")
        bad = sorted(set(value) - set(known)) if known else []
        if bad:
            raise InputError(f"config file {path}: unknown [{table}] key(s) {', '.join(bad)} "
                             f"(known: {', '.join(known)})")
        out[table] = dict(value)
    if "loss" in out["train"] and out["train"]["loss"] not in LOSSES:
        raise InputError(f"config file {path}: [train] loss {out['train']['loss']!r} is not one of "
                         f"{', '.join(LOSSES)}")
    if "readout" in out["eval"] and out["eval"]["readout"] not in READOUTS:
        raise InputError(f"config file {path}: [eval] readout {out['eval']['readout']!r} is not one of "
                         f"{', '.join(READOUTS)}")
    return out


def _resolve_encoding(base, overrides: dict | None):
    from eevact.eventdata.events import Encoding
    overrides = dict(overrides or {})
    bad = sorted(set(overrides) - set(ENCODING_KEYS))
    if bad:
        raise InputError(f"encoding override(s) {', '.join(bad)} not allowed (allowed: {', '.join(ENCODING_KEYS)})")
    return Encoding.from_dict({**base.to_dict(), **overrides})


@dataclasses.dataclass(frozen=True)
class Start:
    """Fine-tuning instead of training from scratch: begin from the trained ``checkpoint``
    (its network, encoding, classes and weights; no calibration) and train the module that
    ``wrap(net)`` returns, whose parameters must be the network's own (a fake-quantized
    view of it, :class:`eevact.analysis.fakequant.FakeQuantNet`). ``settings``: what ``wrap``
    depends on, recorded in ``train_state.pt`` (a resume must match them); ``metadata``:
    added to the written ``model.pt``'s metadata."""
    checkpoint: Path
    wrap: Callable
    settings: dict
    metadata: dict


def _check_positive(name: str, value, kind=int):
    if value is None or isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0 \
            or (kind is int and int(value) != value):
        raise InputError(f"{name} must be a positive {'integer' if kind is int else 'number'}, got {value!r}")
    return kind(value)


@dataclasses.dataclass(frozen=True)
class _Dist:
    """This process's place in a torchrun job (rank 0 of 1 outside one)."""
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value in (None, ""):
        return default
    try:
        return int(value)
    except ValueError:
        raise InputError(f"environment variable {name}={value!r} is not an integer") from None


def torchrun_launch() -> _Dist:
    """This process's rank, world size and local rank, from torchrun's environment
    (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``); rank 0 of 1 outside a torchrun job."""
    world = _env_int("WORLD_SIZE", 1)
    if world <= 1:
        return _Dist()
    return _Dist(_env_int("RANK", 0), world, _env_int("LOCAL_RANK", 0))


def _device(name: str, launch: _Dist) -> torch.device:
    """:func:`~eevact.train.float_eval.resolve_device`, with a CUDA device pinned to an index:
    under torchrun ``"cuda"`` means ``cuda:LOCAL_RANK``."""
    from eevact.train.float_eval import resolve_device

    device = resolve_device(name)
    if device.type == "cuda":
        index = device.index if device.index is not None else (launch.local_rank if launch.world > 1 else
                                                                torch.cuda.current_device())
        if index >= torch.cuda.device_count():
            raise InputError(f"device cuda:{index} requested but only {torch.cuda.device_count()} GPU(s) exist")
        device = torch.device("cuda", index)
    return device


@contextlib.contextmanager
def torch_settings(threads: int, device: torch.device):
    """Deterministic ``threads``-thread torch with a private copy of the RNG (CPU, and the
    CUDA device in use) inside; the caller's threads, determinism flag and RNG state after."""
    old_threads = torch.get_num_threads()
    old_det = torch.are_deterministic_algorithms_enabled()
    old_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    with torch.random.fork_rng(devices=[device.index] if device.type == "cuda" else []):
        torch.set_num_threads(threads)
        # warn_only: an op without a deterministic kernel warns instead of failing the run.
        torch.use_deterministic_algorithms(True, warn_only=True)
        try:
            yield
        finally:
            torch.set_num_threads(old_threads)
            torch.use_deterministic_algorithms(old_det, warn_only=old_warn)


class EpochSampler(DistributedSampler):
    """A :class:`~torch.utils.data.DistributedSampler` (the ``(seed + epoch)``-seeded
    permutation of the items, padded to a multiple of ``num_replicas`` by repeating its
    start; rank ``r`` takes positions ``r, r + R, r + 2R, …``) that yields ``(epoch, index)``
    pairs, so that DataLoader workers (persistent or not) encode epoch ``epoch``'s crop and
    augmentation without sharing state with the main process."""

    def __iter__(self):
        epoch = self.epoch
        return ((epoch, i) for i in super().__iter__())


class _EpochItems(Dataset):
    """``items[(epoch, i)] = dataset[i]`` as of epoch ``epoch``."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key):
        epoch, i = key
        self.dataset.set_epoch(epoch)
        return self.dataset[i]


def _seed_worker(worker_id: int) -> None:
    """Seeds a DataLoader worker's Python and numpy RNGs from its torch seed (hygiene: the
    dataset draws from its own per-item generators, so no result depends on these)."""
    seed = torch.initial_seed() % 2**32
    random.seed(seed)
    np.random.seed(seed)


def _rank_seed(seed: int, rank: int) -> int:
    """Seed of rank ``rank``'s dropout RNG (rank 0 continues the model-init stream)."""
    return int(np.random.SeedSequence([seed, rank]).generate_state(1, np.uint32)[0])


def _rng_state(device: torch.device) -> dict:
    state = {"cpu": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["cpu"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def _load_state(path: Path, settings: dict) -> dict:
    """The checked ``train_state.pt``; a different setting is an InputError naming it."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        raise InputError(f"cannot resume from {path}: unreadable ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else 'corrupt file'})") from exc
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise InputError(f"cannot resume from {path}: not an eevact training state ({STATE_FORMAT})")
    saved = state.get("settings", {})
    for key, value in settings.items():
        if saved.get(key) != value:
            raise InputError(f"cannot resume from {path}: {key} was {saved.get(key)!r}, now {value!r} "
                             f"(resume with the same settings, or train afresh without --resume)")
    return state


def _gather(values: list, launch: _Dist) -> list[list]:
    """``values`` of every rank, in rank order (just ours outside torchrun)."""
    if launch.world == 1:
        return [values]
    import torch.distributed as dist
    out: list = [None] * launch.world
    dist.all_gather_object(out, values)
    return out


def train_model(data_dir: str | Path, *, preset: str = "tiny", out_dir: str | Path, seed: int = 0,
                epochs: int | None = None, batch_size: int | None = None, lr: float | None = None,
                crop_ms: float | None = None, loss: str = "cem", tet_every: int | None = None,
                network: dict | None = None, encoding: dict | None = None, data_format: str = "folder",
                device: str = "cpu", threads: int = 2, workers: int = 0, resume: bool = False,
                log: Callable[[str], None] | None = None, progress: bool = True,
                from_model: Start | None = None, streams: "StreamTraining | None" = None) -> Path:
    """Trains a float model on the dataset's train split and writes ``out_dir/model.pt``.

    ``preset`` picks the network (:func:`eevact.train.network.network_config`, with the
    ``network`` overrides) and the optimisation defaults (:data:`TRAIN_PRESETS`; ``epochs``,
    ``batch_size`` (per process), ``lr`` (Adam), ``crop_ms`` (training crop, ms) override
    them). ``loss``: ``"cem"``, ``"tet"`` or ``"comb"`` with TET sampling every
    ``tet_every`` steps (:mod:`eevact.train.losses`). ``data_format`` names how
    ``data_dir`` is laid out (:mod:`eevact.eventdata.formats`); ``encoding`` overrides fields of
    the format's default encoding (``{"bin_us": 1000}``); the input size, channel and class
    count always come from the data. ``device``: ``"auto"``, ``"cpu"``, ``"cuda[:N]"``;
    ``threads``: torch CPU threads; ``workers``: DataLoader worker processes (0 = load in
    this process; results do not depend on it). ``resume``: continue from
    ``out_dir/train_state.pt`` (a fresh start when there is none) with the same settings.

    Writes ``model.pt`` (the encoding used is stored with it), ``train_log.json`` (a JSON
    list, one object per finished epoch: ``epoch``, ``loss`` (and ``cem``, ``tet`` for
    comb; nats, mean over the epoch's samples), ``train_acc`` (mean-membrane Top-1 on the
    augmented training crops), ``lr`` (after the epoch), ``seconds``, ``samples``,
    ``samples_per_s``, ``samples_per_rank``) and ``train_state.pt``. Under torchrun only
    rank 0 writes. Returns the path of ``model.pt``. ``from_model``: fine-tune a trained model
    (:class:`Start`; ``preset`` then only picks the optimisation defaults, and ``network`` /
    ``encoding`` overrides are refused: both come from the checkpoint).

    ``streams`` (:class:`~eevact.train.stream_objective.StreamTraining`): ``data_dir`` is a
    stream folder instead (``eevact data synth --streams``, ``eevact data splice``), and the
    training items are windows of ``crop_ms`` cut from its train-split streams around each
    action's onset and in its idle/background stretches
    (:class:`~eevact.eventdata.stream_windows.StreamWindows`), trained with the paper's loss
    from each onset plus the rest objective (:mod:`eevact.train.stream_objective`);
    ``train_acc`` is then over the action windows, from their onsets.
    """
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from eevact.eventdata.dataset import EventDataset, collate_padded
    from eevact.eventdata.formats import open_dataset

    if preset not in TRAIN_PRESETS:
        raise InputError(f"unknown preset {preset!r} (choose from {', '.join(TRAIN_PRESETS)})")
    defaults = TRAIN_PRESETS[preset]
    epochs = _check_positive("epochs", defaults["epochs"] if epochs is None else epochs)
    batch_size = _check_positive("batch size", defaults["batch_size"] if batch_size is None else batch_size)
    lr = _check_positive("learning rate", defaults["lr"] if lr is None else lr, float)
    crop_ms = _check_positive("crop length (ms)", defaults["crop_ms"] if crop_ms is None else crop_ms, float)
    threads = _check_positive("threads", threads)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise InputError(f"workers must be a non-negative integer, got {workers!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    loss_fn = make_loss(loss, tet_every)
    tet_every = None if loss == "cem" else (DEFAULT_TET_EVERY if tet_every is None else
                                            positive_int("tet_every", tet_every))
    launch = torchrun_launch()
    dev = _device(device, launch)
    say = (log or (lambda msg: None)) if launch.main else (lambda msg: None)

    data_dir, out_dir = Path(data_dir), Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"output folder {out_dir} is a file")
    if streams is not None:
        if from_model is not None:
            raise InputError("fine-tuning trains on clips: no --streams")
        source = _StreamSource(data_dir)
    else:
        source = open_dataset(data_dir, data_format)
    fingerprint = source.fingerprint()
    start_net = None
    if from_model is not None:
        from eevact.eventdata.events import Encoding
        from eevact.train.network import load_checkpoint

        if network or encoding:
            raise InputError("fine-tuning keeps the checkpoint's network and encoding: no "
                             "network or encoding overrides")
        start_net, checkpoint = load_checkpoint(from_model.checkpoint)
        if list(checkpoint["class_names"]) != list(source.class_names):
            raise InputError(f"dataset {data_dir} has classes {list(source.class_names)}, but "
                             f"{from_model.checkpoint} was trained on {checkpoint['class_names']}")
        enc = Encoding.from_dict(checkpoint["encoding"])
        if tuple(enc.frame_shape[1:]) != tuple(source.encoding.frame_shape[1:]):
            raise InputError(f"dataset {data_dir} has frames {source.encoding.frame_shape}, "
                             f"{from_model.checkpoint} expects {enc.frame_shape}")
        config = start_net.config
    else:
        enc = _resolve_encoding(source.encoding, encoding)
        frame_shape = tuple(enc.frame_shape)
        derived = {"in_channels": frame_shape[0], "input_size": list(frame_shape[1:]),
                   "n_classes": len(source.class_names)}
        # trained with the background class, if any; saved without it (drop_background)
        extra = 0 if streams is None else streams.check(crop_ms, enc.bin_us / 1000).extra_classes
        overrides = dict(network or {})
        for key, value in derived.items():
            given = overrides.get(key, value)
            if (list(given) if isinstance(given, (list, tuple)) else given) != value:
                raise InputError(f"network {key} = {given!r} contradicts the dataset {data_dir} "
                                 f"({value!r}); it is taken from the data")
        config = network_config(preset, {**overrides, **derived,
                                         "n_classes": len(source.class_names) + extra})
    settings = json.loads(json.dumps(plain({
        "preset": preset, "seed": seed, "epochs": epochs, "batch_size": batch_size, "lr": lr,
        "crop_ms": crop_ms, "loss": loss, "tet_every": tet_every, "network": config.to_dict(),
        "encoding": enc.to_dict(), "data_format": data_format, "dataset_sha256": fingerprint,
        "world_size": launch.world,
        **({} if streams is None else {"streams": streams.to_dict()}),
        **({} if from_model is None else {"start": {"checkpoint_sha256": _sha256(from_model.checkpoint),
                                               **from_model.settings}})})))
    state_path = out_dir / STATE_FILE
    state = _load_state(state_path, settings) if resume and state_path.is_file() else None
    if resume and state is None:
        say(f"no {state_path} to resume from: training from the start")
    if dev.type == "cuda":
        # cuBLAS is deterministic only with a fixed workspace (must precede its first use).
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")

    with torch_settings(threads, dev), _process_group(launch, dev):
        torch.manual_seed(seed)
        net = (TwoStreamNet(config) if start_net is None else start_net).to(dev)
        crop_us = int(round(crop_ms * 1000))
        if streams is None:
            dataset = EventDataset(source, "train", enc, crop_us=crop_us, augment=True, seed=seed)
            collate, step_loss = _clip_batch, loss_fn
        else:
            dataset = StreamWindows(data_dir, "train", enc, window_us=crop_us,
                                    max_lead_us=streams.lead_us(crop_us, enc.bin_us),
                                    rest_per_action=streams.rest_windows, augment=True, seed=seed)
            collate = _window_batch
            step_loss = stream_loss(loss_fn, streams, len(source.class_names))
        if len(dataset) == 0:
            raise InputError(f"dataset {data_dir} has no recordings in its train split")
        if state is not None:
            net.load_state_dict(state["model"])
        elif from_model is None:
            frames, _, lengths, _ = calibration_batch(dataset, batch_size, collate)
            calibrate_fusion(net, frames.to(dev), lengths.to(dev))
        if launch.rank > 0:
            torch.manual_seed(_rank_seed(seed, launch.rank))
        model = net if from_model is None else from_model.wrap(net)
        if launch.world > 1:
            from torch.nn.parallel import DistributedDataParallel
            if dev.type == "cuda" and from_model is None:  # fine-tuning runs on the CPU
                net = model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(net)
            # DDP broadcasts rank 0's parameters and buffers: every rank starts identical.
            model = DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
        sampler = EpochSampler(dataset, num_replicas=launch.world, rank=launch.rank, shuffle=True, seed=seed)
        loader = DataLoader(_EpochItems(dataset), batch_size=batch_size, sampler=sampler,
                            collate_fn=collate, num_workers=workers, persistent_workers=workers > 0,
                            worker_init_fn=_seed_worker if workers else None,
                            generator=torch.Generator().manual_seed(seed), pin_memory=dev.type == "cuda")
        optimizer = torch.optim.Adam(net.parameters(), lr=lr)
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=epochs * len(loader))
        history: list[dict] = []
        start = 0
        if state is not None:
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            _set_rng_state(state["rng"][launch.rank], dev)
            history, start = list(state["history"]), int(state["epoch"])
            say(f"resuming {state_path} after epoch {start}/{epochs}")
        say(f"{'training' if from_model is None else 'fine-tuning'} {preset if from_model is None else from_model.checkpoint} "
            f"({count_parameters(net):,} parameters, {loss} loss) on {len(dataset)} "
            + ("recordings" if streams is None else
               f"stream windows ({len(dataset.actions)} action, {dataset.n_rest} rest; rest "
               f"objective {streams.rest})") + f", {epochs} epochs" + (f", {launch.world} processes" if launch.world > 1 else ""))
        for epoch in range(start, epochs):
            sampler.set_epoch(epoch)
            model.train()
            started = time.monotonic()
            sums: dict[str, float] = {}
            correct, seen, scored, skipped = 0, 0, 0, 0
            bar = tqdm(loader, desc=f"epoch {epoch + 1}/{epochs}", unit="batch",
                       disable=not (progress and launch.main), leave=False)
            for frames, labels, lengths, starts in bar:
                frames, labels, lengths, starts = (x.to(dev) for x in (frames, labels, lengths, starts))
                v = model(frames.float())
                parts = step_loss(v, labels, lengths, starts)
                optimizer.zero_grad(set_to_none=True)
                parts["loss"].backward()
                skipped += not clipped_step(net.parameters(), optimizer)
                scheduler.step()
                n = labels.numel()
                for key, value in parts.items():
                    sums[key] = sums.get(key, 0.0) + value.item() * n
                act = labels >= 0       # the action windows (every clip)
                guess = mean_membrane(v.detach()[:, act], lengths[act], starts[act]).argmax(dim=1)
                correct += int((guess == labels[act]).sum())
                seen, scored = seen + n, scored + int(act.sum())
                bar.set_postfix(loss=f"{sums['loss'] / seen:.3f}", acc=f"{correct / max(scored, 1):.3f}")
            seconds = time.monotonic() - started
            ranks = _gather([sums, correct, seen, _rng_state(dev), scored], launch)
            total = {key: sum(r[0][key] for r in ranks) for key in sums}
            correct, seen = sum(r[1] for r in ranks), sum(r[2] for r in ranks)
            scored = sum(r[4] for r in ranks)
            if not math.isfinite(total["loss"]):
                raise InputError(f"training diverged in epoch {epoch + 1} (loss {total['loss']}); "
                                 f"try a lower learning rate than {lr}")
            entry = {"epoch": epoch + 1, "loss": total["loss"] / seen}
            entry.update({key: total[key] / seen for key in total if key != "loss"})
            entry.update({"train_acc": correct / max(scored, 1), "lr": optimizer.param_groups[0]["lr"],
                          "seconds": round(seconds, 3), "samples": seen,
                          "samples_per_s": round(seen / seconds, 3) if seconds > 0 else None,
                          "samples_per_rank": [r[2] for r in ranks], "skipped_steps": skipped})
            history.append(entry)
            if launch.main:
                _write_state(state_path, {
                    "format": STATE_FORMAT, "settings": settings, "epoch": epoch + 1, "history": history,
                    "model": {k: t.detach().cpu().clone() for k, t in net.state_dict().items()},
                    "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                    "rng": [r[3] for r in ranks]})
                write_text(out_dir / LOG_FILE, json.dumps(history, indent=2) + "\n")
            say(f"epoch {epoch + 1}/{epochs}: loss {entry['loss']:.4f}, train acc {entry['train_acc']:.3f}, "
                f"{entry['samples_per_s']} samples/s"
                + (f", {skipped} step(s) skipped (gradient not finite)" if skipped else ""))

        path = out_dir / MODEL_FILE
        if launch.main:
            metadata = {
                "eevact_version": eevact.__version__, "torch_version": torch.__version__,
                "preset": preset, "seed": seed, "epochs": epochs, "batch_size": batch_size, "lr": lr,
                "crop_ms": crop_ms, "loss": loss, "tet_every": tet_every, "data_format": data_format,
                "world_size": launch.world, "global_batch_size": batch_size * launch.world,
                "device": str(dev), "final_train_acc": history[-1]["train_acc"],
                "final_train_loss": history[-1]["loss"], "train_samples": len(dataset),
                "parameters": count_parameters(net), "data_dir": recorded_path(data_dir),
                "dataset_sha256": fingerprint,
                **({} if from_model is None else from_model.metadata),
                **({} if streams is None else {"streams": {
                    **streams.to_dict(), "action_windows": len(dataset.actions),
                    "rest_windows": dataset.n_rest, "max_lead_us": dataset.max_lead_us}}),
            }
            weights = {k: t.detach().cpu() for k, t in net.state_dict().items()}
            if config.n_classes != len(source.class_names):
                weights = drop_background(weights, len(source.class_names))
                config = dataclasses.replace(config, n_classes=len(source.class_names))
            final = TwoStreamNet(config)
            final.load_state_dict(weights)
            save_checkpoint(path, final, config, source.class_names, enc.to_dict(), metadata)
        _barrier(launch)
    return path


def _sha256(path: Path) -> str:
    import hashlib
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _write_state(path: Path, state: dict) -> None:
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def _barrier(launch: _Dist) -> None:
    if launch.world > 1:
        import torch.distributed as dist
        dist.barrier()


@contextlib.contextmanager
def _process_group(launch: _Dist, device: torch.device):
    """Joins the torchrun job (gloo on CPU, nccl on CUDA, collectives time out after
    ``DIST_TIMEOUT_S``) for the duration, unless there is none or the caller already did."""
    if launch.world == 1:
        yield
        return
    import torch.distributed as dist
    if dist.is_initialized():
        yield
        return
    timeout = datetime.timedelta(seconds=_env_int("EEVACT_DIST_TIMEOUT_S", DIST_TIMEOUT_S))
    if device.type == "cuda":
        torch.cuda.set_device(device)
        dist.init_process_group("nccl", timeout=timeout, device_id=device)
    else:
        dist.init_process_group("gloo", timeout=timeout)
    try:
        yield
    finally:
        dist.destroy_process_group()
