"""The float two-stream (and single-stream) spiking network, its variants, presets and checkpoint I/O.

Architecture (paper, section "Trainable two-stream architecture")::

    counts (T, B, 2, H, W)
      └─ common: ConvSpiking, stride ``common_stride`` (paper 1; tiny 2, which quarters the work)
           ├─ ventral: ConvSpiking × 4, stride 2 each, growing width
           └─ dorsal:  ConvSpiking × 4, strides 2, 1, 2, 1, slower growth, last width = common
         concat(flatten(ventral_out), flatten(dorsal_out))   (each flatten in (C, H, W) C order)
      └─ fusion: DenseSpiking (``fusion_unit = "dense"``), EGU or EGRU (:mod:`eevact.train.gated`)
      └─ readout: Readout (Linear + per-class LI) → membranes v (T, B, n_classes)

``neuron`` picks the spiking unit of the conv and dense layers: ``"plif"`` (one trainable
decay per layer) or ``"adlif"`` (four trainable parameters per channel); ``streams`` keeps
both streams or one. Every ConvSpiking computes ``x[t] = BN(Conv(s[t]))`` for all time
steps at once (time and batch folded into one axis) and only the neuron dynamics loop
over T. The attribute names are a contract with ``eevact.quantize`` (docs/design.md): do
not rename them.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
import os
import pickle
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from eevact.atomic import atomic_path
from eevact.errors import InputError
from eevact.train.gated import EGRU, EGU
from eevact.train.neurons import ADLIF_ORDERS, LI, SequenceDropout
from eevact.train.units import FLOAT_UNITS, unit_names

#: The ``format`` field of a model checkpoint.
CHECKPOINT_FORMAT = "eevact-model/1"
#: Stride of every ventral layer; dorsal strides cycle DORSAL_STRIDES.
VENTRAL_STRIDE = 2
DORSAL_STRIDES = (2, 1)
#: Fusion-layer units (the spiking units of the conv and dense layers are
#: :data:`~eevact.train.units.FLOAT_UNITS`).
FUSION_UNITS = ("dense", "egu", "egru")
#: Allowed ``streams``: both (the two-stream net) or one (single-stream baselines).
STREAMS = (("ventral", "dorsal"), ("ventral",), ("dorsal",))


@dataclass
class NetworkConfig:
    """Shape and neuron hyper-parameters of a :class:`TwoStreamNet`.

    ``input_size`` is ``(H, W)`` of the encoded frames; ``common``, ``ventral``, ``dorsal``
    are channel widths; ``fusion`` the number of neurons/units of the fusion layer;
    ``streams`` which streams exist (``("ventral", "dorsal")``, ``("ventral",)`` or
    ``("dorsal",)``); ``neuron`` the spiking unit of the conv and dense layers (``"plif"`` |
    ``"adlif"``); ``fusion_unit`` the fusion layer (``"dense"``: a dense spiking layer of
    ``neuron`` type, ``"egu"`` or ``"egru"``: event-based gated units);
    ``alpha_init`` the initial PLIF decay per step (adLIF draws its parameters uniformly in
    their ranges instead), ``theta`` the PLIF/adLIF threshold, ``event_theta`` the initial
    (trainable, per-unit) threshold of EGU/EGRU units, in (0, 1];
    ``readout_alpha_init`` the initial decay of the per-class LI readout; ``dropout`` the
    probability of the time-shared dropout after each spiking/event layer (training only);
    ``common_stride`` the stride of the common layer; ``adlif_order`` which membrane drives
    the adLIF adaptation (``"paper"``: the last step's, ``"sparch"``: this step's before reset;
    :func:`~eevact.train.neurons.adlif_step`).
    """
    n_classes: int = 10
    input_size: tuple[int, int] = (32, 32)
    in_channels: int = 2
    common: int = 8
    ventral: tuple[int, ...] = (16, 24, 32, 48)
    dorsal: tuple[int, ...] = (8, 12, 12, 8)
    kernel: int = 3
    fusion: int = 64
    dropout: float = 0.1
    streams: tuple[str, ...] = ("ventral", "dorsal")
    alpha_init: float = 0.7
    theta: float = 1.0
    readout_alpha_init: float = 0.9
    common_stride: int = 1
    neuron: str = "plif"
    fusion_unit: str = "dense"
    event_theta: float = 0.3
    adlif_order: str = "paper"

    def __post_init__(self):
        self.input_size = tuple(self.input_size)
        self.ventral = tuple(self.ventral)
        self.dorsal = tuple(self.dorsal)
        if isinstance(self.streams, (list, tuple)):
            self.streams = tuple(self.streams)
        self.validate()

    def validate(self) -> None:
        """Raises :class:`InputError` naming the first bad field."""
        def positive_int(name, value):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"network config: {name} must be a positive integer, got {value!r}")

        positive_int("n_classes", self.n_classes)
        positive_int("in_channels", self.in_channels)
        positive_int("common", self.common)
        positive_int("fusion", self.fusion)
        positive_int("kernel", self.kernel)
        positive_int("common_stride", self.common_stride)
        if self.kernel % 2 == 0:
            raise InputError(f"network config: kernel must be odd (padding k//2 keeps the size), got {self.kernel}")
        if len(self.input_size) != 2:
            raise InputError(f"network config: input_size must be (H, W), got {self.input_size!r}")
        for i, n in enumerate(self.input_size):
            positive_int(f"input_size[{i}]", n)
        if self.streams not in STREAMS:
            raise InputError(f"network config: streams must be one of "
                             f"{', '.join(str(list(s)) for s in STREAMS)}, got {self.streams!r}")
        if self.neuron not in FLOAT_UNITS:
            raise InputError(f"network config: neuron must be one of {', '.join(unit_names())}, "
                             f"got {self.neuron!r}")
        if self.adlif_order not in ADLIF_ORDERS:
            raise InputError(f"network config: adlif_order must be one of {', '.join(ADLIF_ORDERS)}, "
                             f"got {self.adlif_order!r}")
        if self.fusion_unit not in FUSION_UNITS:
            raise InputError(f"network config: fusion_unit must be one of {', '.join(FUSION_UNITS)}, "
                             f"got {self.fusion_unit!r}")
        for name in self.streams:
            if not getattr(self, name):
                raise InputError(f"network config: {name} needs at least one layer width "
                                 f"when streams include {name!r}")
        for name in ("ventral", "dorsal"):
            for i, w in enumerate(getattr(self, name)):
                positive_int(f"{name}[{i}]", w)
        if not (isinstance(self.dropout, (int, float)) and 0.0 <= self.dropout < 1.0):
            raise InputError(f"network config: dropout must be in [0, 1), got {self.dropout!r}")
        for name in ("alpha_init", "readout_alpha_init"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 < value < 1.0):
                raise InputError(f"network config: {name} must lie strictly between 0 and 1, got {value!r}")
        if not (isinstance(self.theta, (int, float)) and self.theta > 0):
            raise InputError(f"network config: theta must be positive, got {self.theta!r}")
        if (isinstance(self.event_theta, bool) or not isinstance(self.event_theta, (int, float))
                or not 0.0 < self.event_theta <= 1.0):
            raise InputError(f"network config: event_theta must be in (0, 1], got {self.event_theta!r}")

    @property
    def two_stream(self) -> bool:
        """Both streams present (the legacy ``two_stream`` flag, read-only)."""
        return len(self.streams) == 2

    @property
    def variant(self) -> str:
        """A short name of the variant, e.g. ``"plif+egru, streams ventral+dorsal"``."""
        return f"{self.neuron}+{self.fusion_unit}, streams {'+'.join(self.streams)}"

    @property
    def ventral_strides(self) -> tuple[int, ...]:
        return (VENTRAL_STRIDE,) * len(self.ventral)

    @property
    def dorsal_strides(self) -> tuple[int, ...]:
        return tuple(DORSAL_STRIDES[i % len(DORSAL_STRIDES)] for i in range(len(self.dorsal)))

    def stream_output_shape(self, widths: tuple[int, ...], strides: tuple[int, ...]) -> tuple[int, int, int]:
        """``(C, H, W)`` after the common layer and a stream of the given widths and strides."""
        h, w = (conv_out_size(n, self.kernel, self.common_stride) for n in self.input_size)
        for s in strides:
            h, w = conv_out_size(h, self.kernel, s), conv_out_size(w, self.kernel, s)
        return (widths[-1], h, w)

    @property
    def fusion_in_features(self) -> int:
        n = 0
        if "ventral" in self.streams:
            n += math.prod(self.stream_output_shape(self.ventral, self.ventral_strides))
        if "dorsal" in self.streams:
            n += math.prod(self.stream_output_shape(self.dorsal, self.dorsal_strides))
        return n

    def to_dict(self) -> dict:
        """Plain types only (lists for tuples), as stored in ``model.pt``."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "NetworkConfig":
        """Validated config from plain types. A legacy ``two_stream`` bool (old checkpoints and
        config files) means ``streams = ["ventral", "dorsal"]`` (true) or ``["ventral"]`` (false)."""
        if not isinstance(data, dict):
            raise InputError(f"network config must be a table/dict, got {type(data).__name__}")
        data = dict(data)
        if "two_stream" in data:
            legacy = data.pop("two_stream")
            if not isinstance(legacy, bool):
                raise InputError(f"network config: two_stream must be true or false, got {legacy!r}")
            implied = STREAMS[0] if legacy else STREAMS[1]
            given = data.get("streams", implied)
            if not isinstance(given, (list, tuple)) or tuple(given) != implied:
                raise InputError(f"network config: two_stream = {str(legacy).lower()} contradicts "
                                 f"streams = {given!r} (give streams only)")
            data["streams"] = implied
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"network config: unknown field(s) {', '.join(unknown)} "
                             f"(known: {', '.join(sorted(known))})")
        if "streams" in data and not isinstance(data["streams"], (list, tuple)):
            raise InputError(f"network config: streams must be a list of stream names, got {data['streams']!r}")
        return cls(**data)

    def replace(self, **changes) -> "NetworkConfig":
        """A copy with some fields changed (validated; unknown fields raise InputError).
        A legacy ``two_stream`` change replaces ``streams``."""
        base = self.to_dict()
        if "two_stream" in changes and "streams" not in changes:
            base.pop("streams")
        return NetworkConfig.from_dict({**base, **changes})


