"""The cross-entropy method (V-JEPA 2-AC's planner): sample around a Gaussian, refit it to the elites."""

from __future__ import annotations

import torch

from .base import Solver


class CEM(Solver):
    name = "cem"

    @torch.no_grad()
    def minimise(self, cost, low, high, generator, init=None):
        o = self.opts
        mean, std = self.start(low, high, init)  # [H, A] each
        best, best_cost = mean.clone(), float("inf")
        for _ in range(o.iterations):
            noise = self.noise((o.samples, *mean.shape), generator, mean.dtype)
            cand = torch.clamp(mean + std * noise, low, high)  # [N, H, A]
            cand[0] = torch.clamp(mean, low, high)  # the current mean is always a candidate
            c = cost(cand)  # [N]
            elite = cand[torch.topk(c, o.elites, largest=False).indices]  # [K, H, A]
            if float(c.min()) < best_cost:
                best_cost, best = float(c.min()), cand[int(torch.argmin(c))].clone()
            mean = o.momentum * mean + (1 - o.momentum) * elite.mean(0)
            std = o.momentum * std + (1 - o.momentum) * elite.std(0, unbiased=False)
        return best
