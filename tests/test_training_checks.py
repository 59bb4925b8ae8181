"""Checks with expected values, not smoke: DDP averages gradients exactly as one process on the
combined batch, EMA weights follow their formula, gradient clipping bounds what the optimiser
sees, and the Wilson interval matches published values."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn as nn

from ldp_models.evaluation import wilson
from ldp_models.training import TrainConfig, load_checkpoint, train


class Regressor(nn.Module):
    """A deterministic model (no sampled noise), so any two runs fed the same samples agree."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.net = nn.Sequential(nn.Linear(5, 16), nn.Tanh(), nn.Linear(16, 3))

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        return ((self.net(batch["x"]) - batch["y"]) ** 2).mean(), {}


def batch(k: int, rank: int, n: int = 8) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1000 * rank + k)
    x = torch.randn(n, 5, generator=g)
    return {"x": x, "y": torch.sin(x[:, :3]) * 3}


def stream(rank: int):  # type: ignore[no-untyped-def]
    k = 0
    while True:
        yield batch(k, rank)
        k += 1


def combined():  # type: ignore[no-untyped-def]
    k = 0
    while True:
        a, b = batch(k, 0), batch(k, 1)
        yield {key: torch.cat([a[key], b[key]]) for key in a}
        k += 1


def cfg(out: Path, steps: int, **kw: object) -> TrainConfig:
    base: dict = dict(out_dir=str(out), max_steps=steps, lr=1e-2, init_lr=1e-2, min_lr=1e-2, warmup_steps=0,
                      log_every=1, eval_every=0, checkpoint_every=0, keep_checkpoints=False, device="cpu")
    return TrainConfig(**{**base, **kw})


def record_grads(store: list[list[torch.Tensor]]):  # type: ignore[no-untyped-def]
    """Record every parameter's gradient as the optimiser is about to step."""

    def hook(opt: torch.optim.Optimizer, args: object, kwargs: object) -> None:
        store.append([p.grad.detach().clone() for group in opt.param_groups for p in group["params"]])

    from torch.optim.optimizer import register_optimizer_step_pre_hook

    return register_optimizer_step_pre_hook(hook)


def _ddp_worker(rank: int, init_file: str, out: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2)
    try:
        grads: list[list[torch.Tensor]] = []
        handle = record_grads(grads)
        model = Regressor()
        train(model, lambda start: stream(rank), cfg(Path(out) / "run", 3))
        handle.remove()
        torch.save({"grads": grads, "state": model.state_dict()}, Path(out) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_ddp_gradients_equal_one_process_on_the_combined_batch(tmp_path: Path) -> None:
    mp.spawn(_ddp_worker, args=(str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in (0, 1)]
    grads: list[list[torch.Tensor]] = []
    handle = record_grads(grads)
    try:
        single = Regressor()
        train(single, lambda start: combined(), cfg(tmp_path / "single", 3))
    finally:
        handle.remove()
    assert len(grads) == 3 and all(len(r["grads"]) == 3 for r in ranks)
    for step in range(3):
        for g0, g1, g in zip(ranks[0]["grads"][step], ranks[1]["grads"][step], grads[step], strict=True):
            torch.testing.assert_close(g0, g1, rtol=0, atol=0)  # every rank steps with the same gradient
            torch.testing.assert_close(g0, g, rtol=1e-5, atol=1e-7)  # ... the mean over the combined batch
    alone = batch(0, 0)  # and not rank 0's own gradient
    solo = Regressor()
    solo.compute_loss(alone)[0].backward()
    assert not torch.allclose(solo.net[0].weight.grad, ranks[0]["grads"][0][0], atol=1e-4)
    for k, v in single.state_dict().items():
        torch.testing.assert_close(ranks[0]["state"][k], v, rtol=1e-5, atol=1e-6)


def _weights(model: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.parameters()]


@pytest.mark.parametrize("ema", [{"ema_decay": 0.7}, {"ema_power": 0.75, "ema_max": 0.6}])
def test_ema_weights_follow_the_formula(tmp_path: Path, ema: dict) -> None:
    """EMA after step k: e = d(k)·e + (1 - d(k))·w_k, starting from the initial weights, with
    d fixed or 1 - (1 + k)^-power capped at ema_max."""
    model = Regressor()
    snaps = [_weights(model)]  # weights after 0, 1, 2, ... steps

    def batches(start: int):  # type: ignore[no-untyped-def]
        for k, b in enumerate(stream(0)):
            if k:
                snaps.append(_weights(model))  # the loop asks for batch k after step k
            yield b

    train(model, batches, cfg(tmp_path, 5, **ema))
    snaps.append(_weights(model))
    assert len(snaps) == 6
    expect = [w.clone() for w in snaps[0]]
    decays = []
    for k in range(1, 6):
        d = ema["ema_decay"] if "ema_decay" in ema else min(1 - (1 + k) ** -0.75, ema["ema_max"])
        decays.append(d)
        expect = [d * e + (1 - d) * w for e, w in zip(expect, snaps[k], strict=True)]
    assert "ema_max" not in ema or decays[-1] == 0.6  # the cap is reached
    got = load_checkpoint(tmp_path / "latest.pt")["ema"]
    names = [n for n, _ in model.named_parameters()]
    for name, e in zip(names, expect, strict=True):
        torch.testing.assert_close(got[name], e, rtol=1e-5, atol=1e-6)
        assert not torch.allclose(got[name], snaps[-1][names.index(name)], atol=1e-5)  # it lags


def test_gradient_clipping_bounds_the_step(tmp_path: Path) -> None:
    clip = 0.05
    grads: list[list[torch.Tensor]] = []
    handle = record_grads(grads)
    try:
        train(Regressor(), lambda start: stream(0), cfg(tmp_path, 4, grad_clip=clip))
    finally:
        handle.remove()
    with (tmp_path / "train_log.csv").open() as f:
        logged = [float(r["grad_norm"]) for r in csv.DictReader(f)]
    assert len(logged) == len(grads) == 4
    for before, g in zip(logged, grads, strict=True):
        after = float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(x) for x in g])))
        assert before > clip  # the raw norm is logged; clipping was active
        assert after == pytest.approx(min(before, clip), rel=1e-4)  # the optimiser saw the clipped gradient


@pytest.mark.parametrize(
    "k,n,lo,hi",
    [  # Newcombe (1998), Statistics in Medicine 17:857, method 3 (score, no continuity correction);
        # 0/10 and 5/10 are the textbook examples
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
        (0, 20, 0.0, 0.1611),
        (1, 29, 0.0061, 0.1718),
        (0, 10, 0.0, 0.2775),
        (5, 10, 0.2366, 0.7634),
    ],
)
def test_wilson_interval_matches_published_values(k: int, n: int, lo: float, hi: float) -> None:
    got = wilson(k, n)
    assert got == pytest.approx((lo, hi), abs=6e-5)


def test_wilson_edges() -> None:
    assert wilson(0, 0) == (0.0, 1.0)
    lo, hi = wilson(3, 10)
    assert lo < 0.3 < hi and wilson(7, 10) == pytest.approx((1 - hi, 1 - lo))  # symmetric
    assert wilson(30, 100)[1] - wilson(30, 100)[0] < hi - lo  # more trials, a narrower interval