def conv_out_size(n: int, kernel: int, stride: int) -> int:
    """Output length of a convolution with padding ``kernel // 2`` (odd kernel)."""
    pad = kernel // 2
    return (n + 2 * pad - kernel) // stride + 1


#: ``tiny`` trains on the synthetic benchmark (32×32 frames) in minutes on 2 CPU cores;
#: ``paper`` is the "Two-Path PLIF" row of the paper's table (100×100 input, 50 classes,
#: ≈ 1.31 M parameters; here 1,317,798, see tests/test_network.py).
PRESETS: dict[str, NetworkConfig] = {
    "tiny": NetworkConfig(n_classes=10, input_size=(32, 32), common=8, ventral=(16, 24, 32, 48),
                          dorsal=(8, 12, 12, 8), fusion=64, dropout=0.1, common_stride=2),
    "paper": NetworkConfig(n_classes=50, input_size=(100, 100), common=16, ventral=(32, 64, 128, 256),
                           dorsal=(16, 32, 32, 16), fusion=40, dropout=0.2),
}

#: Fusion width per fusion unit when a config does not give ``fusion``. Paper: chosen so the
#: paper preset matches Table I's parameter counts (1.31 M dense, 2.49 M EGU, 4.46 M EGRU;
#: the arithmetic is in docs/units.md). Tiny: one width for all (CPU-sized).
FUSION_WIDTHS: dict[str, dict[str, int]] = {
    "tiny": {"dense": 64, "egu": 64, "egru": 64},
    "paper": {"dense": 40, "egu": 46, "egru": 60},
}

