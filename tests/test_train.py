"""ldp-data train end to end on a tiny store: stages, latents in the store, resume, DDP."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ldp_data.curation import LabelChange, label, split_paper
from ldp_data.recipes import Recipe
from ldp_data.sources.base import ingest_sources
from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource
from ldp_data.store import Store
from ldp_data.testing.synthetic import write_robomimic

from .helpers import run_cli

ROOT = Path(__file__).resolve().parents[1]
FAST = {"train.vae_steps": 3, "train.vae_batch_size": 4, "train.steps": 4, "train.batch_size": 8,
        "train.idm_batch_size": 16, "train.log_every": 1, "train.checkpoint_every": 2,
        "model.vae_channels": [8, 16, 16, 16, 16, 16], "model.vae_norm_groups": 4}


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("train")
    demos = write_robomimic(d / "demos.hdf5", n_demos=8, length=14, image_size=64, cameras=("agentview",))
    fails = write_robomimic(d / "fails.hdf5", n_demos=4, length=14, image_size=64, cameras=("agentview",),
                            seed=3, success=[False] * 4)
    path = d / "store.zarr"
    with Store.create(path) as st:
        ingest_sources(st, [lambda: RobomimicSource(demos, RobomimicOptions())], command="t", args={})
        ingest_sources(st, [lambda: RobomimicSource(fails, RobomimicOptions(optimality="from-success"))],
                       command="t", args={})
        split_paper(st, "paper", expert=3, action_free=4, suboptimal=4, val=1, seed=0)
        label(st, "split:paper=action_free", LabelChange(strip_actions=True))
    return path


def _recipe(store: Path, **extra: object) -> Recipe:
    return Recipe.load(ROOT / "recipes" / "lift" / "tiny" / "ldp_actionfree_subopt.yaml",
                       {"store": str(store), **FAST, **extra})


def test_train_stages_latents_and_resume(tiny_store: Path, tmp_path: Path) -> None:
    from ldp_models.training.pipeline import latent_key_for, train

    torch.set_num_threads(1)
    run = tmp_path / "run"
    r = train(_recipe(tiny_store), run)
    assert r.counts == {"vae": 11, "planner": 7, "idm_optimal": 3, "idm_suboptimal": 4, "val": 1}
    for f in ("recipe.yaml", "selection.json", "stats.json", "metrics.json", "timings.json", "vae/latest.pt",
              "ldp/latest.pt", "ldp/train_log.csv"):
        assert (run / f).exists(), f
    m = json.loads((run / "metrics.json").read_text())
    assert m["heldout"] == 1.0 and all(np.isfinite(v) for v in m.values())
    st = Store.open(tiny_store)
    key = latent_key_for("obs/agentview_image")
    spec = st.stream_specs[key]
    assert spec.shape == [16] and spec.derived_from["image_key"] == "obs/agentview_image"
    lat = st.read_episode(0, streams=[key])[key]
    assert lat.shape == (st.episode(0).length, 16) and np.isfinite(lat).all()
    n_prov = len(st.provenance())
    # resume: more planner steps continue from step 4; the VAE is unchanged so latents are reused
    r2 = train(_recipe(tiny_store, **{"train.steps": 6}), run)
    rows = (run / "ldp" / "train_log.csv").read_text().strip().splitlines()
    assert [int(x.split(",")[0]) for x in rows[1:]] == [1, 2, 3, 4, 5, 6]
    assert len(Store.open(tiny_store).provenance()) == n_prov
    assert torch.load(run / "ldp" / "latest.pt", weights_only=False)["step"] == 6
    assert r2.metrics["final_loss"] > 0


def test_new_vae_invalidates_latents(tiny_store: Path, tmp_path: Path) -> None:
    from ldp_models.training.pipeline import latent_key_for, train

    torch.set_num_threads(1)
    train(_recipe(tiny_store, **{"train.seed": 5}), tmp_path / "a")
    key = latent_key_for("obs/agentview_image")
    first = Store.open(tiny_store).stream_specs[key].derived_from["vae_checkpoint"]
    train(_recipe(tiny_store, **{"train.seed": 6}), tmp_path / "b")
    second = Store.open(tiny_store).stream_specs[key].derived_from["vae_checkpoint"]
    assert first != second
    # the latents themselves are the new VAE's (posterior means of every frame), not the old ones
    from ldp_models.training.loop import load_checkpoint
    from ldp_models.training.pipeline import build_vae_config
    from ldp_models.vae import VAE

    def encoder(run: Path) -> VAE:
        vae = VAE(build_vae_config(_recipe(tiny_store)))
        vae.load_state_dict(load_checkpoint(run / "vae" / "latest.pt")["model"])
        return vae.eval()

    st = Store.open(tiny_store)
    ids = [r.id for r in st.episodes()][:3]
    with torch.no_grad():
        for i in ids:
            frames = torch.from_numpy(st.read_episode(i, streams=["obs/agentview_image"])["obs/agentview_image"])
            stored = st.read_episode(i, streams=[key])[key]
            np.testing.assert_allclose(stored, encoder(tmp_path / "b").latent_vector(frames).numpy(),
                                       rtol=1e-4, atol=1e-5)
            assert not np.allclose(stored, encoder(tmp_path / "a").latent_vector(frames).numpy(), atol=1e-3)


def test_cli_check_and_bad_recipe(tiny_store: Path, tmp_path: Path) -> None:
    recipe = ROOT / "recipes" / "lift" / "tiny" / "ldp_subopt.yaml"
    out = run_cli("train", str(recipe), "--store", str(tiny_store), "--check", "--json", check=True)
    assert json.loads(out.stdout)["counts"]["idm_suboptimal"] == 4
    bad = run_cli("train", str(recipe), "--store", str(tiny_store), "--set", "horizons.window=41")
    assert bad.returncode == 1 and "horizons.window" in bad.stderr and "Traceback" not in bad.stderr
    bad = run_cli("train", str(recipe), "--store", str(tiny_store), "--set", "train.stepz=3")
    assert bad.returncode == 1 and "train.stepz" in bad.stderr


def _ddp_worker(rank: int, store: str, run: str, init: str) -> None:
    import torch.distributed as dist

    from ldp_models.training.pipeline import train

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init}", rank=rank, world_size=2)
    try:
        train(_recipe(Path(store)), run, device="cpu")
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_two_process_gloo_ddp_run(tiny_store: Path, tmp_path: Path) -> None:
    torch.multiprocessing.spawn(_ddp_worker, args=(str(tiny_store), str(tmp_path / "run"), str(tmp_path / "init")),
                                nprocs=2, join=True)
    assert torch.load(tmp_path / "run" / "ldp" / "latest.pt", weights_only=False)["step"] == 4
    assert (tmp_path / "run" / "metrics.json").exists()


def test_dp_baseline_trains_from_the_recipe(tiny_store: Path, tmp_path: Path) -> None:
    from ldp_models.training.pipeline import load_dp_policy, train

    torch.set_num_threads(1)
    r = Recipe.load(ROOT / "recipes" / "lift" / "tiny" / "dp.yaml", {"store": str(tiny_store), **FAST})
    res = train(r, tmp_path / "dp")
    assert res.counts == {"dp": 3, "val": 1} and np.isfinite(res.metrics["final_loss"])
    policy, recipe, stats = load_dp_policy(tmp_path / "dp", device="cpu")
    obs = {"agentview_image": np.zeros((64, 64, 3), np.uint8), "proprio": np.zeros(9, np.float32)}
    actions = policy.act(obs, sampler="ddim", num_inference_steps=2)
    assert actions.shape == (8, 7)


def test_variants_with_the_same_vae_share_latents(tiny_store: Path, tmp_path: Path) -> None:
    """LDP variants of one task train the same VAE (same data, seed, settings): the second run
    finds its latents already in the store, as the paper shares one VAE per task."""
    from ldp_models.training.pipeline import train

    torch.set_num_threads(1)
    train(_recipe(tiny_store, **{"train.seed": 9}), tmp_path / "afs")
    n = len(Store.open(tiny_store).provenance())
    other = Recipe.load(ROOT / "recipes" / "lift" / "tiny" / "ldp_actionfree.yaml",
                        {"store": str(tiny_store), **FAST, "train.seed": 9})
    train(other, tmp_path / "af")
    assert len(Store.open(tiny_store).provenance()) == n  # no second "encode latents"


@pytest.fixture(scope="module")
def tiny_run(tiny_store: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A trained tiny LDP run (shared by the eval tests)."""
    from ldp_models.training.pipeline import train

    torch.set_num_threads(1)
    run = tmp_path_factory.mktemp("run") / "run"
    train(_recipe(tiny_store), run)
    return run


