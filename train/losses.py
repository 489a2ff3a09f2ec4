"""Training losses on the readout membrane (paper, "Classification layer and loss").

``v`` is the LI readout membrane ``(T, B, n_classes)`` (one step = one time bin, 2 ms by
default), ``labels`` the targets ``(B,)`` and ``lengths`` ``(B,)`` the number of valid
(unpadded) steps of each sample; steps ``t ≥ lengths[b]`` are padding and never count.
``starts`` ``(B,)`` (optional, default 0) is each sample's first step of the action: a
training window cut from an untrimmed stream (:mod:`eevact.eventdata.stream_windows`)
holds idle or background before its onset, and the losses below see only the steps
``starts[b] ≤ t < lengths[b]`` (``T_b`` below is then ``lengths[b] − starts[b]`` steps,
counted from the start).
CE is the softmax cross-entropy ``CE(x, y) = −log(e^{x_y} / Σ_c e^{x_c})`` (nats); every
loss is averaged over the batch, each sample weighing the same:

* ``L_CEM = CE((1/T_b) Σ_{t<T_b} v[t], y)``: cross-entropy of the mean membrane;
* ``L_TET = (1/N_b) Σ_{t∈S_b} CE(v[t], y)``: mean cross-entropy of the membrane sampled
  every ``every``-th step, ``S_b = {every−1, 2·every−1, 3·every−1, …} ∩ [0, T_b)`` (the
  last step of each ``every``-step window; ``N_b = ⌊T_b / every⌋``; steps counted from
  the start). A sample shorter than ``every`` steps (``N_b = 0``) uses its last valid
  step, ``S_b = {T_b − 1}``;
* ``L_Comb = L_CEM + L_TET``.

The paper names TET's sampling ("every n-th timestep", "N-times sampled") but not ``n``.
The default :data:`DEFAULT_TET_EVERY` = 10 steps samples every 20 ms at 2 ms bins: 50
samples of a 1000 ms training crop, dense enough to push for early predictions at the
time resolution early recognition is reported at, sparse enough that CEM's mean is not
duplicated step for step. ``every`` counts steps, so at a 1 ms bin the same value samples
every 10 ms.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch.nn import functional as F

from eevact.errors import InputError
from eevact.eventdata.events import positive_int
from eevact.early.synops import valid_steps

#: TET samples every this many steps unless told otherwise (20 ms at 2 ms bins, see above).
DEFAULT_TET_EVERY = 10


def action_steps_mask(lengths: torch.Tensor, t: int, starts: torch.Tensor | None = None,
                      device=None) -> torch.Tensor:
    """``(T, B)`` bool mask of the steps the losses see: ``starts[b] ≤ t < lengths[b]``."""
    mask = valid_steps(lengths, t, len(lengths), device=device)
    if starts is not None:
        steps = torch.arange(t, device=device).unsqueeze(1)
        mask = mask & (steps >= torch.as_tensor(starts, device=device).unsqueeze(0))
    return mask


def _counted(lengths: torch.Tensor, starts: torch.Tensor | None) -> torch.Tensor:
    """``T_b``: the steps each sample's loss sees."""
    return lengths if starts is None else lengths - torch.as_tensor(starts, device=lengths.device)


def mean_membrane(v: torch.Tensor, lengths: torch.Tensor, starts: torch.Tensor | None = None
                  ) -> torch.Tensor:
    """Mean of ``v (T, B, n)`` over each sample's valid steps → ``(B, n)``:
    ``(1/T_b) Σ_{starts[b] ≤ t < lengths[b]} v[t, b]``."""
    mask = action_steps_mask(lengths, v.shape[0], starts, device=v.device).unsqueeze(-1)
    counted = _counted(torch.as_tensor(lengths, device=v.device), starts)
    return (v * mask).sum(dim=0) / counted.clamp(min=1).unsqueeze(-1).to(v.device, v.dtype)


def cem_loss(v: torch.Tensor, labels: torch.Tensor, lengths: torch.Tensor,
             starts: torch.Tensor | None = None) -> torch.Tensor:
    """``L_CEM = CE(mean_{starts ≤ t < lengths} v[t], y)``, averaged over the batch (nats)."""
    return F.cross_entropy(mean_membrane(v, lengths, starts), labels)


