"""State-space recipes and ``ldp-data study`` end to end, on a small store rolled out in robosuite."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

pytest.importorskip("robosuite")

from ldp_data.errors import ConfigError  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RECIPES = ROOT / "recipes" / "lift" / "state"
pytestmark = [pytest.mark.slow, pytest.mark.sim]


@pytest.fixture(scope="module")
def lift_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """7 scripted Lift demos and 3 failed noisy rollouts, low-dim only (no cameras)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from ldp_data.sim.rollout import RolloutOptions, run_rollouts
    from ldp_data.store import Store

    path = tmp_path_factory.mktemp("study") / "lift_state.zarr"
    with Store.open_or_create(path, command="test") as st:
        run_rollouts(RolloutOptions(env="Lift", policy="scripted", horizon=60, seed=0, keep="successes", until_kept=7),
                     store=st)
        run_rollouts(RolloutOptions(env="Lift", policy="scripted-noisy", horizon=60, seed=1000, keep="failures",
                                    until_kept=3), store=st)
    return path


def _study_file(tmp: Path, store: Path, **over: object) -> Path:
    doc: dict[str, object] = {
        "name": "t",
        "store": str(store),
        "split": {"name": "study", "expert": 2, "action_free": 4, "suboptimal": 3, "val": 1, "pick": "first"},
        "variants": [{"name": "dp", "recipe": str(RECIPES / "dp.yaml")},
                     {"name": "ldp_afs", "recipe": str(RECIPES / "ldp_actionfree_subopt.yaml")}],
        "seeds": [1],
        "eval": {"env": "Lift", "episodes": 3, "seed": 100000, "horizon": 30,
                 "samplers": [{"sampler": "ddim", "steps": 2, "eta": 1.0}]},
        "out": str(tmp / "out"),
    }
    doc.update(over)
    f = tmp / "study.yaml"
    f.write_text(yaml.safe_dump(doc))
    return f


def _table(out: Path) -> list[dict[str, object]]:
    rows = json.loads((out / "study.json").read_text())["rows"]
    return [{k: v for k, v in r.items() if k not in ("eval_seconds", "train_s")} for r in rows]


def test_state_recipe_trains_and_evaluates(lift_store: Path, tmp_path: Path) -> None:
    """No camera, no VAE: the planner and IDM train on low-dim vectors and the policy runs in Lift."""
    from ldp_data.curation import split_paper
    from ldp_data.recipes import Recipe
    from ldp_data.store import Store
    from ldp_models.evaluation import SamplerChoice, evaluate_batched
    from ldp_models.training.pipeline import train

    with Store.open(lift_store, mode="a", command="test") as st:
        split_paper(st, "e2e", expert=2, action_free=4, suboptimal=3, val=1, pick="first")
    r = Recipe.load(RECIPES / "ldp_actionfree_subopt.yaml",
                    {"store": str(lift_store), "split": "e2e", "train.steps": 20, "train.batch_size": 8,
                     "train.idm_batch_size": 16, "train.warmup_steps": 2, "train.checkpoint_every": 10})
    assert r.data.image_key is None and "obs/object" in r.data.proprio_keys
    res = train(r, tmp_path / "run", device="cpu")
    assert not (tmp_path / "run" / "vae").exists()
    assert res.counts == {"vae": 0, "planner": 6, "idm_optimal": 2, "idm_suboptimal": 3, "val": 1}
    m = res.metrics
    for key in ("planner_forecast_mse", "planner_repeat_mse", "idm_action_mse"):
        assert m[key] == m[key] and m[key] >= 0  # finite
    assert "vae_recon_mse" not in m
    stats = json.loads((tmp_path / "run" / "stats.json").read_text())
    assert len(stats["obs_min"]) == 3 + 4 + 2 + 10  # eef pos, quat, gripper, object: no latent
    er = evaluate_batched(tmp_path / "run", seeds=[100000, 100001], horizon=12, sampler=SamplerChoice("ddim", 2, 1.0))
    assert er.episodes == 2 and [p["seed"] for p in er.per_episode] == [100000, 100001]
    assert all(1 <= p["steps"] <= 12 for p in er.per_episode)
    assert er.training_seeds == [] and r.eval.seed == 100000  # the default eval seeds are past the demos'
    with Store.open(lift_store) as st:
        stored = {st.episode_attrs(e.id)["seed"] for e in st.episodes("source=rollout")}
    demo_seed = min(stored)
    seen = sorted(stored & {demo_seed, demo_seed + 1})
    # the CLI eval runs it too (unbatched path, no cameras), and names eval seeds a stored rollout began from
    cli = subprocess.run([sys.executable, "-m", "ldp_data.cli", "eval", str(tmp_path / "run"), "--episodes", "2",
                          "--horizon", "8", "--seed", str(demo_seed)], capture_output=True, text=True)
    assert cli.returncode == 0, cli.stderr
    out = " ".join((cli.stdout + cli.stderr).split())
    assert (f"{len(seen)} of the 2 eval seeds ({seen[0]}..{seen[-1]}) are initial states of rollouts in the run's "
            "store" in out), out
    saved = json.loads((tmp_path / "run" / "eval" / f"Lift_seed{demo_seed}_n2.json").read_text())
    assert saved["episodes"] == 2 and saved["training_seeds"] == seen


