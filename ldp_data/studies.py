"""Study files: the per-data-kind ablation (``ldp-data study``) as validated YAML.

A study names a store (and, optionally, how to build it in simulation), the paper-protocol
split, the recipe variants, the training seeds and the evaluation protocol. The runner lives in
:mod:`ldp_models.study`; the JSON Schema is ``schemas/study.schema.json``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ldp_data._yamlfile import read_mapping, validate
from ldp_data.errors import ConfigError


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class BuildPart(_Strict):
    """Episodes made by rolling a policy out: ``count`` kept episodes from seeds ``seed, seed+1, ...``."""

    name: str = Field(description="a label, also the episodes' tag study:<name>")
    policy: str = Field("scripted", description="scripted | scripted-noisy | run:DIR")
    count: int = Field(ge=1)
    seed: int = Field(0, ge=0)
    keep: Literal["successes", "failures", "all"] = "successes"


class ShortDP(_Strict):
    """Failures the paper's way (ldp-method.md §14): a Diffusion Policy trained only briefly on
    the experts, rolled out, its failed attempts kept."""

    recipe: str = Field(description="a dp recipe (path relative to the study file)")
    steps: int = Field(1000, ge=1)
    warmup_steps: int = Field(10, ge=0)
    count: int = Field(ge=1)
    seed: int = Field(20000, ge=0)


class StudyBuild(_Strict):
    env: str = "Lift"
    horizon: int = Field(150, ge=1)
    parts: list[BuildPart] = Field(min_length=1, description="rolled out in this order (ids follow it)")
    short_dp: ShortDP | None = None
    workers: int = Field(1, ge=1)


class StudySplit(_Strict):
    name: str = "study"
    expert: int = Field(ge=1)
    action_free: int = Field(0, ge=0)
    suboptimal: int = Field(0, ge=0)
    val: int = Field(0, ge=0)
    pick: Literal["first", "random"] = "first"
    seed: int = 0
    strip_action_free: bool = True


class SamplerSpec(_Strict):
    sampler: Literal["ddpm", "ddim"] = "ddim"
    steps: int = Field(10, ge=1)
    eta: float = Field(0.0, ge=0.0, le=1.0)

    @property
    def label(self) -> str:
        return "ddpm100" if self.sampler == "ddpm" else f"ddim{self.steps}-eta{self.eta:g}"

    @property
    def cost(self) -> int:
        """Denoising network calls per plan (planner; the IDM runs as many)."""
        return 100 if self.sampler == "ddpm" else self.steps


class StudyEval(_Strict):
    env: str | None = None
    episodes: int = Field(50, ge=1)
    seed: int = Field(100_000, ge=0, description="episode i resets the env with seed + i")
    horizon: int | None = Field(None, ge=1)
    samplers: list[SamplerSpec] = Field(default_factory=lambda: [SamplerSpec(sampler="ddpm")], min_length=1)
    parallel: int = Field(25, ge=1, description="envs stepped in lockstep (one batched policy call per chunk)")
    sample_seed: int = 0


class StudyScore(_Strict):
    """A score the study computes on its store (once, if the store lacks it) before training,
    for variants whose ``idm.optimal_from`` labels episodes by it."""

    method: str = Field(description="smoothness | idle | mi | success-classifier (ldp-data score)")
    where: str = Field("has_actions=true", description="episodes to score (a query)")
    options: dict[str, Any] = Field(default_factory=dict, description="ldp-data score options (k, pca, ...)")


class Variant(_Strict):
    name: str
    recipe: str = Field(description="recipe path, relative to the study file")
    sets: dict[str, Any] = Field(default_factory=dict, description="dotted overrides for this variant")


class Study(_Strict):
    name: str
    store: str = Field(description="store path, relative to the study file")
    build: StudyBuild | None = None
    split: StudySplit
    variants: list[Variant] = Field(min_length=1)
    seeds: list[int] = Field(default_factory=lambda: [1], min_length=1)
    scores: list[StudyScore] = Field(default_factory=list, description="scores computed before training")
    sets: dict[str, Any] = Field(default_factory=dict, description="dotted overrides for every variant")
    eval: StudyEval = Field(default_factory=StudyEval)
    out: str | None = Field(None, description="output directory (default: runs/study-<name>)")

    @model_validator(mode="after")
    def _unique(self) -> Study:
        names = [v.name for v in self.variants]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"variant names must be unique: {', '.join(dup)} repeat")
        labels = [s.label for s in self.eval.samplers]
        if len(set(labels)) != len(labels):
            raise ValueError("eval.samplers: a sampler is listed twice")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError("seeds: a seed is listed twice")
        return self

    # -- loading ------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> Study:
        p = Path(path)
        study = validate(cls, read_mapping(p, "study file"), p)
        base = p.parent
        study.store = _rel(base, study.store)
        for v in study.variants:
            v.recipe = _rel(base, v.recipe)
        if study.build and study.build.short_dp:
            study.build.short_dp.recipe = _rel(base, study.build.short_dp.recipe)
        if study.out:
            study.out = _rel(base, study.out)
        return study


def _rel(base: Path, path: str) -> str:
    if "://" in path or Path(path).is_absolute():
        return path
    return str((base / path).resolve())


# -- cells ----------------------------------------------------------------------------------------

QUICK = {"train.steps": 20, "train.batch_size": 16, "train.idm_batch_size": 32, "train.warmup_steps": 2,
         "train.checkpoint_every": 10, "train.vae_steps": 5, "train.vae_batch_size": 4}


def cell_id(variant: str, seed: int) -> str:
    return f"{variant}/seed{seed}"


def select_cells(study: Study, cells: str | None) -> list[tuple[Variant, int]]:
    """Every (variant, seed), or those named by ``cells`` (comma list of ``variant`` or ``variant:seed``)."""
    all_cells = [(v, s) for s in study.seeds for v in study.variants]  # every variant once before any twice
    if not cells:
        return all_cells
    out = []
    known = {v.name for v in study.variants}
    for item in (c.strip() for c in cells.split(",") if c.strip()):
        name, _, seed = item.partition(":")
        if name not in known:
            raise ConfigError(f"--cells: unknown variant '{name}' (the study has {', '.join(sorted(known))})")
        if seed and (not seed.lstrip("-").isdigit() or int(seed) not in study.seeds):
            raise ConfigError(f"--cells: seed '{seed}' of {name} is not one of the study's seeds {study.seeds}")
        out += [(v, s) for v, s in all_cells if v.name == name and (not seed or s == int(seed))]
    return [c for c in all_cells if c in out]