@pytest.mark.sim
@pytest.mark.slow
def test_eval_in_robosuite_writes_failures_back(tiny_run: Path, tmp_path: Path) -> None:
    """A trained tiny run drives real robosuite Lift; its failed episode lands in the store."""
    from ldp_models.evaluation import evaluate

    torch.set_num_threads(1)
    run = tiny_run
    out = tmp_path / "evalstore.zarr"
    with Store.create(out) as st:
        res = evaluate(run, env="Lift", episodes=1, horizon=8, seed=3, store=st, keep="failures",
                       plan_dir=tmp_path / "plans")
    assert res.episodes == 1 and res.successes == 0 and res.ci95[1] > 0.5 and res.written_to_store == 1
    rec = Store.open(out).episode(0)
    assert rec.optimal is False and rec.has_actions and rec.success is False and "eval" in rec.tags
    assert rec.length == 9 and any((tmp_path / "plans").glob("plan_*.png"))
    assert (run / "eval").is_dir()


@pytest.mark.sim
@pytest.mark.slow
def test_eval_cli_with_workers_matches_one_process(tiny_run: Path, tmp_path: Path) -> None:
    """``ldp-data eval --workers 2`` as a user runs it gives the same episodes, outcomes and stored
    data as one process in-process (each episode's seed fixes its rollout)."""
    from ldp_models.evaluation import evaluate

    torch.set_num_threads(1)
    with Store.create(tmp_path / "eval1.zarr") as st:
        one = evaluate(tiny_run, env="Lift", episodes=2, horizon=3, seed=7, workers=1, store=st, keep="all").as_dict()
    proc = run_cli("eval", str(tiny_run), "--env", "Lift", "--episodes", "2", "--horizon", "3", "--seed", "7",
                   "--workers", "2", "--store", str(tmp_path / "eval2.zarr"), "--keep", "all", "--json", check=True)
    two = json.loads(proc.stdout)
    assert one["episodes"] == two["episodes"] == 2 and one["written_to_store"] == two["written_to_store"] == 2
    assert one["per_episode"] == two["per_episode"] and [p["seed"] for p in two["per_episode"]] == [7, 8]
    assert one["ci95"] == two["ci95"] and len(two["ci95"]) == 2
    # the same episodes written back (the policy's float maths may differ in the last bits with
    # the thread count, so streams are compared to a tolerance and hashes are not compared:
    # actions ~1e-6 apart move the arm ~1e-8 m, which can round a rendered pixel one level the
    # other way — seen on one machine, 1 pixel of 49,152 — so frames may differ by one level in
    # at most 0.1 % of their pixels; any other change of episode, seed or step moves thousands)
    a, st = Store.open(tmp_path / "eval1.zarr"), Store.open(tmp_path / "eval2.zarr")
    for ra, rb in zip(a.episodes(), st.episodes(), strict=True):
        assert ra.model_dump(exclude={"content_hash"}) == rb.model_dump(exclude={"content_hash"})
        xa, xb = a.read_episode(ra.id), st.read_episode(rb.id)
        assert set(xa) == set(xb)
        for k in xa:
            if xa[k].dtype == np.uint8 and xa[k].ndim == 4:  # rendered frames
                diff = np.abs(xb[k].astype(int) - xa[k].astype(int))
                assert diff.max() <= 1 and (diff > 0).mean() <= 1e-3, (k, diff.max(), int((diff > 0).sum()))
                continue
            np.testing.assert_allclose(xb[k].astype(float), xa[k].astype(float), atol=1e-4, err_msg=k)
    assert st.n_episodes == 2 and all("eval" in r.tags and r.has_actions for r in st.episodes())
    assert [r.command for r in st.provenance()] == ["eval"]
