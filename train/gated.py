"""Event-based gated units of the fusion layer: EGU (the paper's) and EGRU (Subramoney et al.).

Both emit sparse, real-valued (graded) events ``e = c·H(c − ϑ)``: the internal state ``c``
itself where it reaches the unit's threshold ``ϑ``, zero elsewhere. Both reset by
subtraction: the EGU subtracts its last event after gating, ``c[t] = … − e[t−1]`` (the
paper's EGU equation); the EGRU subtracts its threshold right after the event, before the
next gating (the EvNN code), which keeps its gradients through long sequences bounded
(docs/units.md compares the two and has the measurement). ``H`` has the triangular pseudo-derivative of the EGRU
authors' code, ``dH/dx ≈ γ·max(0, 1 − |x|/w)`` (:data:`DAMPENING` γ, :data:`SUPPORT` w).

Norse style as :mod:`eevact.train.neurons`: a pure step function ``(input, state, params) ->
(output, state)`` per unit and a module that computes the input projections for all T at
once (one ``nn.Linear`` named ``linear``, so SynOps counting sees it as ``fusion.linear``)
and loops only the recurrence over the leading time axis. Gradients: autograd through the
loop; the state is ``(B, H)``, small next to the conv layers (docs/units.md has the timing).

Units: dimensionless; one step is one bin of the event encoding. Thresholds ``ϑ`` are
trainable per unit, clamped to [0, 1] in the forward pass (EvNN).
"""
from __future__ import annotations

import torch
from torch import nn

from eevact.train.neurons import SequenceDropout

#: Height γ of the triangular pseudo-derivative of ``H`` (EvNN's ``dampening_factor``).
DAMPENING = 0.7
#: Half-width of its support, in state units (EvNN's ``pseudo_derivative_support`` = 1/w = 1).
SUPPORT = 1.0
#: Thresholds are clamped to this range in every forward pass (EvNN).
THRESHOLD_RANGE = (0.0, 1.0)


def event_pseudo_grad(x: torch.Tensor) -> torch.Tensor:
    """``γ·max(0, 1 − |x|/w)``: the triangular stand-in for ``dH/dx`` (γ = DAMPENING, w = SUPPORT)."""
    return DAMPENING * torch.clamp(1 - x.abs() / SUPPORT, min=0)


class EventStep(torch.autograd.Function):
    """``H(x)`` (1 where ``x >= 0``) forward, :func:`event_pseudo_grad` backward."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x)
        return (x >= 0).to(x.dtype)

    @staticmethod
    def backward(ctx, grad_output: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        return grad_output * event_pseudo_grad(x)


def events(c: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Graded events ``e = c·H(c − ϑ)`` (pseudo-derivative through ``H``)."""
    return c * EventStep.apply(c - theta)


def egu_step(u: torch.Tensor, z: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor],
             theta: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """One step of the event-based gated unit (EGU, the paper's equations)::

        u[t] = σ(W_u·s[t] + b_u)                    update gate (``u`` given, in (0, 1))
        z[t] = W_z·s[t] + b_z                       candidate (no range restriction)
        c[t] = u[t]·c[t−1] + (1 − u[t])·z[t] − e[t−1]
        e[t] = c[t]·H(c[t] − ϑ)

    The gates depend on the input only (no recurrent weights), so the caller computes ``u``
    and ``z`` for all steps at once. ``state = (c, e)`` of the last step (zeros at the start),
    ``theta``: per-unit thresholds. Returns ``(e, (c, e))``, shapes ``(B, H)``.
    """
    c, e = state
    c = u * c + (1 - u) * z - e
    e = events(c, theta)
    return e, (c, e)


def egru_step(x_proj: torch.Tensor, recurrent: nn.Linear, state: tuple[torch.Tensor, torch.Tensor],
              theta: torch.Tensor, sigmoid=torch.sigmoid,
              tanh=torch.tanh) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """One step of the event-based GRU (EGRU, Subramoney et al. 2023)::

        [a_u, a_r, a_z] = W·s[t] + b                (``x_proj``, computed for all t at once)
        [h_u, h_r, h_z] = R·e[t−1] + b_R            (``recurrent``: its own previous events)
        u[t] = σ(a_u + h_u),   r[t] = σ(a_r + h_r)  update and reset gates
        z[t] = tanh(a_z + r[t]·h_z)                 candidate (reset gate after the product)
        ĉ[t] = u[t]·c[t−1] + (1 − u[t])·z[t]        state before the event
        o[t] = H(ĉ[t] − ϑ),   e[t] = ĉ[t]·o[t]      graded events
        c[t] = ĉ[t] − ϑ·o[t]                        reset by subtracting the threshold

    The reset is the EvNN code's (``output_gate``): it subtracts ``ϑ``, not the event, and
    before the next gating. Its step Jacobian ``∂c[t]/∂c[t−1] = u·(1 − ϑ·o')`` (recurrent
    path aside) stays inside (0, 1); the EGU's ``− e[t−1]`` after gating gives
    ``u − o − ĉ·o'``, below −1 for a unit that fired whenever ``u < ĉ·o'``, which made
    gradients through 500 steps grow without bound (docs/units.md has the measurement).

    ``state = (c, e)`` of the last step, ``c`` after its reset (zeros at the start).
    ``sigmoid``, ``tanh``: the gate functions (a float twin of the integer unit passes the
    piecewise-linear ones, ``benchmarks/quantization_budget.py``). Returns ``(e, (c, e))``.
    """
    c, e = state
    a_u, a_r, a_z = x_proj.chunk(3, dim=-1)
    h_u, h_r, h_z = recurrent(e).chunk(3, dim=-1)
    u = sigmoid(a_u + h_u)
    r = sigmoid(a_r + h_r)
    z = tanh(a_z + r * h_z)
    c = u * c + (1 - u) * z
    fired = EventStep.apply(c - theta)
    e = c * fired
    return e, (c - theta * fired, e)


