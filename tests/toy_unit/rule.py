"""The reference's rule of the toy node: its integer step in torch, once."""
import torch

from eevact.quantize.ir import ACT_SHIFT, DECAY_SHIFT, STATE_MAX, VTH_SHIFT
from eevact.sim.reference import NeuronRule, _as_long, _per_neuron


def mulshift(x, k: int, n: int):
    p = x * k
    return p.sign() * (p.abs() >> n)


def sublif_step(a, v, keep: int, bias, threshold: int):
    """``a``, ``v`` int64 ``(B, *shape)`` → ``(s, v')``."""
    v_hat = (mulshift(v, keep, DECAY_SHIFT) + (a << ACT_SHIFT) + bias).clamp(-STATE_MAX, STATE_MAX)
    s = (v_hat > threshold).to(torch.int64)
    return s, v_hat - threshold * s


def _prepare(program, name, node):
    shape = tuple(int(d) for d in node.shape)
    return ((1 << DECAY_SHIFT) - int(node.dv), _per_neuron(_as_long(node.bias), shape, f"{name} bias"),
            int(node.vth) << VTH_SHIFT)


def _run(program, name, node, a, v, consts, record, recurrent):
    a = a.to(torch.int64)
    s_all, v_all = torch.empty_like(a), torch.empty_like(a)
    for t in range(a.shape[0]):
        s_all[t], v = sublif_step(a[t], v, *consts)
        v_all[t] = v
    return s_all, {"v": v_all, "s": s_all}, v


RULE = NeuronRule(prepare=_prepare,
                  zeros=lambda node, batch: torch.zeros((batch, *node.shape), dtype=torch.int64),
                  run=_run, torch_run=_run, output_bound=1, binary_output=True,
                  unobserved="a toy: its saturations are not counted")
