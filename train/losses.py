"""Training losses on the readout membrane (paper, "Classification layer and loss").

``v`` is the LI readout membrane ``(T, B, n_classes)`` (one step = one time bin, 2 ms by
default), ``labels`` the targets ``(B,)`` and ``lengths`` ``(B,)`` the number of valid
(unpadded) steps of each sample; steps ``t ≥ lengths[b]`` are padding and never count.
CE is the softmax cross-entropy ``CE(x, y) = −log(e^{x_y} / Σ_c e^{x_c})`` (nats); every
loss is averaged over the batch, each sample weighing the same:

* ``L_CEM = CE((1/T_b) Σ_{t<T_b} v[t], y)``: cross-entropy of the mean membrane;
* ``L_TET = (1/N_b) Σ_{t∈S_b} CE(v[t], y)``: mean cross-entropy of the membrane sampled
  every ``every``-th step, ``S_b = {every−1, 2·every−1, 3·every−1, …} ∩ [0, T_b)`` (the
  last step of each ``every``-step window; ``N_b = ⌊T_b / every⌋``). A sample shorter
  than ``every`` steps (``N_b = 0``) uses its last valid step, ``S_b = {T_b − 1}``;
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


def mean_membrane(v: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Mean of ``v (T, B, n)`` over each sample's valid steps → ``(B, n)``:
    ``(1/T_b) Σ_{t<T_b} v[t, b]``."""
    mask = valid_steps(lengths, v.shape[0], v.shape[1], device=v.device).unsqueeze(-1)
    return (v * mask).sum(dim=0) / lengths.clamp(min=1).unsqueeze(-1).to(v.device, v.dtype)


def cem_loss(v: torch.Tensor, labels: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """``L_CEM = CE(mean_{t<T_b} v[t], y)``, averaged over the batch (nats)."""
    return F.cross_entropy(mean_membrane(v, lengths), labels)


def tet_steps(lengths: torch.Tensor, t: int, every: int, device=None) -> torch.Tensor:
    """``(T, B)`` bool mask of the steps TET samples: ``t = every−1, 2·every−1, … < T_b``,
    or ``T_b − 1`` alone for a sample shorter than ``every`` (module docstring)."""
    every = positive_int("tet_every", every)
    lengths = torch.as_tensor(lengths, device=device)
    steps = torch.arange(t, device=device).unsqueeze(1)
    sampled = ((steps + 1) % every == 0) & (steps < lengths.unsqueeze(0))
    short = lengths < every
    return sampled | (short.unsqueeze(0) & (steps == (lengths - 1).unsqueeze(0)))


def tet_loss(v: torch.Tensor, labels: torch.Tensor, lengths: torch.Tensor, every: int = DEFAULT_TET_EVERY
             ) -> torch.Tensor:
    """``L_TET = (1/N_b) Σ_{t∈S_b} CE(v[t], y)`` per sample, averaged over the batch (nats).

    ``S_b`` are the steps ``every−1, 2·every−1, … < T_b`` (0-based), the sample's last
    valid step if it has fewer than ``every``; see the module docstring.
    """
    t, b = v.shape[:2]
    mask = tet_steps(lengths, t, every, device=v.device).to(v.dtype)            # (T, B)
    ce = F.cross_entropy(v.flatten(0, 1), labels.repeat(t), reduction="none").view(t, b)
    return ((ce * mask).sum(dim=0) / mask.sum(dim=0)).mean()


def comb_loss(v: torch.Tensor, labels: torch.Tensor, lengths: torch.Tensor, every: int = DEFAULT_TET_EVERY
              ) -> torch.Tensor:
    """``L_Comb = L_CEM + L_TET`` (nats)."""
    return cem_loss(v, labels, lengths) + tet_loss(v, labels, lengths, every)


#: The loss functions by name (``--loss``).
LOSSES: dict[str, Callable[..., torch.Tensor]] = {"cem": cem_loss, "tet": tet_loss, "comb": comb_loss}

#: ``fn(v, labels, lengths) -> {"loss": total, part: value, ...}``, the parts being what is logged.
LossFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], dict[str, torch.Tensor]]


def make_loss(name: str, tet_every: int | None = None) -> LossFn:
    """The named loss as ``fn(v, labels, lengths) -> dict``: ``{"loss": L}`` for cem and
    tet, ``{"loss": L_CEM + L_TET, "cem": L_CEM, "tet": L_TET}`` for comb. ``tet_every``
    (steps, default :data:`DEFAULT_TET_EVERY`) only matters for tet and comb."""
    if name not in LOSSES:
        raise InputError(f"unknown loss {name!r} (choose from {', '.join(LOSSES)})")
    every = DEFAULT_TET_EVERY if tet_every is None else positive_int("tet_every", tet_every)

    def cem(v, labels, lengths):
        return {"loss": cem_loss(v, labels, lengths)}

    def tet(v, labels, lengths):
        return {"loss": tet_loss(v, labels, lengths, every)}

    def comb(v, labels, lengths):
        parts = {"cem": cem_loss(v, labels, lengths), "tet": tet_loss(v, labels, lengths, every)}
        return {"loss": parts["cem"] + parts["tet"], **parts}

    return {"cem": cem, "tet": tet, "comb": comb}[name]
