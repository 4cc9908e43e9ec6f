"""Model-predictive path integral: the mean moves to the cost-weighted average of the samples."""

from __future__ import annotations

import torch

from .base import Solver


class MPPI(Solver):
    name = "mppi"

    @torch.no_grad()
    def minimise(self, cost, low, high, generator, init=None):
        o = self.opts
        mean, std = self.start(low, high, init)
        best, best_cost = mean.clone(), float("inf")
        for _ in range(o.iterations):
            noise = self.noise((o.samples, *mean.shape), generator, mean.dtype)
            cand = torch.clamp(mean + std * noise, low, high)  # [N, H, A]
            cand[0] = torch.clamp(mean, low, high)
            c = cost(cand)  # [N]
            if float(c.min()) < best_cost:
                best_cost, best = float(c.min()), cand[int(torch.argmin(c))].clone()
            spread = (c.max() - c.min()).clamp(min=1e-12)
            w = torch.softmax(-(c - c.min()) / (o.temperature * spread), dim=0)  # [N], scale-free temperature
            mean = o.momentum * mean + (1 - o.momentum) * (w[:, None, None] * cand).sum(0)
            std = std * 0.7 + 1e-3  # narrow the search as the mean settles
        return best