def tet_steps(lengths: torch.Tensor, t: int, every: int, device=None,
              starts: torch.Tensor | None = None) -> torch.Tensor:
    """``(T, B)`` bool mask of the steps TET samples: ``starts[b] + every−1, starts[b] +
    2·every−1, … < lengths[b]``, or ``lengths[b] − 1`` alone for a sample with fewer than
    ``every`` steps from its start (module docstring)."""
    every = positive_int("tet_every", every)
    lengths = torch.as_tensor(lengths, device=device)
    first = torch.zeros_like(lengths) if starts is None else torch.as_tensor(starts, device=device)
    steps = torch.arange(t, device=device).unsqueeze(1) - first.unsqueeze(0)   # from each start
    sampled = ((steps + 1) % every == 0) & (steps >= 0) & (steps < (lengths - first).unsqueeze(0))
    short = lengths - first < every
    return sampled | (short.unsqueeze(0) & (steps == (lengths - first - 1).unsqueeze(0)))


def tet_loss(v: torch.Tensor, labels: torch.Tensor, lengths: torch.Tensor, every: int = DEFAULT_TET_EVERY,
             starts: torch.Tensor | None = None) -> torch.Tensor:
    """``L_TET = (1/N_b) Σ_{t∈S_b} CE(v[t], y)`` per sample, averaged over the batch (nats).

    ``S_b`` are the steps ``every−1, 2·every−1, … < T_b`` (0-based, from ``starts[b]``),
    the sample's last valid step if it has fewer than ``every``; see the module docstring.
    """
    t, b = v.shape[:2]
    mask = tet_steps(lengths, t, every, device=v.device, starts=starts).to(v.dtype)   # (T, B)
    ce = F.cross_entropy(v.flatten(0, 1), labels.repeat(t), reduction="none").view(t, b)
    return ((ce * mask).sum(dim=0) / mask.sum(dim=0)).mean()


def comb_loss(v: torch.Tensor, labels: torch.Tensor, lengths: torch.Tensor, every: int = DEFAULT_TET_EVERY,
              starts: torch.Tensor | None = None) -> torch.Tensor:
    """``L_Comb = L_CEM + L_TET`` (nats)."""
    return cem_loss(v, labels, lengths, starts) + tet_loss(v, labels, lengths, every, starts)


#: The loss functions by name (``--loss``).
LOSSES: dict[str, Callable[..., torch.Tensor]] = {"cem": cem_loss, "tet": tet_loss, "comb": comb_loss}

#: ``fn(v, labels, lengths, starts=None) -> {"loss": total, part: value, ...}``, the parts
#: being what is logged.
LossFn = Callable[..., dict[str, torch.Tensor]]


def make_loss(name: str, tet_every: int | None = None) -> LossFn:
    """The named loss as ``fn(v, labels, lengths, starts=None) -> dict``: ``{"loss": L}`` for
    cem and tet, ``{"loss": L_CEM + L_TET, "cem": L_CEM, "tet": L_TET}`` for comb.
    ``tet_every`` (steps, default :data:`DEFAULT_TET_EVERY`) only matters for tet and comb."""
    if name not in LOSSES:
        raise InputError(f"unknown loss {name!r} (choose from {', '.join(LOSSES)})")
    every = DEFAULT_TET_EVERY if tet_every is None else positive_int("tet_every", tet_every)

    def cem(v, labels, lengths, starts=None):
        return {"loss": cem_loss(v, labels, lengths, starts)}

    def tet(v, labels, lengths, starts=None):
        return {"loss": tet_loss(v, labels, lengths, every, starts)}

    def comb(v, labels, lengths, starts=None):
        parts = {"cem": cem_loss(v, labels, lengths, starts), "tet": tet_loss(v, labels, lengths, every, starts)}
        return {"loss": parts["cem"] + parts["tet"], **parts}

    return {"cem": cem, "tet": tet, "comb": comb}[name]