def test_quick_study_writes_outputs_and_repeats_exactly(lift_store: Path, tmp_path: Path) -> None:
    from ldp_data.studies import Study
    from ldp_models.study import run_study

    a = tmp_path / "a"
    a.mkdir()
    study = Study.load(_study_file(a, lift_store))
    summary = run_study(study, quick=True)
    out = a / "out-quick"
    for name in ("study.json", "study.md", "study.png"):
        assert (out / name).stat().st_size > 0, name
    assert summary["cells_done"] == 2 and summary["eval"]["episodes"] == 3
    assert [r["variant"] for r in summary["rows"]] == ["dp", "ldp_afs"]
    assert all(r["episodes"] == 3 and r["seeds"] == [1] for r in summary["rows"])
    ldp_row = summary["rows"][1]
    assert ldp_row["planner_repeat_mse"] is not None and ldp_row["idm_action_mse"] is not None
    assert "| ldp_afs | ddim2-eta1 |" in (out / "study.md").read_text()
    # every cell saw the same episode seeds
    cells = [json.loads(p.read_text()) for p in sorted(out.glob("cells/*/seed1/cell.json"))]
    seeds = [[e["seed"] for e in c["evals"]["ddim2-eta1"]["per_episode"]] for c in cells]
    assert seeds == [[100000, 100001, 100002]] * 2
    # the same study again, elsewhere: the same table
    b = tmp_path / "b"
    b.mkdir()
    run_study(Study.load(_study_file(b, lift_store)), quick=True)
    assert _table(b / "out-quick") == _table(out)