#: Keys :func:`network_config` accepts besides the NetworkConfig fields.
RESOLUTION_KEYS = ("width_scale",)


def preset_config(name: str) -> NetworkConfig:
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
    return dataclasses.replace(PRESETS[name])


def network_config(preset: str, overrides: dict | None = None) -> NetworkConfig:
    """The preset's :class:`NetworkConfig` with ``overrides`` (NetworkConfig fields) applied.

    Two resolution-only keys: ``width_scale`` (int ≥ 1) multiplies the resulting common,
    ventral and dorsal widths (the paper's doubled-channel single-stream baselines:
    ``width_scale = 2``); a missing ``fusion`` becomes the preset's width for the chosen
    ``fusion_unit`` (:data:`FUSION_WIDTHS`). A legacy ``two_stream`` bool is accepted.
    Unknown keys raise InputError.
    """
    base = preset_config(preset)
    if overrides is not None and not isinstance(overrides, dict):
        raise InputError(f"network overrides must be a table/dict, got {type(overrides).__name__}")
    overrides = dict(overrides or {})
    scale = overrides.pop("width_scale", 1)
    if isinstance(scale, bool) or not isinstance(scale, int) or scale < 1:
        raise InputError(f"network config: width_scale must be a positive integer, got {scale!r}")
    config = base.replace(**overrides)          # validates names and values
    changes = {}
    if "fusion" not in overrides:
        changes["fusion"] = FUSION_WIDTHS[preset][config.fusion_unit]
    if scale != 1:
        changes.update(common=config.common * scale, ventral=[w * scale for w in config.ventral],
                       dorsal=[w * scale for w in config.dorsal])
    return config.replace(**changes) if changes else config


