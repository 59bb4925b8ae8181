"""Benchmark the LDP models on this machine: training steps/s and action-chunk latency.

    python bench/bench_models.py                 # everything (a few minutes on a small CPU)
    python bench/bench_models.py --only train --sizes tiny
    python bench/bench_models.py --threads 1 --json bench/out/models.json

Training: one Adam step = ``compute_loss`` + backward + step, on random batches of the
reference's batch sizes (planner 256 windows, IDM 2,048 pairs, VAE 128 images). The paper-size
VAE is timed at a smaller batch (``--vae-paper-batch``) because batch 128 takes minutes per step
on a CPU; the figure printed for it is per image and the batch-128 step time is extrapolated.

Latency: ``LDPPolicy.act`` on one observation vector (plan of 8 states + 4 actions from one
batched IDM call), DDPM-100 vs DDIM-10 for both the planner and the IDM; plus one VAE encode.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

from ldp_models import (
    VAE,
    IDMConfig,
    InverseDynamics,
    LatentPlanner,
    LDPPolicy,
    LDPPolicyConfig,
    PlannerConfig,
    VAEConfig,
    count_parameters,
)


def _timed(fn: Callable[[], object], repeats: int, warmup: int = 1) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def bench_train(size: str, args: argparse.Namespace) -> list[dict]:
    rows = []
    paper = size == "paper"
    repeats = args.paper_steps if paper else args.tiny_steps
    vae_batch = args.vae_paper_batch if paper else args.vae_tiny_batch
    pb, ib = (8, 16) if args.smoke else (256, 2048)
    cases = {
        "planner": (
            lambda: LatentPlanner(PlannerConfig.preset(size)),
            lambda: {"obs": torch.randn(pb, 25), "future": torch.randn(pb, 8, 25).clamp(-1, 1)},
            pb,
        ),
        "idm": (
            lambda: InverseDynamics(IDMConfig.preset(size)),
            lambda: {
                "s": torch.randn(ib, 25),
                "s_next": torch.randn(ib, 25),
                "action": torch.rand(ib, 7) * 2 - 1,
            },
            ib,
        ),
        "vae": (
            lambda: VAE(VAEConfig.preset(size)),
            lambda: {"image": torch.randint(0, 256, (vae_batch, 64, 64, 3), dtype=torch.uint8)},
            vae_batch,
        ),
    }
    for name, (make, make_batch, batch_size) in cases.items():
        torch.manual_seed(0)
        model = make()
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        batch = make_batch()

        def step(model=model, opt=opt, batch=batch) -> None:
            loss, _ = model.compute_loss(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        times = _timed(step, repeats)
        sec = statistics.median(times)
        row = {
            "kind": "train",
            "model": name,
            "size": size,
            "params": count_parameters(model),
            "batch": batch_size,
            "step_s": sec,
            "steps_per_s": 1 / sec,
            "samples_per_s": batch_size / sec,
        }
        if name == "vae" and batch_size != 128:
            row["step_s_at_batch_128_extrapolated"] = sec * 128 / batch_size
        rows.append(row)
        _print(row)
        del model, opt
    return rows


def bench_latency(size: str, args: argparse.Namespace) -> list[dict]:
    rows = []
    torch.manual_seed(0)
    planner = LatentPlanner(PlannerConfig.preset(size)).eval()
    idm = InverseDynamics(IDMConfig.preset(size)).eval()
    s0 = torch.rand(25) * 2 - 1
    for sampler, steps in (("ddim", 2),) if args.smoke else (("ddpm", 100), ("ddim", 10)):
        cfg = LDPPolicyConfig(
            planner_sampler=sampler, idm_sampler=sampler, planner_steps=steps, idm_steps=steps, seed=0
        )
        policy = LDPPolicy(planner, idm, config=cfg)
        times = _timed(lambda policy=policy: policy.act(s0), args.latency_repeats)
        row = {
            "kind": "latency",
            "model": f"ldp_chunk_{sampler}{steps}",
            "size": size,
            "chunk_s": statistics.median(times),
            "chunk_s_min": min(times),
            "actions_per_chunk": 4,
        }
        rows.append(row)
        _print(row)
    vae = VAE(VAEConfig.preset(size)).eval()
    img = torch.randint(0, 256, (1, 64, 64, 3), dtype=torch.uint8)
    times = _timed(lambda: vae.latent_vector(img), args.latency_repeats)
    row = {"kind": "latency", "model": "vae_encode_b1", "size": size, "chunk_s": statistics.median(times)}
    rows.append(row)
    _print(row)
    return rows


def _print(row: dict) -> None:
    if row["kind"] == "train":
        extra = ""
        if "step_s_at_batch_128_extrapolated" in row:
            extra = f"  (batch 128 ≈ {row['step_s_at_batch_128_extrapolated']:.1f} s/step, extrapolated)"
        print(
            f"train   {row['model']:8s} {row['size']:6s} {row['params'] / 1e6:7.2f} M  batch {row['batch']:5d}  "
            f"{row['steps_per_s']:8.3f} steps/s  {row['step_s']:8.3f} s/step  {row['samples_per_s']:9.1f} samples/s{extra}",
            flush=True,
        )
    else:
        print(f"latency {row['model']:18s} {row['size']:6s} {row['chunk_s'] * 1000:9.1f} ms", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["tiny", "paper"], choices=["tiny", "paper"])
    ap.add_argument("--only", choices=["train", "latency"], default=None)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--tiny-steps", type=int, default=5)
    ap.add_argument("--paper-steps", type=int, default=2)
    ap.add_argument("--vae-tiny-batch", type=int, default=128)
    ap.add_argument("--vae-paper-batch", type=int, default=8)
    ap.add_argument("--latency-repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None, help="also write the rows to this file")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes that finish in seconds, so CI can check the script still runs (the figures mean nothing)")
    args = ap.parse_args()
    if args.smoke:
        args.sizes, args.tiny_steps, args.vae_tiny_batch, args.latency_repeats = ["tiny"], 1, 2, 1
        args.threads = args.threads or 1  # threads fighting over a busy CPU make each step take seconds
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device cpu", flush=True)
    rows: list[dict] = []
    for size in args.sizes:
        if args.only in (None, "train"):
            rows += bench_train(size, args)
        if args.only in (None, "latency"):
            rows += bench_latency(size, args)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
