"""The float unit: step function and module (norse style, autograd through the steps)."""
import torch
from torch import nn

from eevact.train.neurons import spike


def sublif_step(x: torch.Tensor, v: torch.Tensor, alpha: torch.Tensor, theta: torch.Tensor):
    """One step: ``v̂ = α·v + (1 − α)·x``, ``s = H(v̂ − θ)`` (arctan surrogate), ``v = v̂ − θ·s``
    (the reset detached, as PLIF's). Returns ``(s, v)``."""
    v_hat = alpha * v + (1 - alpha) * x
    s = spike(v_hat - theta)
    return s, v_hat - (theta * s).detach()


class SubLIF(nn.Module):
    """One trainable decay ``α = sigmoid(raw_alpha)``; ``theta`` a buffer."""

    def __init__(self, alpha_init: float = 0.5, theta: float = 1.0):
        super().__init__()
        self.raw_alpha = nn.Parameter(torch.logit(torch.tensor(float(alpha_init))))
        self.register_buffer("theta", torch.tensor(float(theta)))

    @property
    def alpha(self) -> torch.Tensor:
        return torch.sigmoid(self.raw_alpha)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        v, out = torch.zeros_like(x[0]), []
        for x_t in x:
            s, v = sublif_step(x_t, v, self.alpha, self.theta)
            out.append(s)
        return torch.stack(out)
