"""GPU readiness: paper-size LDP training steps/s, sampler throughput and action-chunk latency.

    python bench/bench_gpu.py                        # on the GPU (about 5-8 minutes on one H100-class card)
    python bench/bench_gpu.py --device cpu --smoke   # the CPU path, tiny sizes, well under a minute
    bash bench/gpu.sh                                # the same on a machine without this project's deps

Training (paper sizes, recipes/<task>/_base.yaml: VAE 41.7 M at batch 128, planner 65.6 M at batch
256, IDM 1.79 M at batch 2,048; 64x64 images, 25-dim observation = 16 latent + 9 proprio): one
Adam step = ``compute_loss`` + backward + step on device-resident random batches, in variants

* ``fp32``       plain float32 (TF32 off);
* ``tf32``       TF32 matmuls / convolutions;
* ``bf16``       TF32 + ``torch.autocast(bfloat16)``;
* ``bf16+cl``    the same with channels-last weights and images (the VAE only: it is 2-D convs);
* ``...+compile`` the best eager variant under ``torch.compile`` (its compile time is reported apart).

Samplers (``ldp_data.samplers`` over a store generated here: 64x64 frames, proprio, actions and a
16-dim latent stream): batches/s of the VAE ``FrameSampler`` (128 frames), planner
``WindowSampler`` (256 windows of 9) and IDM ``TransitionSampler`` (2,048 pairs, exact 50/50),
each in the main process and through a ``DataLoader`` with workers, moved to the device
(pinned, non-blocking) — and divided by the model's steps/s: above 1, the data path keeps up.

Latency: ``LDPPolicy.act`` on one observation (a plan of 8 states, 4 actions from one batched IDM
call) with DDPM-100 and DDIM-10 for planner and IDM, median of repeats, synchronised.

Prints a table and writes ``--json``. Every figure is measured in this run on this device.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

PAPER_BATCH = {"vae": 128, "planner": 256, "idm": 2048}
SMOKE_BATCH = {"vae": 4, "planner": 8, "idm": 32}
PROPRIO = {"obs/robot0_eef_pos": 3, "obs/robot0_eef_quat": 4, "obs/robot0_gripper_qpos": 2}
IMAGE = "obs/agentview_image"
LATENT = "latent/agentview"


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _set_tf32(on: bool) -> None:
    torch.backends.cuda.matmul.allow_tf32 = on
    torch.backends.cudnn.allow_tf32 = on
    torch.set_float32_matmul_precision("high" if on else "highest")


def _models(size: str, dev: torch.device) -> dict[str, Callable[[], torch.nn.Module]]:
    from ldp_models import VAE, IDMConfig, InverseDynamics, LatentPlanner, PlannerConfig, VAEConfig

    if size == "paper":
        return {
            "vae": lambda: VAE(VAEConfig.preset("paper")).to(dev),
            "planner": lambda: LatentPlanner(PlannerConfig.preset("paper")).to(dev),
            "idm": lambda: InverseDynamics(IDMConfig.preset("paper")).to(dev),
        }
    # --smoke: smaller than the tiny presets, so the CPU path takes seconds
    return {
        "vae": lambda: VAE(VAEConfig.preset("tiny", block_out_channels=[8] * 6, norm_num_groups=4)).to(dev),
        "planner": lambda: LatentPlanner(PlannerConfig.preset("tiny", down_dims=[16, 32, 64])).to(dev),
        "idm": lambda: InverseDynamics(IDMConfig.preset("tiny")).to(dev),
    }


def _batch(name: str, model: torch.nn.Module, b: int, dev: torch.device, channels_last: bool) -> dict[str, torch.Tensor]:
    g = torch.Generator(device="cpu").manual_seed(0)
    if name == "vae":
        size = model.config.image_size  # type: ignore[attr-defined]
        img = torch.randint(0, 256, (b, size, size, 3), dtype=torch.uint8, generator=g)
        # (B, H, W, 3) permuted is channels-last in memory already; contiguous() makes it NCHW
        x = img.permute(0, 3, 1, 2)
        x = x if channels_last else x.contiguous()
        return {"image": x.to(dev)}
    c = model.config  # type: ignore[attr-defined]
    if name == "planner":
        return {"obs": (torch.rand(b, c.obs_dim, generator=g) * 2 - 1).to(dev),
                "future": (torch.rand(b, c.horizon, c.obs_dim, generator=g) * 2 - 1).to(dev)}
    return {"s": (torch.rand(b, c.obs_dim, generator=g) * 2 - 1).to(dev),
            "s_next": (torch.rand(b, c.obs_dim, generator=g) * 2 - 1).to(dev),
            "action": (torch.rand(b, c.action_dim, generator=g) * 2 - 1).to(dev)}


def _variants(name: str, dev: torch.device, compile_ok: bool) -> list[dict[str, Any]]:
    out = [{"name": "fp32", "tf32": False, "bf16": False, "cl": False, "compile": False}]
    if dev.type == "cuda":
        out.append({"name": "tf32", "tf32": True, "bf16": False, "cl": False, "compile": False})
    out.append({"name": "bf16", "tf32": dev.type == "cuda", "bf16": True, "cl": False, "compile": False})
    if name == "vae":
        out.append({"name": "bf16+cl", "tf32": dev.type == "cuda", "bf16": True, "cl": True, "compile": False})
    if compile_ok:
        out.append({"name": "compile", "compile": True})  # filled in from the best eager variant
    return out


def bench_train(args: argparse.Namespace, dev: torch.device, t_start: float) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    size = "tiny" if args.smoke else "paper"
    batches = SMOKE_BATCH if args.smoke else PAPER_BATCH
    for name, make in _models(size, dev).items():
        if args.only and name not in args.only:
            continue
        best: dict[str, Any] | None = None
        base_sps = None
        for v in _variants(name, dev, args.compile):
            if v["compile"]:
                if best is None:
                    continue
                if time.perf_counter() - t_start > args.budget_s * 0.6:
                    rows.append({"kind": "train", "model": name, "variant": f"{best['variant']}+compile",
                                 "skipped": "time budget"})
                    print(f"train   {name:8s} {best['variant'] + '+compile':14s} skipped (time budget)", flush=True)
                    continue
                v = {**{k: best[k] for k in ("tf32", "bf16", "cl")}, "name": f"{best['variant']}+compile",
                     "compile": True}
            row = _train_one(name, make, batches[name], v, args, dev)
            if dev.type == "cuda":
                torch.cuda.empty_cache()
            if base_sps is None:
                base_sps = row["steps_per_s"]
            row["speedup_vs_fp32"] = row["steps_per_s"] / base_sps
            rows.append(row)
            _print_train(row)
            if not v["compile"] and (best is None or row["steps_per_s"] > best["steps_per_s"]):
                best = row
    return rows


def _train_one(name: str, make: Callable[[], torch.nn.Module], b: int, v: dict[str, Any], args: argparse.Namespace,
               dev: torch.device) -> dict[str, Any]:
    from ldp_models import count_parameters

    _set_tf32(v["tf32"])
    torch.manual_seed(0)
    model = make()
    if v["cl"]:
        model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    batch = _batch(name, model, b, dev, v["cl"])
    loss_fn = model.compute_loss
    if v["compile"]:
        loss_fn = torch.compile(model.compute_loss)
    amp = torch.autocast(dev.type, dtype=torch.bfloat16) if v["bf16"] else contextlib.nullcontext()

    def step() -> None:
        with amp:
            loss, _ = loss_fn(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    t = time.perf_counter()
    step()  # the first step builds kernels (and compiles)
    _sync(dev)
    first_s = time.perf_counter() - t
    for _ in range(args.warmup):
        step()
    _sync(dev)
    n, t = 0, time.perf_counter()
    while n < args.steps or (time.perf_counter() - t < args.min_s and n < 50 * args.steps):
        step()
        n += 1
        if n % 5 == 0:
            _sync(dev)
    _sync(dev)
    sec = (time.perf_counter() - t) / n
    row = {"kind": "train", "model": name, "variant": v["name"], "size": "tiny" if args.smoke else "paper",
           "params": count_parameters(model), "batch": b, "steps_timed": n, "step_s": sec, "steps_per_s": 1 / sec,
           "samples_per_s": b / sec, "first_step_s": first_s, "tf32": v["tf32"], "bf16": v["bf16"],
           "channels_last": v["cl"], "compile": v["compile"]}
    if dev.type == "cuda":
        row["peak_mem_GiB"] = torch.cuda.max_memory_allocated(dev) / 2**30
    _set_tf32(False)
    return row  # model, optimiser and batch are freed on return (the caller empties the CUDA cache)


def _print_train(r: dict[str, Any]) -> None:
    mem = f"  {r['peak_mem_GiB']:5.1f} GiB" if "peak_mem_GiB" in r else ""
    print(f"train   {r['model']:8s} {r['variant']:14s} {r['params'] / 1e6:6.2f} M  batch {r['batch']:5d}  "
          f"{r['steps_per_s']:8.2f} steps/s  {r['samples_per_s']:10.0f} samples/s  x{r['speedup_vs_fp32']:4.2f} vs fp32"
          f"  (first step {r['first_step_s']:.1f} s){mem}", flush=True)


# --- samplers ---------------------------------------------------------------------------------


def build_store(path: Path, episodes: int, length: int, seed: int = 0) -> Path:
    """A store of ``episodes`` synthetic episodes (half optimal): 64x64 frames, proprio, actions
    and a 16-dim latent stream — the shapes of a paper Lift store after VAE encoding."""
    from ldp_data.episode import Episode
    from ldp_data.store import Store

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:64, 0:64]
    with Store.create(path) as st:
        for e in range(episodes):
            t = np.arange(length)[:, None, None]
            img = np.stack(np.broadcast_arrays((xx + 2 * t + e) % 256, (yy + t) % 256, ((xx + yy) // 2 + 3 * e) % 256),
                           axis=-1)
            streams: dict[str, np.ndarray] = {IMAGE: img.astype(np.uint8)}
            for k, d in PROPRIO.items():
                streams[k] = np.cumsum(rng.normal(0, 0.01, (length, d)), axis=0).astype(np.float32)
            streams["action"] = rng.uniform(-1, 1, (length, 7)).astype(np.float32)
            st.append_episode(Episode(streams=streams, source_kind="synthetic", source_uri="bench_gpu",
                                      source_key=f"ep{e}", task="Lift", optimal=e % 2 == 0))
        blocks = [(r.start, rng.standard_normal((r.length, 16)).astype(np.float32)) for r in st.episodes()]
        st.write_derived_stream(LATENT, [16], "float32", {"vae_checkpoint": "bench_gpu"}, blocks)
    return path


def _rate(fn: Callable[[], Any], seconds: float, at_least: int = 3) -> float:
    fn()
    n, t = 0, time.perf_counter()
    while n < at_least or time.perf_counter() - t < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t)


def bench_samplers(args: argparse.Namespace, dev: torch.device, train_rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    from torch.utils.data import DataLoader

    from ldp_data.samplers import FrameSampler, ObsLayout, TransitionSampler, WindowSampler, compute_stats
    from ldp_data.store import Store
    from ldp_models.training.loop import to_device

    batches = SMOKE_BATCH if args.smoke else PAPER_BATCH
    d = Path(tempfile.mkdtemp(prefix="bench_gpu_"))
    rows: list[dict[str, Any]] = []
    try:
        t = time.perf_counter()
        n_eps, length = (4, 24) if args.smoke else (40, 150)
        path = build_store(d / "store.zarr", n_eps, length)
        print(f"sampler store: {n_eps} episodes x {length} steps of 64x64 (generated in {time.perf_counter() - t:.1f} s)",
              flush=True)
        st = Store.open(path)
        opt = [r.id for r in st.episodes("optimal=true")]
        sub = [r.id for r in st.episodes("optimal=false")]
        layout = ObsLayout(LATENT, list(PROPRIO))
        stats = compute_stats(st, layout, opt + sub, opt + sub)
        samplers = {
            "vae": FrameSampler(str(path), opt + sub, IMAGE, batches["vae"], seed=0),
            "planner": WindowSampler(str(path), opt + sub, layout, stats, 9, batches["planner"], seed=0),
            "idm": TransitionSampler(str(path), opt, sub, layout, stats, batches["idm"], optimal_fraction=0.5, seed=0),
        }
        best = {}
        for r in train_rows:
            if "steps_per_s" in r and r["steps_per_s"] > best.get(r["model"], 0):
                best[r["model"]] = r["steps_per_s"]
        secs = 0.2 if args.smoke else 3.0
        pin = dev.type == "cuda"
        for name, smp in samplers.items():
            if args.only and name not in args.only:
                continue
            rng = np.random.default_rng(0)

            def main_proc(smp=smp, rng=rng) -> None:
                b = smp.sample(rng)
                if pin:
                    b = {k: v.pin_memory() for k, v in b.items()}
                to_device(b, dev)
                _sync(dev)

            modes = [("main process", main_proc)]
            loaders = []
            for w in args.workers:
                if w == 0:
                    continue
                dl = DataLoader(smp, batch_size=None, num_workers=w, pin_memory=pin, persistent_workers=True,
                                prefetch_factor=4)
                it = iter(dl)
                loaders.append(dl)

                def via_loader(it=it) -> None:
                    to_device(next(it), dev)
                    _sync(dev)

                modes.append((f"DataLoader {w} workers", via_loader))
            for label, fn in modes:
                bps = _rate(fn, secs)
                row = {"kind": "sampler", "model": name, "mode": label, "batch": batches[name], "batches_per_s": bps,
                       "samples_per_s": bps * batches[name]}
                if name in best:
                    row["model_steps_per_s"] = best[name]
                    row["sampler_over_model"] = bps / best[name]
                rows.append(row)
                ratio = f"  {row['sampler_over_model']:7.1f}x the model's best steps/s" if "sampler_over_model" in row else ""
                print(f"sampler {name:8s} {label:22s} batch {batches[name]:5d}  {bps:8.1f} batches/s  "
                      f"{row['samples_per_s']:10.0f} samples/s{ratio}", flush=True)
            del loaders
    finally:
        shutil.rmtree(d, ignore_errors=True)
    return rows


# --- latency ----------------------------------------------------------------------------------


def bench_latency(args: argparse.Namespace, dev: torch.device) -> list[dict[str, Any]]:
    from ldp_models import IDMConfig, InverseDynamics, LatentPlanner, LDPPolicy, LDPPolicyConfig, PlannerConfig

    size = "tiny" if args.smoke else "paper"
    torch.manual_seed(0)
    planner = LatentPlanner(PlannerConfig.preset(size, **({} if size == "paper" else {"down_dims": [16, 32, 64]})))
    planner = planner.to(dev).eval()
    idm = InverseDynamics(IDMConfig.preset(size)).to(dev).eval()
    s0 = (torch.rand(planner.config.obs_dim) * 2 - 1).to(dev)
    rows = []
    cases = (("ddpm", planner.schedule.num_train_timesteps), ("ddim", 10))
    # bf16 autocast where it can pay (CUDA); on a CPU it only slows the chunk down
    for prec in ("fp32", "bf16") if dev.type == "cuda" else ("fp32",):
        _set_tf32(dev.type == "cuda" and prec == "bf16")
        amp = torch.autocast(dev.type, dtype=torch.bfloat16) if prec == "bf16" else contextlib.nullcontext()
        for sampler, steps in cases:
            cfg = LDPPolicyConfig(planner_sampler=sampler, idm_sampler=sampler, planner_steps=steps, idm_steps=steps,
                                  seed=0)
            policy = LDPPolicy(planner, idm, config=cfg)

            def act(policy=policy, amp=amp) -> None:
                with torch.no_grad(), amp:
                    policy.act(s0)
                _sync(dev)

            act()
            times = []
            for _ in range(args.latency_repeats):
                t = time.perf_counter()
                act()
                times.append(time.perf_counter() - t)
            row = {"kind": "latency", "model": "ldp_chunk", "sampler": f"{sampler.upper()}-{steps}", "precision": prec,
                   "size": size, "chunk_s": statistics.median(times), "chunk_s_min": min(times),
                   "actions_per_chunk": cfg.action_horizon, "repeats": len(times)}
            rows.append(row)
            print(f"latency LDP chunk {row['sampler']:9s} {prec:5s} {size}: median {row['chunk_s'] * 1e3:8.1f} ms "
                  f"(min {row['chunk_s_min'] * 1e3:.1f} ms, {len(times)} repeats, {cfg.action_horizon} actions)",
                  flush=True)
    _set_tf32(False)
    by = {(r["sampler"].split("-")[0], r["precision"]): r["chunk_s"] for r in rows}
    for prec in ("fp32", "bf16"):
        if ("DDPM", prec) in by and ("DDIM", prec) in by:
            print(f"latency DDPM / DDIM ({prec}): {by[('DDPM', prec)] / by[('DDIM', prec)]:.1f}x", flush=True)
    return rows


def environment(dev: torch.device) -> dict[str, Any]:
    env: dict[str, Any] = {"python": platform.python_version(), "torch": torch.__version__, "device": str(dev),
                           "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads()}
    if dev.type == "cuda":
        p = torch.cuda.get_device_properties(dev)
        env.update({"gpu": p.name, "capability": f"{p.major}.{p.minor}", "gpu_mem_GiB": p.total_memory / 2**30,
                    "cuda": torch.version.cuda, "cudnn": torch.backends.cudnn.version(),
                    "bf16_supported": torch.cuda.is_bf16_supported()})
    return env


def imported_distributions() -> list[str]:
    """Installed distributions (other than torch's own stack) that this run imported."""
    from importlib.metadata import packages_distributions

    dists = packages_distributions()
    out: set[str] = set()
    for mod in list(sys.modules):
        top = mod.split(".")[0]
        for dname in dists.get(top, []):
            out.add(dname)
    return sorted(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__.split("\n\n")[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="auto", help="cuda, cuda:N, cpu or auto (cuda when available)")
    ap.add_argument("--only", nargs="+", choices=["vae", "planner", "idm"], default=None, help="only these models")
    ap.add_argument("--parts", nargs="+", choices=["train", "sampler", "latency"], default=["train", "sampler", "latency"])
    ap.add_argument("--steps", type=int, default=20, help="timed training steps per variant (at least)")
    ap.add_argument("--min-s", type=float, default=3.0, help="time each variant for at least this long")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps after the first")
    ap.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                    help="also time torch.compile (default: on for CUDA, off for CPU)")
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 4], help="DataLoader workers to try (0: main process)")
    ap.add_argument("--latency-repeats", type=int, default=10)
    ap.add_argument("--budget-s", type=float, default=480.0, help="skip compile variants once 60%% of this is spent")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--json", type=Path, default=None, help="write every figure here")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes that finish in seconds, so CI can check the script still runs (the figures mean nothing)")
    args = ap.parse_args()
    t_start = time.perf_counter()
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench_gpu: --device cuda but torch sees no CUDA device (torch.cuda.is_available() is False)")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.compile is None:
        args.compile = dev.type == "cuda"
    if args.smoke:
        args.steps, args.min_s, args.warmup, args.latency_repeats = 2, 0.0, 1, 2
        args.workers = [0, 1]
    env = environment(dev)
    print("environment: " + ", ".join(f"{k} {v}" for k, v in env.items()), flush=True)
    res: dict[str, Any] = {"environment": env, "smoke": args.smoke, "train": [], "sampler": [], "latency": [],
                           "complete": False}

    def save() -> None:  # after every part, so a run stopped by a time limit keeps what it measured
        if args.json:
            res["seconds"] = time.perf_counter() - t_start
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(res, indent=2))

    if "train" in args.parts:
        res["train"] = bench_train(args, dev, t_start)
        save()
    if "sampler" in args.parts:
        res["sampler"] = bench_samplers(args, dev, res["train"])
        save()
    if "latency" in args.parts:
        res["latency"] = bench_latency(args, dev)
    res["imported_distributions"] = imported_distributions()
    res["complete"] = True
    save()
    print(f"done in {time.perf_counter() - t_start:.0f} s", flush=True)
    if args.json:
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
