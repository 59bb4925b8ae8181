#!/usr/bin/env python
"""Can a planner U-Net copy its noisy input? (docs/training.md, "The CPU image recipe, measured")

At high noise the epsilon target is about the noisy input itself, so an epsilon-prediction
planner must first of all pass its D input values through to its output. This trains the
planner's ConditionalUnet1D for a fixed budget on exactly that job (x ~ N(0, I), t = 90, a
random condition) and prints the held-out copy MSE per (D, widths, input skip):

    scripts/planner_copy_probe.py                      # the table in docs/training.md
    scripts/planner_copy_probe.py --dims 25 --widths 32,64,128 --steps 200
"""

from __future__ import annotations

import argparse
import time

import torch

from ldp_models.planner import ConditionalUnet1D


def copy_mse(obs_dim: int, widths: list[int], input_skip: bool, steps: int, seed: int = 0) -> float:
    torch.manual_seed(seed)
    net = ConditionalUnet1D(obs_dim, obs_dim, widths, step_embed_dim=32, full_res_skip=True, input_skip=input_skip)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    t = torch.full((128,), 90)
    for _ in range(steps):
        x = torch.randn(128, 8, obs_dim)
        loss = ((net(x, t, 0.3 * torch.randn(128, obs_dim)) - x) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        g = torch.Generator().manual_seed(seed + 1)
        x = torch.randn(1024, 8, obs_dim, generator=g)
        return float(((net(x, torch.full((1024,), 90), torch.zeros(1024, obs_dim)) - x) ** 2).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dims", default="19,25", help="observation sizes (state twin 19, image 16 + 9 = 25)")
    ap.add_argument("--widths", default="32,64,128;64,128,256", help="U-Net widths, ';' between variants")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print(f"{'D':>3}  {'widths':<14} {'input skip':<10} {'copy MSE':>9}  seconds")
    for d in (int(x) for x in a.dims.split(",")):
        for w in ([int(x) for x in v.split(",")] for v in a.widths.split(";")):
            for skip in (False, True):
                t0 = time.perf_counter()
                mse = copy_mse(d, w, skip, a.steps)
                print(f"{d:>3}  {str(w):<14} {str(skip):<10} {mse:>9.4f}  {time.perf_counter() - t0:.0f}", flush=True)


if __name__ == "__main__":
    main()
