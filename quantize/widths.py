"""The integer widths of one quantization: what ``eevact report`` sweeps and ``eevact finetune``
trains for.

The defaults are Loihi 2's and Lava's widths (:mod:`eevact.quantize.ir`), and at the defaults
every integer is what the quantizer wrote before these knobs existed. A narrower width is a
parameter of the quantizer, never a float shortcut: the integer rules of the units stay
exactly those of the IR, and both interpreters (the reference and Lava) run the result
bit-exactly, because a narrower number is still one of the IR's wider ones.

* ``weight_bits`` ``B`` (2..8): signed weight mantissas in ``[−2^(B−1), 2^(B−1) − 1]``
  (:func:`eevact.quantize.convert.weight_range`) in every synapse layer, readout included;
  ``layer_weight_bits`` gives named layers (``"common"``, ``"ventral.0"``, …, ``"fusion"``,
  ``"readout"``: the keys of :class:`~eevact.quantize.convert.QuantReport` ``.layers``) their
  own ``B``. ``weight_percentile`` ``P`` ((0, 100]): the ``P``-th percentile ``|W|`` of a layer
  maps to ``2^(B−1) − 1``.
* ``decay_bits`` ``D`` (2..12): every 12-bit decay (the LIF's and adLIF's ``dv``, the adLIF's
  ``dw``, the readout's ``dv``) keeps its ``D`` leading bits, ``dv = m << (12 − D)`` with
  ``m = clip(rint((1 − α)·2^D), 0, 2^D − 1)``; at ``D = 12`` this is ``clip(rint((1 − α)·4096),
  0, 4095)``. The adLIF coupling ``ka`` (a signed 12-bit coefficient, not a decay) and the
  PLIF's structural ``du = 4095`` are not decays of a state and keep their 12 bits.
* ``threshold_bits`` ``T`` (2..17, ``None``: each unit's own width): the LIF's and adLIF's
  ``vth`` (compared as ``vth << 6``) fits ``T`` unsigned bits, the layer's scale capped so it
  does; the EGU's and EGRU's per-unit thresholds (state units, up to 23 bits) become a
  ``T``-bit mantissa times one power of two per layer, the smallest that fits every unit.
  The readout's trigger levels are user settings and keep their widths.
* ``state_bits`` ``W`` (12..24): every neuron node's states saturate at ``±(2^(W−1) − 1)``
  (the IR's ``state_bits`` field; the LIF current wraps at ``2^(W−1)``), the LIF's and
  adLIF's ``vth`` is capped at ``(2^(W−1) − 1) >> 6`` (the scale lowered so it fits), biases
  and thresholds in state units clip there, and the EGRU's state scale becomes
  ``2^min(16, W−2)``. Only 24 is a Loihi 2 setting: a narrower state is the report's
  what-if, which both interpreters run (Lava through
  :mod:`eevact.deploy.narrow_lif` for the stock LIF).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from eevact.errors import InputError
from eevact.quantize.ir import DECAY_BITS, STATE_BITS, STATE_BITS_MIN, VTH_BITS, WEIGHT_BITS

#: The fewest bits each width may have (a sign and one magnitude bit for weights).
WEIGHT_BITS_MIN = 2
DECAY_BITS_MIN = 2
THRESHOLD_BITS_MIN = 2


def check_bits(value, lo: int, hi: int, what: str) -> int:
    """``value`` as an int in ``lo..hi``; InputError naming ``what`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, int) and not hasattr(value, "__index__") \
            or not lo <= int(value) <= hi:
        raise InputError(f"{what} must be an integer in {lo}..{hi}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class Widths:
    """One point of the quantization space (module docstring). Hashable; build it with
    :meth:`of`, which checks every value."""
    weight_bits: int = WEIGHT_BITS
    weight_percentile: float = 100.0
    decay_bits: int = DECAY_BITS
    threshold_bits: int | None = None
    layer_weight_bits: tuple[tuple[str, int], ...] = ()
    state_bits: int = STATE_BITS

    @classmethod
    def of(cls, *, weight_bits=WEIGHT_BITS, weight_percentile=100.0, decay_bits=DECAY_BITS,
           threshold_bits=None, layer_weight_bits=None, state_bits=STATE_BITS) -> "Widths":
        """Checked widths; ``layer_weight_bits`` a mapping or pairs ``layer → bits``."""
        p = weight_percentile
        if isinstance(p, bool) or not isinstance(p, (int, float)) and not hasattr(p, "__float__") \
                or not math.isfinite(float(p)) or not 0.0 < float(p) <= 100.0:
            raise InputError(f"weight percentile must be in (0, 100], got {p!r}")
        pairs = dict(layer_weight_bits or {})
        return cls(
            weight_bits=check_bits(weight_bits, WEIGHT_BITS_MIN, WEIGHT_BITS, "weight bits"),
            weight_percentile=float(p),
            decay_bits=check_bits(decay_bits, DECAY_BITS_MIN, DECAY_BITS, "decay bits"),
            threshold_bits=(None if threshold_bits is None else
                            check_bits(threshold_bits, THRESHOLD_BITS_MIN, VTH_BITS, "threshold bits")),
            layer_weight_bits=tuple(sorted(
                (str(k), check_bits(v, WEIGHT_BITS_MIN, WEIGHT_BITS, f"weight bits of layer {k}"))
                for k, v in pairs.items())),
            state_bits=check_bits(state_bits, STATE_BITS_MIN, STATE_BITS, "state bits"))

    def weight_bits_of(self, layer: str) -> int:
        """The weight mantissa width of ``layer``."""
        return dict(self.layer_weight_bits).get(layer, self.weight_bits)

    def to_dict(self) -> dict:
        return {"weight_bits": self.weight_bits, "weight_percentile": self.weight_percentile,
                "decay_bits": self.decay_bits, "threshold_bits": self.threshold_bits,
                "layer_weight_bits": dict(self.layer_weight_bits), "state_bits": self.state_bits}

    @classmethod
    def from_dict(cls, d: dict) -> "Widths":
        return cls.of(**{k: d[k] for k in ("weight_bits", "weight_percentile", "decay_bits",
                                           "threshold_bits", "layer_weight_bits", "state_bits")
                       if k in d})

    def label(self) -> str:
        """``"8 bits, P100"``, then what differs from the defaults: ``"8 bits, P100, decays 8"``,
        ``"…, thresholds 10"``, ``"…, fusion 4"``."""
        parts = [f"{self.weight_bits} bits, P{self.weight_percentile:g}"]
        if self.decay_bits != DECAY_BITS:
            parts.append(f"decays {self.decay_bits}")
        if self.threshold_bits is not None:
            parts.append(f"thresholds {self.threshold_bits}")
        if self.state_bits != STATE_BITS:
            parts.append(f"states {self.state_bits}")
        parts += [f"{layer} {bits}" for layer, bits in self.layer_weight_bits]
        return ", ".join(parts)


def states_warning(state_bits: int) -> str:
    """The warning of every row whose states are narrower than Loihi 2's."""
    return (f"states at {state_bits} bits: no Loihi 2 setting (its states are {STATE_BITS}-bit); "
            f"a what-if that the reference and eevact's Lava graph run, not a chip")


def decay_mantissa(keep_fraction, decay_bits: int = DECAY_BITS):
    """``dv = m << (12 − D)``, ``m = clip(rint(x·2^D), 0, 2^D − 1)`` for ``x = 1 − α`` (numpy;
    the module docstring's decay rule)."""
    import numpy as np

    shift = DECAY_BITS - int(decay_bits)
    m = np.clip(np.rint(np.asarray(keep_fraction, np.float64) * (1 << decay_bits)), 0,
                (1 << decay_bits) - 1)
    return m.astype(np.int64) << shift


def threshold_mantissa(values, threshold_bits: int | None):
    """Non-negative per-unit thresholds (int64, state units) as ``m << k`` with ``m`` below
    ``2^T`` and ``k`` the smallest such shift for every unit (rounded half to even); unchanged
    for ``T = None``. Returns ``(thresholds, k)``."""
    import numpy as np

    values = np.asarray(values, np.int64)
    if threshold_bits is None or values.size == 0:
        return values, 0
    k = 0
    while True:
        m = np.rint(values / 2.0 ** k)
        if m.max() <= (1 << threshold_bits) - 1:
            return m.astype(np.int64) << k, k
        k += 1


def parse_layer_bits(text: str | None, flag: str) -> dict[str, int]:
    """``"fusion=4,readout=6"`` → ``{"fusion": 4, "readout": 6}`` (``None`` → ``{}``);
    InputError naming ``flag`` for an item that is not ``LAYER=B`` or a layer given twice
    (the widths themselves are checked by :meth:`Widths.of`, the layer names by the quantizer)."""
    if text is None:
        return {}
    out: dict[str, int] = {}
    for item in str(text).split(","):
        layer, sep, bits = item.strip().partition("=")
        layer = layer.strip()
        try:
            value = int(bits)
        except ValueError:
            value = None
        if not sep or not layer or value is None:
            raise InputError(f"{flag}: {item.strip()!r} is not LAYER=BITS (e.g. fusion=4)")
        if layer in out:
            raise InputError(f"{flag} gives layer {layer} twice")
        out[layer] = value
    return out


def checkpoint_widths(checkpoint: dict) -> Widths | None:
    """The widths a fine-tuned checkpoint was trained for (``metadata["finetune"]["widths"]``,
    written by ``eevact finetune``), else None."""
    record = (checkpoint.get("metadata") or {}).get("finetune")
    return None if not record else Widths.from_dict(record["widths"])
