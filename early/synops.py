"""Effective synaptic operations (SynOps) in the sense of NeuroBench.

An effective synaptic operation is one pair (non-zero input element, non-zero weight) that
a synapse layer call actually combines: for each non-zero input element, the number of
non-zero weights it meets on its way to some output. For a dense layer that is the number
of non-zero weights in the element's column; for a convolution it depends on the element's
position, because stride and zero padding decide how many kernel taps reach a valid output.
We get that count exactly as the *fan-out map*

    F[i, y, x] = ∂/∂x_{i,y,x} Σ_outputs conv(x, 1[w ≠ 0])   (evaluated at x = 1),

i.e. the number of (output, tap) pairs with a non-zero weight that read input ``(i, y, x)``;
then ``ops(t, b) = Σ 1[x_{t,b} ≠ 0] · F``.

A layer call (one layer, one sample, one time step) whose input holds only values in
{−1, 0, 1} is a call of accumulates (ACs): a spike selects a weight. Any other value (an
event count > 1, a graded payload) makes the whole call multiply-accumulates (MACs).
Counts are per sample, summed over the sample's valid time steps (``t < length``) and over
layers. These functions take plain tensors, so the float and the integer backends share them.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def conv_fanout(weight: torch.Tensor, in_shape: tuple[int, int, int], stride, padding) -> torch.Tensor:
    """Fan-out map ``(C, H, W)``: non-zero weights each input element of a conv meets.

    ``weight``: ``(out, in, kh, kw)`` (any dtype; only ``≠ 0`` matters), applied as
    ``torch.nn.functional.conv2d`` with the given stride and zero padding.
    """
    nonzero = (torch.as_tensor(weight).detach().cpu() != 0).double()
    with torch.enable_grad():   # callers often run under no_grad
        ones = torch.ones((1, *in_shape), dtype=torch.float64, requires_grad=True)
        out = F.conv2d(ones, nonzero, stride=stride, padding=padding)
        (grad,) = torch.autograd.grad(out.sum(), ones)
    return grad[0].round()


def dense_fanout(weight: torch.Tensor) -> torch.Tensor:
    """Fan-out ``(in,)`` of a dense layer: non-zero weights in each input's column."""
    return (torch.as_tensor(weight) != 0).sum(dim=0).double()


def layer_call_ops(x: torch.Tensor, fanout: torch.Tensor, chunk: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """Effective SynOps and AC-ness of each call: ``x (T, B, *in_shape)`` → ``(ops, binary)``.

    ``ops`` (T, B) float64 (integer-valued, exact below 2⁵³), ``binary`` (T, B) bool: the
    call's input is in {−1, 0, 1}, so its operations are ACs. Works through ``chunk`` time
    steps at a time so the float64 indicator never exceeds ``chunk`` steps of input.
    """
    weights = fanout.flatten().double().to(x.device)
    ops, binary = [], []
    for part in x.flatten(2).split(chunk):
        ops.append((part != 0).double() @ weights)
        binary.append(((part == 0) | (part.abs() == 1)).all(dim=2))
    return torch.cat(ops), torch.cat(binary)


def valid_steps(lengths: torch.Tensor | None, t: int, b: int, device=None) -> torch.Tensor:
    """(T, B) bool mask of the steps inside each recording (all steps if ``lengths`` is None)."""
    if lengths is None:
        return torch.ones((t, b), dtype=torch.bool, device=device)
    steps = torch.arange(t, device=device).unsqueeze(1)
    return steps < torch.as_tensor(lengths, device=device).unsqueeze(0)


def split_macs_acs(ops: torch.Tensor, binary: torch.Tensor,
                   lengths: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Sums (T, B) call counts over valid steps into per-sample ``(macs, acs)``, each (B,)."""
    macs, acs = cumulative_macs_acs(ops, binary, lengths)
    return macs[-1], acs[-1]


def cumulative_macs_acs(ops: torch.Tensor, binary: torch.Tensor,
                        lengths: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Cumulative per-sample ``(macs, acs)``, each (T, B): ``M[t, b] = Σ_{τ≤t, τ<length_b} ops[τ, b]``
    over the MAC calls (``A`` likewise over the AC calls).

    Steps at and after a recording's end add nothing, so a recording that ended holds its
    total from then on (as its scores are held, :func:`eevact.early.evaluate.held_scores`).
    """
    mask = valid_steps(lengths, *ops.shape, device=ops.device)
    ops = ops * mask
    return (ops * ~binary).cumsum(dim=0), (ops * binary).cumsum(dim=0)


def layer_fanout(layer: nn.Module, in_shape: tuple[int, ...]) -> torch.Tensor:
    """Fan-out map of an ``nn.Conv2d`` (given its input ``(C, H, W)``) or an ``nn.Linear``."""
    if isinstance(layer, nn.Conv2d):
        return conv_fanout(layer.weight.detach(), in_shape, layer.stride, layer.padding)
    if isinstance(layer, nn.Linear):
        return dense_fanout(layer.weight.detach())
    raise TypeError(f"no SynOps rule for {type(layer).__name__}")


class SynOpsCounter:
    """Accumulates per-sample SynOps layer by layer; pass it as ``model(x, record=counter)``.

    Counting each layer's input as the forward pass produces it means no layer's input is
    kept beyond its own call. :meth:`result` gives ``{"macs": (B,), "acs": (B,), "layers":
    {name: {"macs": (B,), "acs": (B,)}}, "macs_over_time": (T, B), "acs_over_time": (T, B)}``
    (float64 tensors holding integers): totals summed over the steps ``t < lengths[b]``, and
    the cumulative counts of all layers up to each step (:func:`cumulative_macs_acs`).
    """

    def __init__(self, model: nn.Module, lengths: torch.Tensor | None = None):
        self.model = model
        self.lengths = lengths
        self.layers: dict[str, dict[str, torch.Tensor]] = {}
        self.over_time: dict[str, torch.Tensor] = {}

    def __call__(self, name: str, x: torch.Tensor) -> None:
        fanout = layer_fanout(self.model.get_submodule(name), tuple(x.shape[2:]))
        macs, acs = cumulative_macs_acs(*layer_call_ops(x, fanout), self.lengths)
        self.layers[name] = {"macs": macs[-1], "acs": acs[-1]}
        for key, curve in (("macs", macs), ("acs", acs)):
            self.over_time[key] = curve if key not in self.over_time else self.over_time[key] + curve

    def result(self) -> dict:
        return {"macs": sum(o["macs"] for o in self.layers.values()),
                "acs": sum(o["acs"] for o in self.layers.values()),
                "layers": dict(self.layers),
                "macs_over_time": self.over_time.get("macs"),
                "acs_over_time": self.over_time.get("acs")}


def model_synops(model: nn.Module, inputs: dict[str, torch.Tensor],
                 lengths: torch.Tensor | None = None) -> dict:
    """Per-sample SynOps of one recorded forward pass (``model(x, record=True)``).

    ``inputs`` maps synapse module names to their input ``(T, B, ...)``; the result is that
    of :meth:`SynOpsCounter.result`.
    """
    counter = SynOpsCounter(model, lengths)
    for name, x in inputs.items():
        counter(name, x)
    return counter.result()
