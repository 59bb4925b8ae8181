"""Is the data path ever the bottleneck? Sampler throughput vs what each model consumes.

    .venv/bin/python bench/bench_train.py            # tiny and paper sizes, batch sizes of the paper
    .venv/bin/python bench/bench_train.py --quick    # fewer repetitions

Builds a store of synthetic 64x64 demos (plus failures) with a latent stream, then measures, in
this run: samples/s of the VAE frame sampler, planner window sampler and IDM transition
sampler (exact 50/50 quota) at the paper's batch sizes, and the training steps/s of the tiny
and paper-size VAE, planner and IDM at those batch sizes — so the ratio "sampler batches/s ÷
model steps/s" says how many times faster the data path is than the model it feeds.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def build_store(d: Path, demos: int, length: int) -> Path:
    from ldp_data.curation import split_paper
    from ldp_data.sources.base import ingest_sources
    from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource
    from ldp_data.store import Store
    from ldp_data.testing.synthetic import write_robomimic

    a = write_robomimic(d / "a.hdf5", n_demos=demos, length=length, image_size=64, cameras=("agentview",))
    b = write_robomimic(d / "b.hdf5", n_demos=demos, length=length, image_size=64, cameras=("agentview",), seed=4,
                        success=[False] * demos)
    path = d / "store.zarr"
    with Store.create(path) as st:
        ingest_sources(st, [lambda: RobomimicSource(a, RobomimicOptions())], command="b", args={})
        ingest_sources(st, [lambda: RobomimicSource(b, RobomimicOptions(optimality="from-success"))], command="b",
                       args={})
        split_paper(st, "paper", expert=demos // 2, action_free=demos // 2, suboptimal=demos)
        rng = np.random.default_rng(0)
        blocks = [(r.start, rng.standard_normal((r.length, 16)).astype(np.float32)) for r in st.episodes()]
        st.write_derived_stream("latent/agentview", [16], "float32", {"vae_checkpoint": "bench"}, blocks)
    return path


def rate(fn, seconds: float) -> float:
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes that finish in seconds, so CI can check the script still runs (the figures mean nothing)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    secs = 0.02 if args.smoke else 1.0 if args.quick else 3.0
    from ldp_data.samplers import FrameSampler, ObsLayout, TransitionSampler, WindowSampler, compute_stats
    from ldp_data.store import Store
    from ldp_models.idm import IDMConfig, InverseDynamics
    from ldp_models.planner import LatentPlanner, PlannerConfig
    from ldp_models.vae import VAE, VAEConfig

    d = Path(tempfile.mkdtemp())
    try:
        path = build_store(d, demos=4 if args.smoke else 20, length=20 if args.smoke else 150)
        st = Store.open(path)
        opt = [r.id for r in st.episodes("optimal=true")]
        sub = [r.id for r in st.episodes("optimal=false")]
        layout = ObsLayout("latent/agentview", ["obs/robot0_eef_pos", "obs/robot0_eef_quat", "obs/robot0_gripper_qpos"])
        stats = compute_stats(st, layout, opt, opt + sub)
        rng = np.random.default_rng(0)
        bs = {"vae": 4, "planner": 8, "idm": 16} if args.smoke else {"vae": 128, "planner": 256, "idm": 2048}
        frames = FrameSampler(str(path), opt + sub, "obs/agentview_image", batch_size=bs["vae"])
        windows = WindowSampler(str(path), opt, layout, stats, horizon=9, batch_size=bs["planner"])
        trans = TransitionSampler(str(path), opt, sub, layout, stats, batch_size=bs["idm"], optimal_fraction=0.5)
        print(f"# data path vs model, {torch.get_num_threads()} torch thread(s); store of {st.n_steps} steps")
        samplers = {
            "vae": (f"VAE frames, batch {bs['vae']}", rate(lambda: frames.sample(rng), secs)),
            "planner": (f"planner windows, batch {bs['planner']}", rate(lambda: windows.sample(rng), secs)),
            "idm": (f"IDM transitions 50/50, batch {bs['idm']}", rate(lambda: trans.sample(rng), secs)),
        }
        for k, (label, r) in samplers.items():
            print(f"sampler {label:<36} {r:8.1f} batches/s  {r * bs[k]:10.0f} samples/s")

        def step_rate(model: torch.nn.Module, batch: dict, reps: float) -> float:
            o = torch.optim.Adam(model.parameters(), lr=1e-4)

            def one() -> None:
                loss, _ = model.compute_loss(batch)
                o.zero_grad()
                loss.backward()
                o.step()
            return rate(one, reps)

        for size in ("tiny",) if args.smoke else ("tiny", "paper"):
            vae_bs = bs["vae"] if size == "tiny" else 8  # a paper-size VAE step at 128 takes minutes on a CPU
            fb = FrameSampler(str(path), opt, "obs/agentview_image", batch_size=vae_bs).sample(rng)
            vae_rate = step_rate(VAE(VAEConfig.preset(size)), fb, secs)
            pl_rate = step_rate(LatentPlanner(PlannerConfig.preset(size)), windows.sample(rng), secs)
            idm_rate = step_rate(InverseDynamics(IDMConfig.preset(size)), trans.sample(rng), secs)
            for name, r, s_rate, note in (
                ("VAE", vae_rate, samplers["vae"][1] * bs["vae"] / vae_bs, f"batch {vae_bs}"),
                ("planner", pl_rate, samplers["planner"][1], f"batch {bs['planner']}"),
                ("IDM", idm_rate, samplers["idm"][1], f"batch {bs['idm']}"),
            ):
                print(f"model {size:<5} {name:<8} {note:<10} {r:8.2f} steps/s   sampler is {s_rate / r:8.1f}x faster")
    finally:
        shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    main()
