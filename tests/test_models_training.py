"""The generic training loop: lr schedule, logging, checkpoint/resume equivalence, EMA, DDP."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from ldp_data.errors import ConfigError
from ldp_models import IDMConfig, InverseDynamics
from ldp_models.training import TrainConfig, load_checkpoint, lr_at, train


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _batches(start: int, rank: int = 0):
    """Deterministic batch stream: batch k depends only on (k, rank), so it can resume."""
    k = start
    while True:
        g = torch.Generator().manual_seed(10_000 * rank + k)
        s = torch.rand(32, 25, generator=g) * 2 - 1
        a = torch.rand(32, 7, generator=g) * 2 - 1
        s_next = s.clone()
        s_next[:, :7] = s[:, :7] + 0.3 * a
        yield {"s": s, "s_next": s_next, "action": a}
        k += 1


def _model() -> InverseDynamics:
    torch.manual_seed(0)
    return InverseDynamics(IDMConfig.preset("tiny"))


def _cfg(out: Path, max_steps: int, **kw) -> TrainConfig:
    base = dict(
        out_dir=str(out),
        max_steps=max_steps,
        lr=1e-3,
        init_lr=1e-5,
        min_lr=1e-5,
        warmup_steps=5,
        decay_steps=20,
        log_every=2,
        eval_every=5,
        eval_steps=2,
        checkpoint_every=5,
        device="cpu",
        seed=3,
    )
    return TrainConfig(**{**base, **kw})


def test_lr_schedule_matches_the_reference():
    c = TrainConfig(out_dir="unused", max_steps=500_000)
    assert lr_at(0, c) == pytest.approx(1e-6)
    assert lr_at(1000, c) == pytest.approx(1e-4)
    assert lr_at(100_000, c) == pytest.approx(9.07e-5, rel=2e-3)
    assert lr_at(250_000, c) == pytest.approx(5.07e-5, rel=2e-3)
    assert lr_at(500_000, c) == pytest.approx(1e-6)


def _eval_batches():
    return _batches(123_456)


def test_resume_equals_straight_run(tmp_path):
    straight = train(_model(), _batches, _cfg(tmp_path / "a", 20), eval_batches=_eval_batches)
    first = train(_model(), _batches, _cfg(tmp_path / "b", 10), eval_batches=_eval_batches)
    assert first.step == 10 and len(first.losses) == 10
    resumed_model = InverseDynamics(IDMConfig.preset("tiny"))  # weights come from the checkpoint
    resumed = train(resumed_model, _batches, _cfg(tmp_path / "b", 20), eval_batches=_eval_batches)
    assert (resumed.start_step, resumed.step) == (10, 20)
    assert straight.losses[:10] == pytest.approx(first.losses, rel=1e-6)
    assert straight.losses[10:] == pytest.approx(resumed.losses, rel=1e-5)

    a = load_checkpoint(tmp_path / "a" / "latest.pt")
    b = load_checkpoint(tmp_path / "b" / "latest.pt")
    assert a["step"] == b["step"] == 20
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"] == 20
    for k in a["model"]:
        assert torch.allclose(a["model"][k], b["model"][k], atol=1e-6), k
    for pid, st in a["optimizer"]["state"].items():
        assert int(st["step"]) == int(b["optimizer"]["state"][pid]["step"]) == 20
        assert torch.allclose(st["exp_avg"], b["optimizer"]["state"][pid]["exp_avg"], atol=1e-7)
        assert torch.allclose(st["exp_avg_sq"], b["optimizer"]["state"][pid]["exp_avg_sq"], atol=1e-9)
    assert a["optimizer"]["param_groups"][0]["lr"] == pytest.approx(b["optimizer"]["param_groups"][0]["lr"])
    assert b["model_config"]["n_blocks"] == 2 and b["config"]["max_steps"] == 20
    assert (tmp_path / "b" / "step_0000010.pt").exists()

    with (tmp_path / "b" / "train_log.csv").open() as f:
        steps = [int(r["step"]) for r in csv.DictReader(f)]
    assert steps == list(range(2, 21, 2))  # no duplicate rows across the resume
    with (tmp_path / "b" / "eval_log.csv").open() as f:
        eval_rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in eval_rows] == [0, 5, 10, 15, 20]
    assert float(eval_rows[-1]["eval_loss"]) < float(eval_rows[0]["eval_loss"])  # it learns


def test_ema_and_clip_are_recorded(tmp_path):
    res = train(
        _model(), _batches, _cfg(tmp_path, 6, ema_power=0.75, grad_clip=1.0, eval_every=3), eval_batches=_eval_batches
    )
    ck = load_checkpoint(tmp_path / "latest.pt")
    assert ck["ema"] is not None
    diff = sum((ck["ema"][k] - ck["model"][k]).abs().sum().item() for k in ck["model"])
    assert diff > 0  # the average lags the raw weights
    assert "eval_loss_ema" in res.last_eval
    with (tmp_path / "train_log.csv").open() as f:
        assert "grad_norm" in next(csv.DictReader(f))


def test_joint_ldp_training_keeps_normalizer_in_checkpoint(tmp_path):
    from ldp_models import LatentPlanner, LDPPolicy, Normalizer, PlannerConfig

    torch.manual_seed(0)
    norm = Normalizer().set("action", "clip", -1.0, 1.0)
    policy = LDPPolicy(LatentPlanner(PlannerConfig.preset("tiny")), _model(), normalizer=norm)

    def joint(start):
        for k, idm_batch in enumerate(_batches(start), start):
            g = torch.Generator().manual_seed(k)
            obs = torch.rand(8, 25, generator=g) * 2 - 1
            planner = {"obs": obs, "future": obs.unsqueeze(1).repeat(1, 8, 1).numpy()}  # numpy is fine
            yield {"planner": planner, "idm": idm_batch}

    res = train(policy, joint, _cfg(tmp_path, 3, eval_every=0))
    assert res.step == 3 and all(x > 0 for x in res.losses)
    fresh = LDPPolicy(LatentPlanner(PlannerConfig.preset("tiny")), _model())
    fresh.load_state_dict(load_checkpoint(tmp_path / "latest.pt")["model"])
    assert fresh.normalizer.normalize("action", torch.tensor([3.0])).item() == 1.0
    with (tmp_path / "train_log.csv").open() as f:
        row = next(csv.DictReader(f))
    assert {"planner_loss", "idm_loss"} <= set(row)


def test_loop_errors(tmp_path):
    with pytest.raises(ConfigError, match="ran out at step 2"):
        train(_model(), [next(_batches(0))] * 2, _cfg(tmp_path, 5))
    with pytest.raises(ConfigError, match="compute_loss"):
        train(torch.nn.Linear(2, 2), [], _cfg(tmp_path, 5))


def _ddp_worker_params(rank: int, world: int, init_file: str, out: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        model = _model()
        cfg = _cfg(Path(out) / "run", 4, eval_every=0, checkpoint_every=0)
        res = train(model, lambda start: _batches(start, rank=rank), cfg)
        torch.save({"state": model.state_dict(), "losses": res.losses}, Path(out) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_ddp_two_processes_gloo(tmp_path):
    mp.spawn(_ddp_worker_params, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=False)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=False)
    assert r0["losses"] != pytest.approx(r1["losses"])  # the ranks saw different batches
    for k in r0["state"]:
        assert torch.allclose(r0["state"][k], r1["state"][k], atol=1e-6), k  # ...yet stay in sync
    single = _model()
    train(single, lambda start: _batches(start, rank=0), _cfg(tmp_path / "single", 4, eval_every=0))
    moved = sum((single.state_dict()[k] - r0["state"][k]).abs().sum().item() for k in r0["state"])
    assert moved > 0  # averaging the two ranks' gradients gives other weights than rank 0 alone
    assert load_checkpoint(tmp_path / "run" / "latest.pt")["step"] == 4


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_train_and_act_on_gpu(tmp_path):
    from ldp_models import LatentPlanner, LDPPolicy, LDPPolicyConfig, PlannerConfig

    res = train(_model(), _batches, _cfg(tmp_path, 4, device="auto", eval_every=0))
    assert res.step == 4
    assert load_checkpoint(tmp_path / "latest.pt")["model"]["net.out.weight"].device.type == "cpu"
    policy = LDPPolicy(
        LatentPlanner(PlannerConfig.preset("tiny")),
        InverseDynamics(IDMConfig.preset("tiny")),
        config=LDPPolicyConfig(seed=0, planner_sampler="ddim", idm_sampler="ddim"),
    ).cuda()
    assert policy.act(torch.zeros(25)).device.type == "cuda"
