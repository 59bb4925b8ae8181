"""Every recipe and study the repo ships loads and validates (fragments — ``_base.yaml``,
``tiny.yaml``, ``state.yaml`` — only through the recipes that extend them)."""

from __future__ import annotations

from pathlib import Path

import pytest

from ldp_data.recipes import Recipe
from ldp_data.studies import Study

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
FRAGMENTS = {"_base.yaml", "tiny.yaml", "state.yaml"}
SHIPPED = sorted(p for p in RECIPES.rglob("*.yaml")
                 if p.name not in FRAGMENTS and not {"studies", "stores"} & set(p.relative_to(RECIPES).parts))
STUDIES = sorted((RECIPES / "studies").glob("*.yaml"))


def test_the_repo_ships_a_full_set_per_task() -> None:
    variants = {"dp", "ldp", "ldp_subopt", "ldp_actionfree", "ldp_actionfree_subopt"}
    for task in ("lift", "can", "square", "aloha_cube"):
        for flavour in ("", "tiny", "state"):
            d = RECIPES / task / flavour
            assert {p.stem for p in d.glob("*.yaml")} >= variants, d


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(RECIPES)))
def test_shipped_recipe_loads(path: Path) -> None:
    r = Recipe.load(path)
    assert r.name and r.store
    state = "state" in path.relative_to(RECIPES).parts
    assert (r.data.image_key is None) == state  # state presets have no camera, the others one
    if state:
        assert r.eval.sampler == "ddpm"  # the sampler the Lift state study recommends
        assert r.data.proprio_keys[-1] in ("obs/object", "obs/qpos")


@pytest.mark.parametrize("path", STUDIES, ids=lambda p: p.name)
def test_shipped_study_loads_with_its_recipes(path: Path) -> None:
    study = Study.load(path)
    for v in study.variants:
        r = Recipe.load(v.recipe, v.sets)
        assert r.eval.env == study.eval.env or r.eval.env is None
