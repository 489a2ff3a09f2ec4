"""Exact counting over a chunk of recorded steps: what every unit's observer shares.

A unit's observer (``NeuronRule.observe``, :mod:`eevact.sim.observe`) recomputes, from its
rule and the recorded values of the step before, the value that met a clip or a wrap, and
counts the (step, unit) pairs where it did, over each recording's valid steps only. These
are the three pieces every observer uses; they import nothing of the reference, so that a
rule module can use them next to its rule.
"""
from __future__ import annotations

import torch


def peak(*tensors) -> int:
    """``Σ max|x|`` over the tensors (or ints): a bound on ``|Σ x|`` (0 for none)."""
    return sum(int(t.abs().max()) if torch.is_tensor(t) and t.numel() else abs(int(t))
               for t in tensors)


def previous(chunk: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
    """Each step's value one step earlier: ``before`` then ``chunk[:-1]``."""
    return torch.cat([before.unsqueeze(0), chunk[:-1]])


def count(counts: dict, key: str, mask: torch.Tensor, valid: torch.Tensor) -> None:
    """Adds to ``counts[key]`` the pairs where ``mask (T, B, …)`` holds on a valid step
    (``valid (T, B)``: ``t < length`` of each recording)."""
    v = valid.reshape(valid.shape + (1,) * (mask.dim() - 2))
    counts[key] = counts.get(key, 0) + int((mask & v).sum())
