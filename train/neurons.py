"""Float spiking neurons: pure step functions and thin ``nn.Module`` wrappers (norse style).

Every neuron is written once as a step function ``(input, state, params) -> (output,
state)`` that acts on one time step, vectorised over batch and neurons; the modules only
hold the trainable parameters and loop the step function over the leading time axis of a
time-major tensor ``(T, B, ...)``. For PLIF that loop is :class:`PLIFSequence`: the same
arithmetic as :func:`plif_step` with a hand-written backward pass through time, because
autograd through hundreds of tiny steps is what dominates CPU training time (tests pin
it to autograd through :func:`plif_step`). The integer twins of these units (``quantize/`` and
``sim/``) follow the same equations, which keeps the float, the reference and the Lava
ProcessModel easy to read side by side.

Units: states and inputs are dimensionless floats (the threshold ``theta`` sets the scale,
1.0 by default); decays ``alpha`` are per-step factors in (0, 1), one step being one bin of
the event encoding (2 ms by default).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from eevact.errors import InputError

#: Width parameter of the arctan surrogate (SpikingJelly's ``ATan`` default, used by PLIF).
SURROGATE_ALPHA = 2.0


def atan_surrogate_grad(x: torch.Tensor) -> torch.Tensor:
    """``dσ/dx = (a/2) / (1 + (π/2 · a · x)²)``, the arctan surrogate of ``H`` (``a`` = SURROGATE_ALPHA)."""
    a = SURROGATE_ALPHA
    return (a / 2) / (1 + (math.pi / 2 * a * x) ** 2)


class ATanSpike(torch.autograd.Function):
    """Heaviside step with the arctan surrogate gradient of Fang et al. (PLIF).

    Forward: ``s = H(x) = 1 if x >= 0 else 0`` (so ``H(v − θ)`` spikes at ``v ≥ θ``, the
    paper's threshold condition). Backward: the derivative of the smooth stand-in
    ``σ(x) = arctan(π/2 · a · x)/π + 1/2`` (:func:`atan_surrogate_grad`), which peaks at
    ``a/2 = 1`` at the threshold and decays like ``1/x²`` away from it, so neurons far from
    threshold still receive a (small) learning signal.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x)
        return heaviside(x)

    @staticmethod
    def backward(ctx, grad_output: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        return grad_output * atan_surrogate_grad(x)


def heaviside(x: torch.Tensor) -> torch.Tensor:
    """``H(x)``: 1 where ``x >= 0``, else 0, in the dtype of ``x`` (no gradient)."""
    return (x >= 0).to(x.dtype)


def spike(x: torch.Tensor) -> torch.Tensor:
    """``H(x)`` with the arctan surrogate gradient (see :class:`ATanSpike`)."""
    return ATanSpike.apply(x)


def plif_step(x: torch.Tensor, v: torch.Tensor, alpha: torch.Tensor,
              theta: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
    """One step of the parametric LIF neuron (PLIF) with hard reset to zero.

        v' = α·v + (1 − α)·x           (:func:`li_step`)
        s  = H(v' − θ)                 (spike at v' ≥ θ; arctan surrogate gradient)
        v_new = v'·(1 − s)

    ``x``: input current this step, ``v``: membrane after last step's reset (same shape);
    ``alpha``: decay in (0, 1), a scalar tensor (one per layer); ``theta``: threshold.
    Returns ``(s, v_new)``, ``s`` in {0, 1} with the dtype of ``x``.

    The reset is detached from the graph: the gradient flows through ``v'`` and the spike
    but not through the reset's ``−v'·s`` term. Backpropagating through the reset mostly
    adds a term that fights the spike's own gradient and is known to slow training
    (Zenke & Vogels 2021, SpikingJelly's ``detach_reset``); the forward values are the same.
    """
    v_pre = li_step(x, v, alpha)
    s = spike(v_pre - theta)
    return s, v_pre * (1 - s.detach())


class PLIFSequence(torch.autograd.Function):
    """:func:`plif_step` looped over T from ``v = 0``, with a hand-written backward pass.

    Same values as the loop (the same float operations: ``α·v`` plus ``(1 − α)·x``, and
    ``v' ≥ θ`` ⇔ ``v' − θ ≥ 0``), without an autograd graph: forward keeps only the
    inputs ``x`` and the post-reset membranes ``v``; backward walks time in reverse,
    recomputing ``v'[t] = li_step(x[t], v[t−1], α)`` and applying the chain rule of the
    step (detached reset, as in :func:`plif_step`)::

        g[t]     = ∂L/∂s[t] · σ'(v'[t] − θ) + (1 − s[t]) · α · g[t+1]      (g = ∂L/∂v')
        ∂L/∂x[t] = (1 − α) · g[t],    ∂L/∂α = Σ_t g[t] · (v[t−1] − x[t])

    Tests pin values and gradients to autograd through :func:`plif_step`. Working one
    step at a time keeps each step's temporaries in cache (whole-sequence tensor ops are
    memory-bound and slower here), and replaces ~30 autograd nodes per step by a handful
    of in-place operations: what makes 500-step sequences trainable on a CPU. Memory is
    two tensors per layer.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, alpha: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        states = torch.empty_like(x)
        fired = torch.empty(x.shape, dtype=torch.bool, device=x.device)
        leak = torch.empty_like(x[0])
        v = torch.zeros_like(x[0])
        one_minus_alpha = 1 - alpha
        for t in range(x.shape[0]):
            torch.mul(alpha, v, out=leak)
            v = torch.mul(one_minus_alpha, x[t], out=states[t]).add_(leak)    # v' = α·v + (1 − α)·x
            torch.ge(v, theta, out=fired[t])
            v.masked_fill_(fired[t], 0)                                        # hard reset where it spiked
        ctx.save_for_backward(x, states, alpha, theta)
        return fired.to(x.dtype)

    @staticmethod
    def backward(ctx, grad_spikes: torch.Tensor):
        x, states, alpha, theta = ctx.saved_tensors
        grad_x = torch.empty_like(x)
        grad_alpha = torch.zeros_like(x[0])
        g = torch.zeros_like(x[0])
        zero = torch.zeros_like(x[0])
        one_minus_alpha = 1 - alpha
        for t in range(x.shape[0] - 1, -1, -1):
            v_prev = states[t - 1] if t > 0 else zero
            above = li_step(x[t], v_prev, alpha).sub_(theta)
            carry = (alpha * g).masked_fill_(above >= 0, 0)                   # reset: no path to v'[t+1]
            g = torch.addcmul(carry, grad_spikes[t], atan_surrogate_grad(above))
            torch.mul(g, one_minus_alpha, out=grad_x[t])
            grad_alpha.addcmul_(g, v_prev - x[t])
        return grad_x, grad_alpha.sum().reshape(alpha.shape), None


def li_step(x: torch.Tensor, v: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """One step of the leaky integrator (no spikes): ``v_new = α·v + (1 − α)·x``.

    ``alpha`` broadcasts against ``x``: the readout uses one decay per class, shape ``(n,)``.
    """
    return alpha * v + (1 - alpha) * x


def _logit(p: float, what: str) -> float:
    if not 0.0 < p < 1.0:
        raise InputError(f"{what} must lie strictly between 0 and 1, got {p}")
    return math.log(p / (1 - p))


class PLIF(nn.Module):
    """A layer of PLIF neurons sharing one trainable decay ``α = sigmoid(raw_alpha)``.

    ``forward(x: (T, B, ...)) -> s: (T, B, ...)`` loops :func:`plif_step` over T from a zero
    membrane (via :class:`PLIFSequence`). ``theta`` is a float buffer (saved in the state
    dict, not trained).
    """

    def __init__(self, alpha_init: float = 0.5, theta: float = 1.0):
        super().__init__()
        self.raw_alpha = nn.Parameter(torch.tensor(_logit(alpha_init, "alpha_init")))
        self.register_buffer("theta", torch.tensor(float(theta)))

    @property
    def alpha(self) -> torch.Tensor:
        return torch.sigmoid(self.raw_alpha)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return PLIFSequence.apply(x, self.alpha, self.theta)


class LI(nn.Module):
    """Leaky integrators with one trainable decay per neuron, ``α = sigmoid(raw_alpha)``.

    ``forward(x: (T, B, n)) -> v: (T, B, n)`` loops :func:`li_step` over T from ``v = 0``.
    """

    def __init__(self, n: int, alpha_init: float = 0.9):
        super().__init__()
        self.raw_alpha = nn.Parameter(torch.full((n,), _logit(alpha_init, "readout alpha_init")))

    @property
    def alpha(self) -> torch.Tensor:
        return torch.sigmoid(self.raw_alpha)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        alpha = self.alpha
        v = torch.zeros_like(x[0])
        out = []
        for x_t in x:
            v = li_step(x_t, v, alpha)
            out.append(v)
        return torch.stack(out)
