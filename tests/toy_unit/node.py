"""The integer twin as an IR node type (fields with their widths and roles)."""
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from eevact.quantize.ir import (DECAY_BITS, STATE_MAX, VTH_BITS, VTH_SHIFT, NodeBase, _expect,
                                param, signed, unsigned)


@dataclass
class SubLIF(NodeBase):
    """``v̂ = clip(mulshift(v, 4096 − dv, 12) + (a << 6) + bias, ±(2²³ − 1))``,
    ``s = v̂ > (vth << 6)``, ``v = v̂ − (vth << 6)·s``. ``dv`` 12-bit, ``vth`` 17-bit,
    ``bias`` signed 24-bit per channel, ``v`` signed 24-bit."""
    shape: tuple[int, ...]
    dv: int = param("decay", *unsigned(DECAY_BITS))
    vth: int = param("threshold", *unsigned(VTH_BITS))
    bias: np.ndarray = param("bias", -STATE_MAX, STATE_MAX, per="channel")
    TRACE: ClassVar = ("v", "s")
    EVENTS: ClassVar = "s"
    STATE_WORDS: ClassVar = (1, "v")
    DECAY_FIELDS: ClassVar = ("dv",)
    THRESHOLD_FIELD: ClassVar = "vth"

    def firing_level(self):
        return (int(self.vth) << VTH_SHIFT) + 1

    def output_shape(self, name, inputs):
        _expect(name, "input", inputs[0], tuple(self.shape))
        return tuple(self.shape)
