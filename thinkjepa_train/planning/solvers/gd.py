"""Gradient descent through the model: Adam on `samples` sequences (tanh-squashed into the bounds)."""

from __future__ import annotations

import torch

from .base import Solver


class GradientDescent(Solver):
    name = "gd"

    def minimise(self, cost, low, high, generator, init=None):
        o = self.opts
        mean, std = self.start(low, high, init)
        mid, half = (low + high) / 2, (high - low) / 2
        start = torch.clamp(mean + std * self.noise((o.samples, *mean.shape), generator, mean.dtype), low, high)
        start[0] = torch.clamp(mean, low, high)
        z = torch.atanh(((start - mid) / half).clamp(-0.999, 0.999)).requires_grad_(True)  # [N, H, A]
        opt = torch.optim.Adam([z], lr=o.lr)
        for _ in range(o.iterations):
            opt.zero_grad()
            c = cost(mid + half * torch.tanh(z))
            c.sum().backward()  # each sequence's cost depends on it alone
            opt.step()
        with torch.no_grad():
            final = mid + half * torch.tanh(z)
            return final[int(torch.argmin(cost(final)))].clone()
