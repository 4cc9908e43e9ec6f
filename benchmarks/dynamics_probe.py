"""Do a store's latents carry the motion? The probe behind docs/planning.md's "what carries motion".

For every consecutive pair of latent steps of every window of a rollout store built from a LeRobot dataset
with a state column (our pusher's: pusher x, y, box x, y, yaw), a small per-patch MLP is fitted on the
train split to predict the latent change z[t+1] - z[t] from z[t], the patch's position and one of:
  state   the TRUE state change (and the state): what the latents would have to encode for a perfect model
  action  the actions that moved it (a model's only input about what happens)
and scored on the test split against persistence (no change: the error is |z[t+1] - z[t]|) and against the
same probe with its input shuffled across windows (so any gain over that is the input's, not the latents').
Prints, per input: the test error (latent FD) over persistence's, shuffled over own, and the probe's mean
squared error over persistence's (what it is fitted on: below 1 where the FD ratio is not, the change is
learnt in part but sparse and uncertain, and the L2 distance favours "nothing changes").

    python benchmarks/dynamics_probe.py STORE [STORE ...] [--epochs 200]

A ratio below 1 (and a shuffled ratio above 1) says the change of the latent is predictable from that input
with a model this small: the latents carry the motion in a learnable way.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from torch import nn


def transitions(store: str):
    """Per split: z[t] [N, P, D], dz [N, P, D], state/action inputs [N, k], window ids [N]."""
    from thinkjepa_cache.store import Store

    st = Store.open(store)
    every = slice(0, st.num_samples)
    past, future = st.read("vjepa/past", every), st.read("vjepa/future", every)  # [S, tp, P, D], [S, tf, P, D]
    z = np.concatenate([past, future], 1).astype(np.float32)  # [S, T, P, D]
    dims = st.header.dims
    f = dims.past_frames // dims.past_steps  # dense frames per latent step
    state = st.read("targets/state", every)[:, f - 1::f] if st.has("targets/state") else None  # [S, T, s]
    acts = st.read("targets/actions", every)  # [S, frames, A]
    acts = acts.reshape(len(acts), z.shape[1], -1)  # [S, T, f A]: the actions of each step
    split = np.asarray(st.strings("split"))
    out = {}
    for name in ("train", "test"):
        rows = np.flatnonzero(split == name)
        zt, dz = z[rows, :-1], np.diff(z[rows], axis=1)  # [n, T-1, P, D]
        inputs = {"action": acts[rows, :-1]}
        if state is not None:
            s = state[rows]
            inputs["state"] = np.concatenate([s[:, :-1], np.diff(s, axis=1)], -1)
        n, t1 = zt.shape[:2]
        win = np.repeat(np.arange(n), t1)
        out[name] = (zt.reshape(n * t1, *zt.shape[2:]), dz.reshape(n * t1, *dz.shape[2:]),
                     {k: v.reshape(n * t1, -1) for k, v in inputs.items()}, win)
    return out


class Probe(nn.Module):
    """Per patch: [z, patch one-hot, input] -> dz."""

    def __init__(self, dim: int, patches: int, k: int, hidden: int = 256):
        super().__init__()
        self.patches = patches
        self.net = nn.Sequential(nn.Linear(dim + patches + k, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                 nn.Linear(hidden, dim))

    def forward(self, z, x):  # [N, P, D], [N, k]
        n, p, _ = z.shape
        pos = torch.eye(p).expand(n, p, p)
        return self.net(torch.cat([z, pos, x[:, None].expand(n, p, x.shape[1])], -1))


def fit_probe(z, dz, x, epochs: int, seed: int = 0) -> Probe:
    torch.manual_seed(seed)
    mu, sd = x.mean(0), x.std(0) + 1e-6
    probe = Probe(z.shape[-1], z.shape[1], x.shape[1])
    probe.norm = (mu, sd)
    opt = torch.optim.Adam(probe.parameters(), 1e-3)
    zt, dzt, xt = torch.from_numpy(z), torch.from_numpy(dz), torch.from_numpy((x - mu) / sd).float()
    g = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        for rows in torch.randperm(len(zt), generator=g).split(256):
            loss = (probe(zt[rows], xt[rows]) - dzt[rows]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return probe


def error(probe: Probe, z, dz, x, squared: bool = False) -> float:
    """The probe's latent FD on (z, dz, x): the L2 distance along D averaged over patches, as eval's; `squared`:
    its mean squared error instead, what it was fitted on."""
    mu, sd = probe.norm
    with torch.no_grad():
        pred = probe(torch.from_numpy(z), torch.from_numpy((x - mu) / sd).float())
    diff = pred - torch.from_numpy(dz)
    return float(diff.pow(2).mean() if squared else diff.norm(dim=-1).mean())


def shuffled(x: np.ndarray, windows: int, seed: int = 1) -> np.ndarray:
    """The inputs of another window (whole windows permuted: the same marginal, the pairing gone)."""
    per = x.reshape(windows, -1, x.shape[-1])  # [windows, T-1, k]
    return per[np.random.default_rng(seed).permutation(windows)].reshape(x.shape)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", nargs="+")
    ap.add_argument("--epochs", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"{'store':<28} {'input':<7} {'n train':>8} {'persistence':>12} {'probe':>8} {'probe/pers':>10} "
          f"{'shuffled':>9} {'shuf/own':>9} {'mse':>6}")
    for store in args.stores:
        data = transitions(store)
        ztr, dztr, xtr, wtr = data["train"]
        zte, dzte, xte, wte = data["test"]
        persistence = float(np.linalg.norm(dzte, axis=-1).mean())
        for name in xtr:
            probe = fit_probe(ztr, dztr, xtr[name], args.epochs)
            own = error(probe, zte, dzte, xte[name])
            mse = error(probe, zte, dzte, xte[name], squared=True) / float(np.square(dzte).mean())
            shuf = error(fit_probe(ztr, dztr, shuffled(xtr[name], wtr.max() + 1), args.epochs), zte, dzte, shuffled(xte[name], wte.max() + 1))
            print(f"{store[-28:]:<28} {name:<7} {len(ztr):>8} {persistence:>12.4f} {own:>8.4f} {own / persistence:>10.3f} "
                  f"{shuf:>9.4f} {shuf / own:>9.3f} {mse:>6.3f}")


if __name__ == "__main__":
    main()