def _init_linear(layer: nn.Linear) -> nn.Linear:
    """EvNN's initialisation: Xavier-normal weights (gain 1), zero biases."""
    nn.init.xavier_normal_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class _EventUnit(nn.Module):
    """Shared parts: per-unit thresholds, dropout after the events, the ``threshold`` view,
    and the gate functions ``sigmoid`` / ``tanh`` (the exact ones; an instance may replace
    them, as the float twin of the integer unit does with its piecewise-linear tables)."""

    sigmoid = staticmethod(torch.sigmoid)
    tanh = staticmethod(torch.tanh)

    def __init__(self, hidden: int, theta_init: float, dropout: float):
        super().__init__()
        self.hidden = int(hidden)
        self.theta = nn.Parameter(torch.full((self.hidden,), float(theta_init)))
        self.dropout = SequenceDropout(dropout)

    @property
    def threshold(self) -> torch.Tensor:
        """The thresholds in use, ``clamp(theta, 0, 1)``, shape ``(H,)``."""
        return self.theta.clamp(*THRESHOLD_RANGE)


class EGU(_EventUnit):
    """Fusion layer of EGUs: ``(T, B, N)`` spikes → ``(T, B, H)`` graded events, then dropout.

    ``linear`` is one ``nn.Linear(N, 2H)``: rows ``[0, H)`` give the update gate's
    pre-activation, rows ``[H, 2H)`` the candidate ``z``. Loops :func:`egu_step` over T.
    """

    def __init__(self, in_features: int, hidden: int, theta_init: float = 0.3, dropout: float = 0.0):
        super().__init__(hidden, theta_init, dropout)
        self.linear = _init_linear(nn.Linear(in_features, 2 * self.hidden))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pre_u, z = self.linear(x).chunk(2, dim=-1)
        u = self.sigmoid(pre_u)
        theta = self.threshold
        state = (torch.zeros_like(z[0]), torch.zeros_like(z[0]))
        out = []
        for t in range(x.shape[0]):
            e, state = egu_step(u[t], z[t], state, theta)
            out.append(e)
        return self.dropout(torch.stack(out))


class EGRU(_EventUnit):
    """Fusion layer of EGRUs: ``(T, B, N)`` spikes → ``(T, B, H)`` graded events, then dropout.

    ``linear`` is ``nn.Linear(N, 3H)`` (rows: update, reset, candidate), applied to all
    steps at once; ``recurrent`` is ``nn.Linear(H, 3H)`` applied in the loop to the unit's
    own previous events ``e[t−1]`` (zeros at ``t = 0``). ``forward(x, return_recurrent_input=True)``
    also returns that shifted event tensor ``(T, B, H)``: the input of ``recurrent``, what
    SynOps counting records as ``fusion.recurrent``. Dropout acts on the output only; the
    recurrence sees the undropped events.
    """

    def __init__(self, in_features: int, hidden: int, theta_init: float = 0.3, dropout: float = 0.0):
        super().__init__(hidden, theta_init, dropout)
        self.linear = _init_linear(nn.Linear(in_features, 3 * self.hidden))
        self.recurrent = _init_linear(nn.Linear(self.hidden, 3 * self.hidden))

    def forward(self, x: torch.Tensor, return_recurrent_input: bool = False):
        proj = self.linear(x)
        theta = self.threshold
        zero = proj.new_zeros(proj.shape[1], self.hidden)
        state = (zero, zero)
        out = []
        for t in range(x.shape[0]):
            e, state = egru_step(proj[t], self.recurrent, state, theta, self.sigmoid, self.tanh)
            out.append(e)
        e_all = torch.stack(out)
        y = self.dropout(e_all)
        if return_recurrent_input:
            return y, torch.cat([zero.unsqueeze(0), e_all[:-1]], dim=0)
        return y
