"""Training for the trigger: the objective on windows cut from untrimmed streams (issue 22).

A batch of :class:`~eevact.eventdata.stream_windows.StreamWindows` holds **action windows**
(``label`` the class, the action from step ``onset`` on, idle or background before it)
and **rest windows** (``label`` −1, ``onset = T``: no action step). On a stream the
readout is a trigger: a class fires when its membrane crosses a level chosen after training
(``eevact calibrate-trigger``). So besides telling the classes apart during actions (the
paper's CEM/TET/Comb, unchanged, on the steps ``onset ≤ t < T`` of the action windows,
:mod:`eevact.train.losses`) the membranes must stay low while nothing happens. Two ways of
asking for that (``rest``):

* ``"hinge"``: every class membrane at or below ``0`` on every non-action step (the steps
  before ``onset`` of an action window, every step of a rest window), the squared hinge
  ``L_rest = (1/|R|) Σ_{(t,b)∈R} Σ_c max(0, v[t, b, c])²`` added with weight
  ``rest_weight``. CE fixes only the differences between classes; this fixes where they
  stand in idle, the level the trigger is compared to;
* ``"background"``: an extra readout class ``n`` ("nothing") that the rest windows are
  trained to with the paper's loss over all their steps (the action windows with it over
  ``n + 1`` classes); it is dropped from the readout when the model is saved
  (:func:`drop_background`), so the trigger never sees it. Softmax then only asks that
  ``v_background`` be highest at rest, not that the class membranes be low;
* ``"none"``: action windows only (no rest windows).

docs/design.md ("Training for the trigger") records which was chosen and the measurement
that chose it.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from eevact.errors import InputError
from eevact.train.losses import LossFn, action_steps_mask

#: The objectives for the non-action steps (module docstring).
REST_OBJECTIVES = ("hinge", "background", "none")
#: The keys of a run config's ``[streams]`` table (the fields of :class:`StreamTraining`).
STREAM_KEYS = ("max_lead_ms", "rest_per_action", "rest", "rest_weight")


@dataclass(frozen=True)
class StreamTraining:
    """How ``eevact train --streams`` cuts and weighs its windows. ``max_lead_ms``: the
    most idle/background before an action's onset in its window (ms; default half the
    window); ``rest_per_action``: rest windows per action window; ``rest``: the objective
    of the non-action steps (:data:`REST_OBJECTIVES`); ``rest_weight``: ``L_rest``'s weight
    (hinge)."""
    max_lead_ms: float | None = None
    rest_per_action: float = 1.0
    rest: str = "hinge"
    rest_weight: float = 1.0

    def check(self, window_ms: float, bin_ms: float) -> "StreamTraining":
        if self.rest not in REST_OBJECTIVES:
            raise InputError(f"rest objective {self.rest!r} is not one of {', '.join(REST_OBJECTIVES)}")
        for name in ("rest_per_action", "rest_weight"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise InputError(f"{name} must be a non-negative number, got {value!r}")
        lead = self.max_lead_ms
        if lead is not None and (isinstance(lead, bool) or not isinstance(lead, (int, float))
                                 or not 0 <= lead <= window_ms - bin_ms):
            raise InputError(f"max_lead_ms must be in [0, window − bin] = [0, {window_ms - bin_ms:g}] "
                             f"ms, got {lead!r}")
        return self

    def lead_us(self, window_us: int, bin_us: int) -> int:
        """The most lead in µs: ``max_lead_ms``, else half the window, on the bin grid."""
        if self.max_lead_ms is not None:
            return int(round(self.max_lead_ms * 1000))
        return min(window_us - bin_us, (window_us // 2) // bin_us * bin_us)

    @property
    def rest_windows(self) -> float:
        """Rest windows per action window actually drawn (none for ``"none"``)."""
        return 0.0 if self.rest == "none" else float(self.rest_per_action)

    @property
    def extra_classes(self) -> int:
        """Readout classes beyond the dataset's during training (the background class)."""
        return 1 if self.rest == "background" else 0

    def to_dict(self) -> dict:
        return asdict(self)


def rest_hinge(v: torch.Tensor, rest: torch.Tensor) -> torch.Tensor:
    """``(1/|R|) Σ_{(t,b)∈R} Σ_c max(0, v[t, b, c])²`` over the ``(T, B)`` mask ``rest``
    (0 when it is empty)."""
    if not bool(rest.any()):
        return v.sum() * 0.0
    return (torch.relu(v[rest]) ** 2).sum(dim=1).mean()


def stream_loss(paper: LossFn, options: StreamTraining, n_classes: int) -> LossFn:
    """The loss of a stream-window batch, ``fn(v, labels, lengths, onsets) -> dict``:
    ``{"loss", "action", ["rest"], parts of the paper loss...}`` (module docstring).
    ``n_classes``: the dataset's classes (the background class, if any, is index ``n``)."""

    def hinge(v, labels, lengths, onsets):
        act = labels >= 0
        parts = ({key: value for key, value in paper(v[:, act], labels[act], lengths[act], onsets[act]).items()}
                 if bool(act.any()) else {"loss": v.sum() * 0.0})
        non_action = ~action_steps_mask(lengths, v.shape[0], onsets, device=v.device) & \
            action_steps_mask(lengths, v.shape[0], None, device=v.device)
        parts["action"] = parts["loss"]
        parts["rest"] = rest_hinge(v, non_action)
        parts["loss"] = parts["action"] + options.rest_weight * parts["rest"]
        return parts

    def background(v, labels, lengths, onsets):
        rest = labels < 0
        target = torch.where(rest, torch.full_like(labels, n_classes), labels)
        parts = paper(v, target, lengths, torch.where(rest, torch.zeros_like(onsets), onsets))
        parts["action"] = parts["loss"]
        return parts

    def none(v, labels, lengths, onsets):
        parts = paper(v, labels, lengths, onsets)
        parts["action"] = parts["loss"]
        return parts

    return {"hinge": hinge, "background": background, "none": none}[options.rest]


def drop_background(state: dict, n_classes: int) -> dict:
    """A state dict with the readout cut to its first ``n_classes`` classes (the background
    class of ``rest = "background"`` removed: its Linear row, bias and LI decay)."""
    out = dict(state)
    for key in ("readout.linear.weight", "readout.linear.bias", "readout.li.raw_alpha"):
        out[key] = state[key][:n_classes]
    return out
