"""Float spiking neurons: pure step functions and thin ``nn.Module`` wrappers (norse style).

Every neuron is written once as a step function ``(input, state, params) -> (output,
state)`` that acts on one time step, vectorised over batch and neurons; the modules only
hold the trainable parameters and loop the step function over the leading time axis of a
time-major tensor ``(T, B, ...)``. For PLIF and adLIF that loop is :class:`PLIFSequence` /
:class:`ADLIFSequence`: the same arithmetic as :func:`plif_step` / :func:`adlif_step` with a
hand-written backward pass through time, because autograd through hundreds of tiny steps
is what dominates CPU training time (tests pin both to autograd through the step
functions). docs/units.md has the equations and the choices behind them. The integer twins of these units (``quantize/`` and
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
from eevact.train.units import FloatUnit, register_unit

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


class SequenceDropout(nn.Module):
    """Dropout whose mask is drawn once per sequence and shared by all time steps.

    A fresh mask per step would only add noise to spike trains; a fixed mask drops whole
    neurons for a sample, which is what regularises an SNN (SpikingJelly's ``Dropout``).
    Kept values are scaled by ``1/(1 − p)``; identity in eval mode. ``(T, B, ...)`` in and out.
    """

    def __init__(self, p: float):
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = torch.empty_like(x[0]).bernoulli_(1 - self.p) / (1 - self.p)
        return x * keep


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


# ---------------------------------------------------------------------------------------
# adLIF: adaptive LIF with a second (adaptation) state, per-channel trainable parameters.

#: Stable ranges of the adLIF parameters, per step (the adLIF authors' code, sparch
#: ``models/snns.py``): membrane decay α ∈ [e^(−1/5), e^(−1/25)] (τ 5…25 steps), adaptation
#: decay β ∈ [e^(−1/30), e^(−1/120)] (τ 30…120 steps), subthreshold coupling a ∈ [−1, 1],
#: spike-triggered adaptation b ∈ [0, 2]. Initialised uniformly inside and clamped to them
#: in every forward pass.
ADLIF_ALPHA_RANGE = (math.exp(-1 / 5), math.exp(-1 / 25))
ADLIF_BETA_RANGE = (math.exp(-1 / 30), math.exp(-1 / 120))
ADLIF_A_RANGE = (-1.0, 1.0)
ADLIF_B_RANGE = (0.0, 2.0)


#: The two readings of the adaptation's membrane term (docs/units.md, "Update order"):
#: ``"paper"`` — ``w[t]`` is driven by ``a·v[t−1]``, the last step's (post-reset) membrane,
#: the paper's equation as the issue reads it; ``"sparch"`` — by ``a·v̂[t]``, this step's
#: membrane before its reset, the timing of the adLIF authors' code.
ADLIF_ORDERS = ("paper", "sparch")


def adlif_step(x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor], alpha: torch.Tensor,
               beta: torch.Tensor, a: torch.Tensor, b: torch.Tensor, theta: torch.Tensor | float,
               order: str = "paper") -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """One step of the adaptive LIF neuron (adLIF) with hard reset to zero.

        v̂[t] = α·v[t−1] + (1 − α)·(x[t] − w[t−1])       membrane before reset
        s[t] = H(v̂[t] − θ)                               arctan surrogate gradient
        w[t] = β·w[t−1] + (1 − β)·(a·c[t] + b·s[t])       adaptation current
        v[t] = v̂[t]·(1 − s[t])                           hard reset (detached, as PLIF)

    with the coupling membrane ``c[t] = v[t−1]`` for ``order="paper"`` (the paper's ``u[t−1]``
    read as the last step's membrane) or ``c[t] = v̂[t]`` for ``order="sparch"`` (the adLIF
    authors' timing: this step's membrane before the reset; docs/units.md). ``x``: input
    current, ``state = (v, w)``: post-reset membrane and adaptation of the last step (zeros
    at the start); ``alpha``, ``beta``, ``a``, ``b``: per-channel parameters broadcasting
    against ``x`` (already in their ranges); ``theta``: threshold. Returns ``(s, (v, w))``;
    all dimensionless.
    """
    if order not in ADLIF_ORDERS:
        raise InputError(f"adLIF order must be one of {', '.join(ADLIF_ORDERS)}, got {order!r}")
    v, w = state
    v_pre = alpha * v + (1 - alpha) * (x - w)
    s = spike(v_pre - theta)
    coupling = v if order == "paper" else v_pre
    w_new = beta * w + (1 - beta) * (a * coupling + b * s)
    return s, (v_pre * (1 - s.detach()), w_new)


class ADLIFSequence(torch.autograd.Function):
    """:func:`adlif_step` looped over T from ``v = w = 0``, with a hand-written backward.

    Forward keeps the inputs ``x``, the pre-reset membranes ``v̂`` and the adaptation ``w``
    (three tensors per layer). Backward walks time in reverse with ``g = ∂L/∂v̂[t]`` and
    ``A = ∂L/∂w[t]`` (total derivatives), σ' the surrogate at ``v̂[t] − θ``, ``k_a = (1 − β)·a``,
    ``k_b = (1 − β)·b``, and ``c[t]`` the coupling membrane of :func:`adlif_step`::

        A[t]     = β·A[t+1] − (1 − α)·g[t+1]
        paper:   g[t] = (∂L/∂s[t] + k_b·A[t])·σ'[t] + (1 − s[t])·(α·g[t+1] + k_a·A[t+1])
        sparch:  g[t] = (∂L/∂s[t] + k_b·A[t])·σ'[t] + k_a·A[t] + (1 − s[t])·α·g[t+1]
        ∂L/∂x[t] = (1 − α)·g[t]
        ∂L/∂α = Σ g[t]·(v[t−1] − x[t] + w[t−1]),   ∂L/∂β = Σ A[t]·(w[t−1] − a·c[t] − b·s[t])
        ∂L/∂a = (1 − β)·Σ A[t]·c[t],              ∂L/∂b = (1 − β)·Σ A[t]·s[t]

    (sums over time and every axis a parameter is broadcast over). Tests pin values and
    gradients of both orders to autograd through :func:`adlif_step` in float64.
    """

    @staticmethod
    def forward(ctx, x, alpha, beta, a, b, theta, order: str = "paper"):
        v_pre = torch.empty_like(x)
        adapt = torch.empty_like(x)
        v = torch.zeros_like(x[0])
        w = torch.zeros_like(x[0])
        one_minus_alpha = 1 - alpha
        k_a = (1 - beta) * a
        k_b = (1 - beta) * b
        same_step = order == "sparch"
        for t in range(x.shape[0]):
            cur = torch.sub(x[t], w).mul_(one_minus_alpha)
            vt = torch.addcmul(cur, alpha, v, out=v_pre[t])                    # v̂ = α·v + (1 − α)(x − w)
            fired = vt >= theta
            w = torch.addcmul(beta * w, k_a, vt if same_step else v, out=adapt[t])
            w.add_(k_b * fired)                                                 # w = βw + (1 − β)(a·c + b·s)
            v = vt.masked_fill(fired, 0)
        ctx.same_step = same_step
        ctx.save_for_backward(x, v_pre, adapt, alpha, beta, a, b, theta)
        return (v_pre >= theta).to(x.dtype)

    @staticmethod
    def backward(ctx, grad_spikes):
        x, v_pre, adapt, alpha, beta, a, b, theta = ctx.saved_tensors
        same_step = ctx.same_step
        one_minus_alpha = 1 - alpha
        one_minus_beta = 1 - beta
        k_a = one_minus_beta * a
        k_b = one_minus_beta * b
        zero = torch.zeros_like(x[0])
        grad_x = torch.empty_like(x)
        g_next, a_next = zero, zero            # g[t+1], A[t+1]: nothing after the last step
        acc_alpha = torch.zeros_like(x[0])
        acc_w = torch.zeros_like(x[0])       # Σ A·w[t−1]
        acc_c = torch.zeros_like(x[0])       # Σ A·c[t]
        acc_s = torch.zeros_like(x[0])       # Σ A·s[t]
        for t in range(x.shape[0] - 1, -1, -1):
            above = v_pre[t] - theta
            fired = above >= 0
            v_prev = v_pre[t - 1].masked_fill(v_pre[t - 1] >= theta, 0) if t > 0 else zero
            w_prev = adapt[t - 1] if t > 0 else zero
            a_t = torch.addcmul(beta * a_next, one_minus_alpha, g_next, value=-1)          # A[t]
            into_reset = alpha * g_next                                                    # via v[t] -> v̂[t+1]
            if same_step:
                g_t = torch.addcmul(grad_spikes[t], k_b, a_t).mul_(atan_surrogate_grad(above)).addcmul_(k_a, a_t)
            else:
                into_reset.addcmul_(k_a, a_next)                                           # and v[t] -> w[t+1]
                g_t = torch.addcmul(grad_spikes[t], k_b, a_t).mul_(atan_surrogate_grad(above))
            g_t.add_(into_reset.masked_fill_(fired, 0))                                    # reset: no path onwards
            torch.mul(g_t, one_minus_alpha, out=grad_x[t])
            acc_alpha.addcmul_(g_t, v_prev - x[t] + w_prev)
            acc_w.addcmul_(a_t, w_prev)
            acc_c.addcmul_(a_t, v_pre[t] if same_step else v_prev)
            acc_s.add_(a_t.masked_fill(~fired, 0))
            g_next, a_next = g_t, a_t

        def reduce(value, like):
            return value.sum_to_size(like.shape)

        sum_c, sum_s = reduce(acc_c, a), reduce(acc_s, b)
        grad_beta = reduce(acc_w, beta) - a * sum_c - b * sum_s
        return (grad_x, reduce(acc_alpha, alpha), grad_beta, one_minus_beta * sum_c,
                one_minus_beta * sum_s, None, None)


class ADLIF(nn.Module):
    """A layer of adLIF neurons with per-channel trainable ``alpha``, ``beta``, ``a``, ``b``.

    ``forward(x: (T, B, C, ...)) -> s: (T, B, C, ...)``: one value of each parameter per
    channel ``C`` (axis 2), broadcast over any spatial axes of a conv layer ``(T, B, C, H, W)``;
    a dense layer ``(T, B, n)`` has one per neuron. Parameters start uniform in their ranges
    (:data:`ADLIF_ALPHA_RANGE` …, drawn from the seeded torch RNG) and are clamped to them in
    the forward pass; ``theta`` is a float buffer (not trained). Loops :func:`adlif_step`
    over T from zero state via :class:`ADLIFSequence`; ``order`` picks the adaptation's
    membrane term (:data:`ADLIF_ORDERS`).
    """

    def __init__(self, channels: int, theta: float = 1.0, order: str = "paper"):
        super().__init__()
        if order not in ADLIF_ORDERS:
            raise InputError(f"adLIF order must be one of {', '.join(ADLIF_ORDERS)}, got {order!r}")
        self.channels = int(channels)
        self.order = order

        def uniform(bounds):
            return nn.Parameter(torch.empty(self.channels).uniform_(*bounds))

        self.alpha = uniform(ADLIF_ALPHA_RANGE)
        self.beta = uniform(ADLIF_BETA_RANGE)
        self.a = uniform(ADLIF_A_RANGE)
        self.b = uniform(ADLIF_B_RANGE)
        self.register_buffer("theta", torch.tensor(float(theta)))

    def clamped(self, ndim: int) -> tuple[torch.Tensor, ...]:
        """``(α, β, a, b)`` clamped to their ranges, shaped to broadcast over an ``ndim``-D
        ``(T, B, C, ...)`` input (``(C,)`` + one singleton per axis after C)."""
        shape = (self.channels,) + (1,) * (ndim - 3)
        return tuple(p.clamp(lo, hi).reshape(shape) for p, (lo, hi) in (
            (self.alpha, ADLIF_ALPHA_RANGE), (self.beta, ADLIF_BETA_RANGE),
            (self.a, ADLIF_A_RANGE), (self.b, ADLIF_B_RANGE)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() < 3 or x.shape[2] != self.channels:
            raise InputError(f"adLIF layer of {self.channels} channels got input of shape {tuple(x.shape)}")
        alpha, beta, a, b = self.clamped(x.dim())
        return ADLIFSequence.apply(x, alpha, beta, a, b, self.theta, self.order)


# ---------------------------------------------------------------------------------------
# The declarations the generic code reads (eevact.train.units): one per unit.

register_unit(FloatUnit(
    name="plif", module=PLIF, step=plif_step,
    build=lambda channels, config: PLIF(config.alpha_init, config.theta),
    decay=lambda unit: unit.alpha))
register_unit(FloatUnit(
    name="adlif", module=ADLIF, step=adlif_step,
    build=lambda channels, config: ADLIF(channels, config.theta, config.adlif_order),
    decay=lambda unit: unit.clamped(3)[0]))
