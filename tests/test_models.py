"""LDP models: sizes, shapes, schedule arithmetic, learning on tiny problems, Algorithm 1."""

from __future__ import annotations

import io
import math

import pytest
import torch
from pydantic import ValidationError

from ldp_data.errors import ConfigError
from ldp_models import (
    VAE,
    DiffusionPolicy,
    DPConfig,
    IDMConfig,
    InverseDynamics,
    LatentPlanner,
    LDPPolicy,
    LDPPolicyConfig,
    NoiseSchedule,
    Normalizer,
    PlannerConfig,
    VAEConfig,
    count_parameters,
    window_to_pairs,
)
from ldp_models.diffusion import DiffusionConfig


@pytest.fixture(autouse=True)
def _one_thread():
    """Small models on a shared CPU run much faster on one thread than on contended ones."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# --- parameter counts (paper sizes built on the meta device: no memory, no compute) ----------


def _count_meta(factory) -> int:
    with torch.device("meta"):
        return count_parameters(factory())


@pytest.mark.parametrize(
    ("factory", "paper_figure", "exact"),
    [
        (lambda: LatentPlanner(PlannerConfig.preset("paper")), 65.6e6, 65_609_497),
        (lambda: LatentPlanner(PlannerConfig.preset("aloha")), 252.75e6, 252_751_646),
        (lambda: InverseDynamics(IDMConfig.preset("paper")), 1.79e6, 1_792_007),
        (lambda: InverseDynamics(IDMConfig.preset("can")), 2.84e6, 2_844_167),
        (lambda: VAE(VAEConfig.preset("paper")), 41.7e6, 41_672_679),
    ],
    ids=["planner", "planner-aloha", "idm", "idm-can", "vae"],
)
def test_paper_parameter_counts(factory, paper_figure, exact):
    n = _count_meta(factory)
    assert abs(n - paper_figure) / paper_figure < 0.01
    assert n == exact  # the reference's count from the layer definitions


def test_vae_encoder_decoder_split_and_tiny_size():
    with torch.device("meta"):
        vae = VAE(VAEConfig.preset("paper"))
        tiny = VAE(VAEConfig.preset("tiny"))
    assert count_parameters(vae.encoder) + count_parameters(vae.quant_conv) == 17_297_544 + 72
    assert count_parameters(vae.decoder) == 24_375_043
    assert count_parameters(tiny) == 1_843_143  # reference: 1.84 M


# --- schedule ----------------------------------------------------------------------------------


def test_schedule_values():
    s = NoiseSchedule()
    abar = s.alphas_cumprod
    assert s.betas.shape == (100,)
    assert bool((abar[1:] < abar[:-1]).all())
    assert float(s.betas.max()) <= 0.999 + 1e-7
    assert float(s.betas[-1]) == pytest.approx(0.999)
    assert float(s.betas[0]) == pytest.approx(6.31e-4, rel=1e-3)
    assert float(s.betas[50]) == pytest.approx(0.0315, rel=2e-3)
    assert float(abar[0]) == pytest.approx(1 - 6.3128e-4, rel=1e-5)
    assert float(abar[-1]) == pytest.approx(2.43e-7, rel=0.01)
    assert s.ddim_timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]


def test_add_noise_inverts_and_x0_is_clipped():
    s = NoiseSchedule()
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand(5, 3, generator=g) * 1.8 - 0.9
    eps = torch.randn(5, 3, generator=g)
    for t in (0, 40, 99):
        xt = s.add_noise(x0, eps, torch.full((5,), t))
        assert torch.allclose(s.predict_x0(eps, t, xt), x0, atol=2e-3 if t == 99 else 1e-5)
    assert float(s.predict_x0(torch.zeros(2), 10, torch.full((2,), 50.0)).max()) == 1.0


def test_ddim_with_every_step_and_eta_one_is_ddpm():
    s = NoiseSchedule()
    g = torch.Generator().manual_seed(1)
    for t in range(100):
        xt = 3 * torch.randn(8, 4, generator=g)  # large enough that x0 is clipped
        eps = torch.randn(8, 4, generator=g)
        noise = torch.randn(8, 4, generator=g)
        for z in (torch.zeros_like(noise), noise):  # posterior mean, then a full step
            ddpm = s.ddpm_step(eps, t, xt, noise=z)
            ddim = s.ddim_step(eps, t, t - 1, xt, eta=1.0, noise=z)
            assert torch.allclose(ddpm, ddim, atol=1e-4, rtol=1e-4), t

    def eps_fn(x, t):  # a fixed, deterministic "denoiser"
        return torch.tanh(x) * (t.float().unsqueeze(-1) / 100)

    a = s.sample(eps_fn, (6, 3), sampler="ddpm", generator=torch.Generator().manual_seed(7))
    b = s.sample(
        eps_fn, (6, 3), sampler="ddim", num_inference_steps=100, eta=1.0, generator=torch.Generator().manual_seed(7)
    )
    assert torch.allclose(a, b, atol=1e-4)
    assert float(a.abs().max()) <= 1.0 + 1e-5


def test_ddim_eta_zero_is_deterministic_given_x_T():
    s = NoiseSchedule(DiffusionConfig(sampler="ddim", num_inference_steps=10))
    xT = torch.randn(4, 2, generator=torch.Generator().manual_seed(3))
    steps = s.ddim_timesteps(10)

    def run() -> torch.Tensor:
        x = xT.clone()
        for i, t in enumerate(steps):
            x = s.ddim_step(0.5 * x, t, steps[i + 1] if i + 1 < len(steps) else -1, x)
        return x

    assert torch.equal(run(), run())


# --- VAE -----------------------------------------------------------------------------------------


def test_vae_tiny_shapes_and_loss():
    torch.manual_seed(0)
    vae = VAE(VAEConfig.preset("tiny", beta=1e-5))
    img = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)  # HWC uint8 as stored
    mean, logvar = vae.encode(img)
    assert mean.shape == logvar.shape == (2, 4, 2, 2)
    assert vae.decode(mean).shape == (2, 3, 64, 64)
    z = vae.latent_vector(img)
    assert z.shape == (2, 16)
    assert torch.allclose(z[:, :4], mean[:, :, 0, 0])  # hwc order: first 4 = channels at (0, 0)
    assert torch.allclose(vae.decode_vector(z), vae.decode(mean), atol=1e-5)
    loss, metrics = vae.compute_loss({"image": img})
    assert math.isfinite(loss.item())
    assert loss.item() == pytest.approx(metrics["mse"] + 1e-5 * metrics["kl"], rel=1e-5)
    with pytest.raises(ConfigError, match="image"):
        vae.compute_loss({"image": torch.zeros(2, 3, 32, 32)})


def test_vae_paper_size_encodes_64x64_to_2x2x4():
    torch.manual_seed(0)
    vae = VAE(VAEConfig.preset("paper")).eval()
    with torch.no_grad():
        mean, logvar = vae.encode(torch.zeros(1, 3, 64, 64))
    assert mean.shape == (1, 4, 2, 2)
    assert VAEConfig.preset("paper").latent_dim == 16


def test_configs_reject_bad_values():
    with pytest.raises(ValidationError, match="divisible"):
        PlannerConfig(horizon=6)
    with pytest.raises(ValidationError):
        PlannerConfig(unknown=1)
    with pytest.raises(ConfigError, match="preset"):
        IDMConfig.preset("huge")


# --- learning on tiny synthetic problems ----------------------------------------------------------


def _fixed_eval(model, batch) -> float:
    state = torch.get_rng_state()
    torch.manual_seed(1234)  # same t and noise before and after training
    with torch.no_grad():
        loss = model.compute_loss(batch)[0].item()
    torch.set_rng_state(state)
    return loss


def _train_steps(model, make_batch, n: int, lr: float = 2e-3) -> tuple[float, float]:
    eval_batch = make_batch(torch.Generator().manual_seed(999))
    before = _fixed_eval(model, eval_batch)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    g = torch.Generator().manual_seed(0)
    for _ in range(n):
        loss, _ = model.compute_loss(make_batch(g))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return before, _fixed_eval(model, eval_batch)


def _idm_batch(g: torch.Generator, n: int = 256, d: int = 25, a: int = 7) -> dict[str, torch.Tensor]:
    s = torch.rand(n, d, generator=g) * 2 - 1
    action = torch.rand(n, a, generator=g) * 2 - 1
    s_next = s.clone()
    s_next[:, :a] = (s[:, :a] + 0.5 * action).clamp(-1, 1)  # the action moves the first dims
    return {"s": s, "s_next": s_next, "action": action}


def test_idm_loss_decreases():
    torch.manual_seed(0)
    idm = InverseDynamics(IDMConfig.preset("tiny"))
    before, after = _train_steps(idm, _idm_batch, 50)
    assert after < 0.6 * before, (before, after)


def _planner_batch(g: torch.Generator, n: int = 64, d: int = 4, h: int = 8) -> dict[str, torch.Tensor]:
    obs = torch.rand(n, d, generator=g) * 1.2 - 0.6
    vel = torch.linspace(-0.04, 0.04, d)
    future = obs.unsqueeze(1) + vel * torch.arange(1, h + 1).unsqueeze(-1)  # straight-line plans
    return {"obs": obs, "future": future, "pad_mask": torch.zeros(n, h, dtype=torch.bool)}


def test_planner_loss_decreases():
    torch.manual_seed(0)
    planner = LatentPlanner(PlannerConfig.preset("tiny", obs_dim=4))
    before, after = _train_steps(planner, _planner_batch, 50, lr=3e-3)
    assert after < 0.6 * before, (before, after)


def test_padding_mask_changes_only_masked_loss():
    torch.manual_seed(0)
    cfg = IDMConfig.preset("tiny", mask_padding=True)
    idm = InverseDynamics(cfg)
    batch = _idm_batch(torch.Generator().manual_seed(0), n=8)
    batch["pad_mask"] = torch.tensor([False] * 4 + [True] * 4)
    torch.manual_seed(5)
    masked = idm.compute_loss(batch)[0]
    batch2 = {k: v[:4] for k, v in batch.items()}
    torch.manual_seed(5)
    # same draws for the first 4 rows: the masked loss equals the loss over the valid rows
    noise = torch.randn(8, 7)[:4]
    t = idm.schedule.sample_timesteps(8)[:4]
    pred = idm.eps(idm.schedule.add_noise(batch2["action"], noise, t), t, batch2["s"], batch2["s_next"])
    assert masked.item() == pytest.approx(((pred - noise) ** 2).mean().item(), rel=1e-5)


def test_window_to_pairs():
    obs = torch.arange(2 * 9 * 3, dtype=torch.float32).reshape(2, 9, 3)
    act = torch.randn(2, 9, 7)
    pad = torch.zeros(2, 9, dtype=torch.bool)
    pad[1, 7:] = True
    p = window_to_pairs(obs, act, pad)
    assert p["s"].shape == (16, 3) and p["action"].shape == (16, 7)
    assert torch.equal(p["s_next"][0], obs[0, 1]) and torch.equal(p["s"][8], obs[1, 0])
    assert p["pad_mask"].tolist() == [False] * 8 + [False] * 6 + [True] * 2


# --- normaliser ------------------------------------------------------------------------------------


def test_normalizer_modes_and_state_dict_roundtrip():
    n = Normalizer()
    data = torch.tensor([[0.0, -2.0, 5.0], [1.0, 2.0, 5.0]])
    n.fit("proprio", data)
    n.fit("proprio_wide", data, widen=True)
    n.set("latent", "minmax", -10.0, 10.0)
    n.set("action", "clip", -1.0, 1.0)
    n.fit("ms", data, mode="meanstd")
    x = n.normalize("proprio", data)
    assert torch.allclose(x, torch.tensor([[-1.0, -1.0, 0.0], [1.0, 1.0, 0.0]]))
    assert torch.allclose(n.unnormalize("proprio", x), data)
    assert n.stats["proprio_wide"]["a"].tolist() == pytest.approx([0.0, -2.2, 4.5])
    assert n.stats["proprio_wide"]["b"].tolist() == pytest.approx([1.1, 2.2, 5.5])
    assert n.normalize("latent", torch.tensor([5.0])).item() == 0.5
    assert n.unnormalize("latent", torch.tensor([3.0])).item() == 10.0  # clipped on the way back
    assert n.normalize("action", torch.tensor([2.0])).item() == 1.0
    assert torch.allclose(n.unnormalize("ms", n.normalize("ms", data)), data, atol=1e-6)

    holder = torch.nn.Module()
    holder.norm = n
    buf = io.BytesIO()
    torch.save(holder.state_dict(), buf)
    fresh = torch.nn.Module()
    fresh.norm = Normalizer()
    fresh.load_state_dict(torch.load(io.BytesIO(buf.getvalue()), weights_only=False))
    assert torch.allclose(fresh.norm.normalize("proprio", data), x)
    assert Normalizer.from_json(n.to_json()).normalize("latent", torch.tensor([5.0])).item() == 0.5
    with pytest.raises(ConfigError, match="no statistics"):
        n.normalize("missing", data)


# --- LDP policy (Algorithm 1) -------------------------------------------------------------------------


def _tiny_policy(**cfg) -> LDPPolicy:
    torch.manual_seed(0)
    planner = LatentPlanner(PlannerConfig.preset("tiny"))
    idm = InverseDynamics(IDMConfig.preset("tiny"))
    norm = Normalizer().set("action", "minmax", [-2.0] * 7, [2.0] * 7)
    return LDPPolicy(planner, idm, normalizer=norm, config=LDPPolicyConfig(seed=0, **cfg))


@pytest.mark.parametrize(("sampler", "steps"), [("ddpm", 100), ("ddim", 10)])
def test_policy_extracts_chunk_with_one_batched_idm_call(sampler, steps):
    policy = _tiny_policy(planner_sampler=sampler, idm_sampler=sampler, planner_steps=10, idm_steps=10)
    calls, net_inputs = [], []
    real_sample = policy.idm.sample

    def counting_sample(s, s_next, **kw):
        calls.append((s.shape, s_next.shape))
        return real_sample(s, s_next, **kw)

    policy.idm.sample = counting_sample
    policy.idm.net.register_forward_pre_hook(lambda mod, args: net_inputs.append(args[0].clone()))
    s0 = torch.rand(25) * 2 - 1
    actions = policy.act(s0)
    assert actions.shape == (4, 7)
    assert float(actions.abs().max()) <= 2.0 + 1e-6  # unnormalised into [-2, 2]
    assert calls == [(torch.Size([4, 25]), torch.Size([4, 25]))]
    assert len(net_inputs) == steps and all(x.shape[0] == 4 for x in net_inputs)
    x = net_inputs[0]
    s, s_next = x[:, 7:32], x[:, 32:57]
    assert torch.allclose(s[0], s0)  # first pair starts at the current observation
    assert torch.allclose(s[1:], s_next[:-1])  # consecutive pairs
    assert torch.allclose(s_next, policy.last_plan[0, :4])


def test_policy_batch_reset_and_select_action():
    policy = _tiny_policy(planner_sampler="ddim", idm_sampler="ddim", planner_steps=2, idm_steps=2)
    assert policy.act(torch.zeros(3, 25)).shape == (3, 4, 7)
    policy.reset(seed=3)
    first = [policy.select_action(torch.zeros(25)) for _ in range(5)]  # re-plans after 4
    policy.reset(seed=3)
    again = [policy.select_action(torch.zeros(25)) for _ in range(5)]
    assert all(torch.equal(a, b) for a, b in zip(first, again, strict=True))
    assert first[0].shape == (7,)


def test_policy_from_image_observation_and_joint_loss():
    torch.manual_seed(0)
    vae = VAE(VAEConfig.preset("tiny"))
    policy = _tiny_policy(planner_sampler="ddim", idm_sampler="ddim", planner_steps=2, idm_steps=2)
    policy.vae = vae
    policy.normalizer.set("latent", "minmax", -10.0, 10.0)
    obs = {
        "agentview_image": torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8),
        "robot0_eef_pos": torch.zeros(3),
        "robot0_eef_quat": torch.zeros(4),
        "robot0_gripper_qpos": torch.zeros(2),
    }
    s0 = policy.obs_vector(obs)
    assert s0.shape == (1, 25)
    assert torch.allclose(s0[0, :16], vae.latent_vector(obs["agentview_image"][None])[0] / 10)
    assert policy.act(obs).shape == (4, 7)
    with pytest.raises(ConfigError, match="robot0_eef_pos"):
        policy.obs_vector({"agentview_image": obs["agentview_image"]})

    g = torch.Generator().manual_seed(0)
    loss, metrics = policy.compute_loss({"planner": _planner_batch(g, n=4, d=25), "idm": _idm_batch(g, n=16)})
    loss.backward()
    assert loss.item() == pytest.approx(metrics["planner_loss"] + metrics["idm_loss"], rel=1e-5)
    assert policy.planner.net.final[1].weight.grad is not None
    assert policy.idm.net.out.weight.grad is not None


# --- Diffusion Policy baseline ---------------------------------------------------------------------------


def test_dp_baseline_tiny_loss_and_act():
    torch.manual_seed(0)
    dp = DiffusionPolicy(DPConfig.preset("tiny"))
    batch = {
        "image": torch.randint(0, 256, (3, 64, 64, 3), dtype=torch.uint8),
        "proprio": torch.randn(3, 9),
        "action": torch.rand(3, 16, 7) * 2 - 1,
    }
    loss, metrics = dp.compute_loss(batch)
    loss.backward()
    assert math.isfinite(metrics["dp_loss"])
    assert dp.encoder.pool.kp.weight.grad is not None  # the image encoder is trained end to end
    obs = {
        "agentview_image": batch["image"][0],
        "robot0_eef_pos": torch.zeros(3),
        "robot0_eef_quat": torch.zeros(4),
        "robot0_gripper_qpos": torch.zeros(2),
    }
    assert dp.act(obs, sampler="ddim", num_inference_steps=2).shape == (8, 7)
    with torch.device("meta"):
        paper = DiffusionPolicy(DPConfig.preset("paper"))
    assert 11e6 < count_parameters(paper.encoder) < 11.5e6  # ResNet-18 trunk with GroupNorm


def _expert_rollout(s0: torch.Tensor, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A toy system: s' = s + 0.2 a, and the expert steers to the origin with a = clip(-2 s)."""
    states, actions = [s0], []
    for _ in range(steps):
        a = (-2 * states[-1]).clamp(-1, 1)
        actions.append(a)
        states.append(states[-1] + 0.2 * a)
    return torch.stack(states, 1), torch.stack(actions, 1)  # (B, steps+1, D), (B, steps, A)


@pytest.mark.slow
def test_ldp_learns_a_toy_system_end_to_end():
    """Planner + IDM trained jointly on expert windows recover the expert's next 4 actions."""
    torch.manual_seed(0)
    planner = LatentPlanner(PlannerConfig.preset("tiny", obs_dim=2))
    idm = InverseDynamics(IDMConfig.preset("tiny", obs_dim=2, action_dim=2))
    policy = LDPPolicy(planner, idm, config=LDPPolicyConfig(seed=0, planner_steps=10, idm_steps=10))
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(150):
        states, actions = _expert_rollout(torch.rand(64, 2, generator=g) * 1.6 - 0.8, 8)
        batch = {"planner": {"obs": states[:, 0], "future": states[:, 1:]}, "idm": window_to_pairs(states, actions)}
        loss, _ = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    s0 = torch.rand(32, 2, generator=torch.Generator().manual_seed(9)) * 1.6 - 0.8
    _, expert = _expert_rollout(s0, 4)
    policy.eval()
    for sampler in ("ddpm", "ddim"):
        policy.config.planner_sampler = policy.config.idm_sampler = sampler
        err = (policy.act(s0) - expert).abs().mean().item()
        assert err < 0.5 * expert.abs().mean().item(), (sampler, err)
