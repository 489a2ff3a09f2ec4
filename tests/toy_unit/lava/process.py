"""The toy node as a Lava Process, and its fixed-point ProcessModel (numpy)."""
import numpy as np
from lava.magma.core.decorator import implements, requires, tag
from lava.magma.core.model.py.model import PyLoihiProcessModel
from lava.magma.core.model.py.ports import PyInPort, PyOutPort
from lava.magma.core.model.py.type import LavaPyType
from lava.magma.core.process.ports.ports import InPort, OutPort
from lava.magma.core.process.process import AbstractProcess
from lava.magma.core.process.variable import Var
from lava.magma.core.resources import CPU
from lava.magma.core.sync.protocols.loihi_protocol import LoihiProtocol

STATE_MAX = (1 << 23) - 1


class SubLIF(AbstractProcess):
    def __init__(self, *, shape, dv, vth, bias, name=None):
        shape = tuple(int(n) for n in shape)
        super().__init__(shape=shape, name=name)
        self.a_in = InPort(shape=shape)
        self.s_out = OutPort(shape=shape)
        self.v = Var(shape=shape, init=np.zeros(shape, dtype=np.int64))
        self.bias = Var(shape=shape, init=np.broadcast_to(np.asarray(bias, np.int64), shape).copy())
        self.dv = Var(shape=(1,), init=np.array([int(dv)]))
        self.vth = Var(shape=(1,), init=np.array([int(vth)]))


def sublif_step(a, v, dv, vth, bias):
    """The twin of ``toy_unit.rule.sublif_step`` in numpy."""
    p = v * (4096 - int(dv))
    v_hat = np.clip(np.sign(p) * (np.abs(p) >> 12) + (a.astype(np.int64) << 6) + bias,
                    -STATE_MAX, STATE_MAX)
    s = (v_hat > (int(vth) << 6)).astype(np.int64)
    return s, v_hat - (int(vth) << 6) * s


@implements(proc=SubLIF, protocol=LoihiProtocol)
@requires(CPU)
@tag("fixed_pt")
class PySubLIFModel(PyLoihiProcessModel):
    a_in: PyInPort = LavaPyType(PyInPort.VEC_DENSE, np.int32, precision=32)
    s_out: PyOutPort = LavaPyType(PyOutPort.VEC_DENSE, np.int32, precision=1)
    v: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    bias: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    dv: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=12)
    vth: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=17)

    def run_spk(self) -> None:
        s, v = sublif_step(self.a_in.recv(), self.v, self.dv[0], self.vth[0], self.bias)
        self.v[:] = v
        self.s_out.send(s.astype(np.int32))