def test_killed_study_resumes_without_redoing_finished_cells(lift_store: Path, tmp_path: Path) -> None:
    f = _study_file(tmp_path, lift_store)
    out = tmp_path / "out-quick"
    first = out / "cells" / "dp" / "seed1" / "cell.json"
    proc = subprocess.Popen([sys.executable, "-m", "ldp_data.cli", "study", str(f), "--quick"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 600
    while not first.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    assert first.exists(), proc.stderr.read().decode() if proc.stderr else "no cell written"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = first.read_bytes(), first.stat().st_mtime_ns
    ckpt = out / "cells" / "dp" / "seed1" / "run" / "dp" / "latest.pt"
    ckpt_mtime = ckpt.stat().st_mtime_ns
    r = subprocess.run([sys.executable, "-m", "ldp_data.cli", "study", str(f), "--quick"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "dp/seed1: done before, skipped" in r.stderr
    assert (first.read_bytes(), first.stat().st_mtime_ns) == before
    assert ckpt.stat().st_mtime_ns == ckpt_mtime  # not retrained
    assert json.loads((out / "study.json").read_text())["cells_done"] == 2


def test_bad_study_files_fail_before_training(lift_store: Path, tmp_path: Path) -> None:
    from ldp_data.studies import Study
    from ldp_models.study import run_study

    with pytest.raises(ConfigError, match=r"study.yaml: colour: Extra inputs are not permitted"):
        Study.load(_study_file(tmp_path, lift_store, colour="red"))
    with pytest.raises(ConfigError, match=r"variants.1.name: Field required"):
        Study.load(_study_file(tmp_path, lift_store, variants=[{"name": "dp", "recipe": "x.yaml"}, {"recipe": "y"}]))
    study = Study.load(_study_file(tmp_path, lift_store))
    with pytest.raises(ConfigError, match=r"--cells: unknown variant 'ldp_nope'"):
        run_study(study, cells="ldp_nope", quick=True)
    bad_recipe = Study.load(_study_file(tmp_path, lift_store,
                                        variants=[{"name": "dp", "recipe": str(tmp_path / "missing.yaml")}]))
    with pytest.raises(ConfigError, match=r"variants.dp.recipe: .*missing.yaml: no such recipe"):
        run_study(bad_recipe, quick=True)
    too_many = Study.load(_study_file(tmp_path, lift_store, split={"name": "big", "expert": 50}))
    with pytest.raises(ConfigError, match=r"split: .*asked for 50 expert"):
        run_study(too_many, quick=True)
    clash = Study.load(_study_file(tmp_path, lift_store, eval={"env": "Lift", "episodes": 3, "seed": 0}))
    with pytest.raises(ConfigError, match=r"eval.seed: episodes 0..2 of the store were recorded from eval seeds"):
        run_study(clash, quick=True)
    assert not (tmp_path / "out-quick" / "cells").exists()  # nothing trained


def test_study_cell_labels_the_idm_by_a_score(lift_store: Path, tmp_path: Path) -> None:
    """The study computes its scores once, and a variant's IDM optimal half comes from one."""
    from ldp_data.store import Store
    from ldp_data.studies import Study
    from ldp_models.study import run_study

    store = tmp_path / "scored.zarr"
    import shutil

    shutil.copytree(lift_store, store)
    variants = [{"name": "by_score", "recipe": str(RECIPES / "ldp_subopt.yaml"),
                 "sets": {"idm.optimal_from": {"score": "smoothness.jerk", "rule": "top:2"}}}]
    f = _study_file(tmp_path, store, variants=variants, scores=[{"method": "smoothness"}])
    summary = run_study(Study.load(f), quick=True)
    with Store.open(store) as st:
        assert "score.smoothness.jerk" in st.score_names
        jerk = {r.id: r.scores["score.smoothness.jerk"] for r in st.episodes("has_actions=true")}
        pool = [r.id for r in st.episodes() if r.splits.get("study") in ("expert", "suboptimal")]
        n_logged = len(st.provenance())
    cell = json.loads((tmp_path / "out-quick" / "cells" / "by_score" / "seed1" / "cell.json").read_text())
    best2 = sorted(sorted(pool, key=lambda i: (-jerk[i], i))[:2])
    assert cell["idm_optimal_from"] == {"score": "smoothness.jerk", "rule": "top:2"}
    assert cell["counts"]["idm_optimal"] == 2 and cell["counts"]["idm_suboptimal"] == len(pool) - 2
    assert cell["idm_labels"]["idm_optimal"] == 2
    assert "the IDM's optimal half is `smoothness.jerk` top:2" in (tmp_path / "out-quick" / "study.md").read_text()
    assert summary["rows"][0]["idm_labels"] == cell["idm_labels"]
    # the chosen episodes are the two best-scored of the IDM's pool, and they fed the IDM
    sel = json.loads((tmp_path / "out-quick" / "cells" / "by_score" / "seed1" / "run" / "selection.json").read_text())
    assert sel["ids"]["idm_optimal"] == best2
    with Store.open(store) as st:
        flagged = sum(st.episode(i).optimal is True for i in best2)
    assert cell["idm_labels"]["idm_optimal_flagged_optimal"] == flagged
    # scores are computed once: a second run does not rescore
    run_study(Study.load(f), quick=True)
    with Store.open(store) as st:
        assert len(st.provenance()) == n_logged
    with pytest.raises(ConfigError, match=r"scores.0: the store's score.smoothness was computed with where"):
        run_study(Study.load(_study_file(tmp_path, store, variants=variants,
                                         scores=[{"method": "smoothness", "where": "optimal=true"}])), quick=True)