def make_neuron(config: NetworkConfig, channels: int) -> nn.Module:
    """A layer of ``channels`` units of ``config.neuron`` (its :class:`~eevact.train.units.FloatUnit`
    declaration builds it from the config: one decay for PLIF, one parameter set per channel
    for adLIF)."""
    if config.neuron not in FLOAT_UNITS:
        raise InputError(f"unknown neuron {config.neuron!r} (choose from {', '.join(unit_names())})")
    return FLOAT_UNITS[config.neuron].build(channels, config)


class _SpikingLayer(nn.Module):
    """A synapse, then the neuron ``N`` (``config.neuron``), then dropout. ``N`` is the child
    named after its unit (``.plif``: :class:`~eevact.train.neurons.PLIF`; ``.adlif``:
    :class:`~eevact.train.neurons.ADLIF`, one set of parameters per output channel or
    neuron), which keeps the checkpoints' state-dict keys; :attr:`neuron` reaches it."""

    def _add_neuron(self, config: NetworkConfig, channels: int) -> None:
        """After the synapse's children, so the state dict keeps its order."""
        self.neuron_name = config.neuron
        setattr(self, config.neuron, make_neuron(config, channels))
        self.dropout = SequenceDropout(config.dropout)

    @property
    def neuron(self) -> nn.Module:
        return getattr(self, self.neuron_name)


class ConvSpiking(_SpikingLayer):
    """``s[t] = N(BN(Conv(s_in[t])))``, then dropout; ``(T, B, C, H, W)`` → ``(T, B, C', H', W')``,
    ``N`` over the output channels."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int,
                 config: NetworkConfig):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel, stride=stride,
                              padding=kernel // 2, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)
        self._add_neuron(config, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t, b = x.shape[:2]
        # channels-last makes oneDNN's conv backward 2-4x faster for these narrow layers;
        # the layout carries through BN, the neuron and dropout into the next layer (values unchanged).
        frames = x.flatten(0, 1).contiguous(memory_format=torch.channels_last)
        current = self.bn(self.conv(frames)).unflatten(0, (t, b))
        return self.dropout(self.neuron(current))


class DenseSpiking(_SpikingLayer):
    """``s[t] = N(Linear(s_in[t]))``, then dropout; ``(T, B, n_in)`` → ``(T, B, n_out)``."""

    def __init__(self, in_features: int, out_features: int, config: NetworkConfig):
        super().__init__()
        self.linear = nn.Linear(in_features, out_features)
        self._add_neuron(config, out_features)

    @property
    def threshold(self) -> torch.Tensor:
        """The firing threshold θ of the layer's neurons."""
        return self.neuron.theta

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.neuron(self.linear(x)))


#: The PLIF layers under their historical names (``eevact.quantize`` maps these).
ConvPLIF = ConvSpiking
DensePLIF = DenseSpiking


class Readout(nn.Module):
    """``v[t] = α_c·v[t−1] + (1 − α_c)·Linear(s[t])`` per class; ``(T, B, n_in)`` → ``(T, B, n)``."""

    def __init__(self, in_features: int, n_classes: int, alpha_init: float):
        super().__init__()
        self.linear = nn.Linear(in_features, n_classes)
        self.li = LI(n_classes, alpha_init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.li(self.linear(x))


class TwoStreamNet(nn.Module):
    """The spiking two-stream network and its variants (``NetworkConfig.streams``, ``neuron``,
    ``fusion_unit``).

    ``forward(x)`` maps float event counts ``(T, B, 2, H, W)`` to readout membranes
    ``(T, B, n_classes)``. ``forward(x, record=True)`` returns ``(v, inputs)`` where
    ``inputs`` maps each synapse layer's module name (``"common.conv"``,
    ``"ventral.0.conv"``, …, ``"fusion.linear"``, for EGRU ``"fusion.recurrent"`` (its own
    events of the previous step, zeros at t = 0), ``"readout.linear"``) to the tensor that
    layer received, ``(T, B, ...)``: what SynOps counting needs (:mod:`eevact.early.synops`).
    Recording only keeps references to tensors the forward pass computes anyway; to avoid
    holding all of them at once, pass a callable instead: ``forward(x, record=fn)`` calls
    ``fn(name, input)`` for each layer as it runs and returns ``v`` alone.
    """

    def __init__(self, config: NetworkConfig):
        super().__init__()
        self.config = config
        c = config

        def conv_layer(cin, cout, stride):
            return ConvSpiking(cin, cout, c.kernel, stride, c)

        def stream(name, widths, strides):
            if name not in c.streams:
                return nn.ModuleList()
            chans = (c.common,) + tuple(widths)
            return nn.ModuleList(conv_layer(chans[i], chans[i + 1], strides[i]) for i in range(len(widths)))

        self.common = conv_layer(c.in_channels, c.common, c.common_stride)
        self.ventral = stream("ventral", c.ventral, c.ventral_strides)
        self.dorsal = stream("dorsal", c.dorsal, c.dorsal_strides)
        n_in = c.fusion_in_features
        if c.fusion_unit == "egu":
            self.fusion = EGU(n_in, c.fusion, c.event_theta, c.dropout)
        elif c.fusion_unit == "egru":
            self.fusion = EGRU(n_in, c.fusion, c.event_theta, c.dropout)
        else:
            self.fusion = DenseSpiking(n_in, c.fusion, c)
        self.readout = Readout(c.fusion, c.n_classes, c.readout_alpha_init)

    def forward(self, x: torch.Tensor, record: bool | Callable[[str, torch.Tensor], None] = False):
        inputs: dict[str, torch.Tensor] = {}

        def note(name: str, s: torch.Tensor) -> None:
            if callable(record):
                record(name, s)
            elif record:
                inputs[name] = s

        def run(name: str, layer: nn.Module, s: torch.Tensor) -> torch.Tensor:
            note(name, s)
            return layer(s)

        x = x.float()
        s = run("common.conv", self.common, x)
        flat = []
        for stream_name in ("ventral", "dorsal"):
            h = s
            for i, layer in enumerate(getattr(self, stream_name)):
                h = run(f"{stream_name}.{i}.conv", layer, h)
            if len(getattr(self, stream_name)):
                flat.append(h.flatten(2))
        fused_in = torch.cat(flat, dim=2) if len(flat) > 1 else flat[0]
        note("fusion.linear", fused_in)
        if isinstance(self.fusion, EGRU):
            fused, recurrent_in = self.fusion(fused_in, return_recurrent_input=True)
            note("fusion.recurrent", recurrent_in)
        else:
            fused = self.fusion(fused_in)
        v = run("readout.linear", self.readout, fused)
        return (v, inputs) if record is True else v


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters (weights, biases, BN affine, decays); buffers excluded."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def plain(value):
    """``value`` as only what ``torch.load(weights_only=True)`` accepts: dicts with string
    keys, lists, str, int, float, bool, None and tensors (subclasses such as
    ``torch.__version__``, numpy scalars and paths become the plain type; tuples lists)."""
    if value is None or isinstance(value, torch.Tensor):
        return value
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, str):
        return str(value)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot store {type(value).__name__} in a checkpoint")


def save_checkpoint(path: str | Path, model: TwoStreamNet, config: NetworkConfig, class_names: list[str],
                    encoding: dict, metadata: dict) -> Path:
    """Writes ``model.pt`` atomically: ``{"format", "config", "state_dict", "class_names",
    "encoding", "metadata"}``, plain types and tensors only (``weights_only=True`` loads it)."""
    path = Path(path)
    checkpoint = {
        "format": CHECKPOINT_FORMAT,
        "config": config.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "class_names": [str(n) for n in class_names],
        "encoding": plain(dict(encoding)),
        "metadata": plain(dict(metadata)),
    }
    with atomic_path(path) as tmp:
        torch.save(checkpoint, tmp)
    return path


def load_checkpoint(path: str | Path) -> tuple[TwoStreamNet, dict]:
    """Loads ``model.pt`` into a :class:`TwoStreamNet` in eval mode; returns ``(model, checkpoint)``.

    Raises :class:`InputError` naming the path for a missing, unreadable, corrupt or
    foreign file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"model checkpoint {path} does not exist")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's message here advises weights_only=False: never for a file we were handed
        raise InputError(f"model checkpoint {path} is not a weights-only PyTorch file "
                         "(eevact never unpickles arbitrary objects)") from exc
    except Exception as exc:  # torch raises many types for a damaged file
        raise InputError(f"model checkpoint {path} cannot be read ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else 'corrupt file'})") from exc
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        found = checkpoint.get("format") if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise InputError(f"model checkpoint {path} has unknown format {found!r} (expected {CHECKPOINT_FORMAT!r})")
    missing = [k for k in ("config", "state_dict", "class_names", "encoding", "metadata") if k not in checkpoint]
    if missing:
        raise InputError(f"model checkpoint {path} lacks {', '.join(missing)}")
    try:
        config = NetworkConfig.from_dict(checkpoint["config"])
    except InputError as exc:
        raise InputError(f"model checkpoint {path}: {exc}") from exc
    model = TwoStreamNet(config)
    try:
        model.load_state_dict(checkpoint["state_dict"])
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise InputError(f"model checkpoint {path}: weights do not match its config "
                         f"({str(exc).splitlines()[0]})") from exc
    model.eval()
    return model, checkpoint
