"""Recipes: which episodes feed which LDP model, how they are mixed, and how training runs.

A recipe is YAML validated by :class:`Recipe` (JSON Schema: ``schemas/recipe.schema.json``).
Selections are queries over the episode table (``ldp_data.store.query``) intersected with parts
of a named split. Defaults follow the paper:

* VAE — every image of the split (expert, action-free and suboptimal alike);
* planner — optimal episodes, with or without actions (``include_suboptimal`` feeds every
  observation stream as an ablation);
* IDM — action-labelled episodes, optimal and suboptimal mixed at ``optimal_fraction`` (0.5),
  exact in every batch (``mix: exact``) or per sample as the original code did (``bernoulli``).

:func:`resolve` checks a recipe against a store before anything trains and returns the episode
ids of each role; every impossible request fails with a message naming the recipe field.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ldp_data._yamlfile import read_mapping, validate
from ldp_data.errors import ConfigError
from ldp_data.models import EpisodeRecord
from ldp_data.store import Store
from ldp_data.store.query import as_query


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Selection(_Strict):
    """Episodes for one model: ``where`` (a query) and, when the recipe names a split, the
    split ``parts`` to draw from (null: every episode in the split)."""

    where: str = ""
    parts: list[str] | None = None


class ScoreLabels(_Strict):
    """Label the IDM's episodes by a score instead of their ``optimal`` flag (``ldp-data score``)."""

    score: str = Field(description="a score column (score.mi) or method (mi: its main column); higher is better")
    rule: str = Field("top-half", description="top-half | bottom-half | top:N | top:P% | OP VALUE (>= q50)")


class IdmSelection(Selection):
    where: str = "has_actions=true"
    optimal_from: ScoreLabels | None = Field(
        None, description="derive the optimal/suboptimal halves of the mix from a score within the IDM's "
                          "selection (the flags are not read); every selected episode must be scored")
    optimal_fraction: float = Field(0.5, ge=0.0, le=1.0, description="share of optimal transitions per batch")
    mix: Literal["exact", "bernoulli"] = Field(
        "exact", description="exact: fixed count per batch; bernoulli: per-sample draw (the original code)")


class PlannerSelection(Selection):
    where: str = "optimal=true"
    include_suboptimal: bool = Field(False, description="ablation: plan on every observation stream")


class DataConfig(_Strict):
    image_key: str | None = Field(
        "obs/agentview_image",
        description="camera stream encoded by the VAE; null: a state-space recipe (no VAE, no cameras)")
    proprio_keys: list[str] = Field(
        default_factory=lambda: ["obs/robot0_eef_pos", "obs/robot0_eef_quat", "obs/robot0_gripper_qpos"],
        description="low-dim streams appended to the observation vector (state recipes add e.g. obs/object)")
    image_size: int = Field(64, ge=8)

    @property
    def state_space(self) -> bool:
        return self.image_key is None


class Horizons(_Strict):
    window: int = Field(9, ge=2, description="current + planned states (H_p = window - 1)")
    action: int = Field(4, ge=1, description="actions executed per plan (H_a)")

    @model_validator(mode="after")
    def _check(self) -> Horizons:
        if self.action > self.window - 1:
            raise ValueError(f"horizons.action ({self.action}) must be <= horizons.window - 1 ({self.window - 1})")
        if (self.window - 1) % 4:
            raise ValueError(f"horizons.window - 1 ({self.window - 1}) must be divisible by 4 (the planner U-Net halves it twice)")
        return self


class Normalization(_Strict):
    widen: float = Field(0.1, ge=0.0, description="widen proprio min/max by this fraction (the original: 0.1)")
    latent_bound: float | None = Field(None, gt=0, description="fixed |latent| bound; null: computed from data")
    latent: Literal["shared", "per_dim"] = Field(
        "shared", description="shared: one |latent| bound for every latent dim (the original); per_dim: each "
                              "dim its own widened min/max, like proprio")
    action: Literal["clip", "minmax"] = Field("clip", description="clip: actions already in [-1, 1] (robomimic)")

    @model_validator(mode="after")
    def _one_latent_rule(self) -> Normalization:
        if self.latent == "per_dim" and self.latent_bound is not None:
            raise ValueError("latent_bound is a shared bound: it does not go with latent: per_dim")
        return self


class ModelSizes(_Strict):
    size: Literal["tiny", "paper"] = "tiny"
    vae_beta: float | None = Field(None, ge=0, description="VAE KL weight: 1e-5 Lift, 1e-6 Can/Square, 1e-7 ALOHA")
    vae_channels: list[int] | None = Field(None, description="VAE block widths (paper: [128,256,256,256,256,256])")
    vae_norm_groups: int | None = Field(None, ge=1, description="VAE GroupNorm groups (paper: 32)")
    planner_down_dims: list[int] | None = Field(None, description="planner U-Net widths (paper: [256,512,1024]; ALOHA [512,1024,2048])")
    idm_blocks: int | None = Field(None, ge=1, description="IDM residual blocks (paper: 3; Can: 5)")
    idm_hidden_dim: int | None = Field(None, ge=1, description="IDM width (paper: 256; tiny preset: 64)")
    planner_step_embed_dim: int | None = Field(None, ge=1, description="planner diffusion-step embedding (paper: 256)")
    planner_residual: bool = Field(
        False, description="the planner diffuses the change from the current state, not the states")
    planner_full_res_skip: bool = Field(
        False, description="feed the planner U-Net's full-resolution skip to its output (DP's drops it; "
                           "narrow planners need it to learn: docs/training.md)")
    planner_input_skip: bool = Field(
        False, description="a linear path from the planner U-Net's noisy input to its output (a top level "
                           "narrower than ~2 channels per observation value cannot copy it: docs/training.md)")


class TrainSettings(_Strict):
    seed: int = 1
    vae_steps: int = Field(300_000, ge=1)
    vae_batch_size: int = Field(128, ge=1)
    steps: int = Field(500_000, ge=1, description="planner + IDM gradient steps")
    batch_size: int = Field(256, ge=1, description="planner windows per batch")
    idm_batch_size: int = Field(2048, ge=1, description="IDM transitions per batch")
    lr: float = Field(1e-4, gt=0)
    warmup_steps: int = Field(1000, ge=0)
    log_every: int = Field(10, ge=1)
    checkpoint_every: int = Field(100_000, ge=1)
    num_workers: int = Field(0, ge=0)


class EvalSettings(_Strict):
    env: str | None = None
    episodes: int = Field(50, ge=1)
    horizon: int = Field(400, ge=1)
    seed: int = Field(100_000, ge=0, description="first env seed; the default is past the seeds `rollout` and the "
                                                 "generators record demos from (0, 10000, ...), so a policy is not "
                                                 "evaluated on its training episodes' initial states")
    sampler: Literal["ddpm", "ddim"] = "ddim"
    ddim_steps: int = Field(10, ge=1)
    ddim_eta: float = Field(0.0, ge=0.0, le=1.0, description="DDIM noise: 0 deterministic, 1 DDPM-like")
    workers: int = Field(1, ge=1)


class Recipe(_Strict):
    """One LDP (or DP) training recipe."""

    name: str
    method: Literal["ldp", "dp"] = "ldp"
    task: str = ""
    store: str = Field(description="store path, relative to the recipe file or absolute")
    split: str | None = Field(None, description="split name; parts in the selections refer to it")
    data: DataConfig = Field(default_factory=DataConfig)
    vae: Selection = Field(default_factory=Selection)
    planner: PlannerSelection = Field(default_factory=PlannerSelection)
    idm: IdmSelection = Field(default_factory=IdmSelection)
    val_parts: list[str] = Field(default_factory=lambda: ["val"], description="split parts held out for validation")
    horizons: Horizons = Field(default_factory=Horizons)
    normalization: Normalization = Field(default_factory=Normalization)
    model: ModelSizes = Field(default_factory=ModelSizes)
    train: TrainSettings = Field(default_factory=TrainSettings)
    eval: EvalSettings = Field(default_factory=EvalSettings)

    @classmethod
    def load(cls, path: str | Path, overrides: dict[str, Any] | None = None) -> Recipe:
        """Read a recipe file; ``extends: other.yaml`` (or a list) merges it over its bases, and
        ``overrides`` (dotted keys, e.g. ``{"train.steps": 100}``) over the result."""
        p = Path(path)
        raw = _load_raw(p, ())
        for key, value in (overrides or {}).items():
            _set_dotted(raw, key, value)
        recipe = validate(cls, raw, p)
        if not Path(recipe.store).is_absolute() and "://" not in recipe.store:
            recipe.store = str((p.parent / recipe.store).resolve()) if (p.parent / recipe.store).exists() else recipe.store
        return recipe


def _load_raw(p: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    if p.resolve() in chain:
        raise ConfigError(f"{p}: extends itself through {' -> '.join(str(c) for c in chain)}")
    raw = read_mapping(p, "recipe")
    bases = raw.pop("extends", None)
    if bases is None:
        return raw
    merged: dict[str, Any] = {}
    for base in [bases] if isinstance(bases, str) else list(bases):
        merged = _deep_merge(merged, _load_raw(p.parent / base, (*chain, p.resolve())))
    return _deep_merge(merged, raw)


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _set_dotted(d: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    for k in parts[:-1]:
        d = d.setdefault(k, {})
        if not isinstance(d, dict):
            raise ConfigError(f"override {key}: '{k}' is not a mapping")
    d[parts[-1]] = value


@dataclass
class ResolvedData:
    """Episode ids per role, after checking the recipe against the store."""

    vae: list[int]
    planner: list[int]
    idm_optimal: list[int]
    idm_suboptimal: list[int]
    val: list[int]

    def counts(self) -> dict[str, int]:
        return {"vae": len(self.vae), "planner": len(self.planner), "idm_optimal": len(self.idm_optimal),
                "idm_suboptimal": len(self.idm_suboptimal), "val": len(self.val)}


def _select(store: Store, recipe: Recipe, sel: Selection, field: str) -> list[EpisodeRecord]:
    try:
        recs = store.episodes(as_query(sel.where))
    except ValueError as exc:
        raise ConfigError(f"recipe {recipe.name}: {field}.where: {exc}") from None
    split = recipe.split
    if split is None:
        return recs
    if sel.parts is not None:
        return [r for r in recs if r.splits.get(split) in sel.parts]
    return [r for r in recs if split in r.splits and r.splits[split] not in recipe.val_parts]


def _labels_from_score(store: Store, recipe: Recipe, idm: list[EpisodeRecord]
                       ) -> tuple[list[EpisodeRecord], list[EpisodeRecord]]:
    """The IDM selection split by ``idm.optimal_from``: (chosen by the rule, the rest)."""
    import numpy as np

    from ldp_data.errors import QueryError
    from ldp_data.scores import choose, score_column

    lab = recipe.idm.optimal_from
    assert lab is not None
    try:
        col = score_column(store, lab.score)
    except QueryError as exc:
        raise ConfigError(f"recipe {recipe.name}: idm.optimal_from.score: {exc}") from None
    unscored = [r.id for r in idm if col not in r.scores]
    if unscored:
        raise ConfigError(f"recipe {recipe.name}: idm.optimal_from: {len(unscored)} of the IDM's {len(idm)} "
                          f"episodes have no {col} (e.g. episode {unscored[0]}); score them with ldp-data score")
    if not idm:
        return [], []
    try:
        chosen = set(choose(np.array([r.id for r in idm]), np.array([r.scores[col] for r in idm]), lab.rule))
    except (ConfigError, QueryError) as exc:
        raise ConfigError(f"recipe {recipe.name}: idm.optimal_from.rule: {exc}") from None
    return [r for r in idm if r.id in chosen], [r for r in idm if r.id not in chosen]


def resolve(recipe: Recipe, store: Store) -> ResolvedData:
    """Check ``recipe`` against ``store``; return the episode ids feeding each model."""
    name = recipe.name
    specs = store.stream_specs
    if recipe.split and not any(recipe.split in r.splits for r in store.episodes()):
        raise ConfigError(f"recipe {name}: split: the store has no split '{recipe.split}' "
                          f"(make one with 'ldp-data split')")
    if recipe.data.image_key is not None:
        if recipe.data.image_key not in specs:
            raise ConfigError(f"recipe {name}: data.image_key: the store has no stream '{recipe.data.image_key}' "
                              f"(it has {', '.join(s for s in specs if specs[s].kind == 'image') or 'no images'}; "
                              "null makes a state-space recipe)")
        img = specs[recipe.data.image_key]
        if img.kind != "image":
            raise ConfigError(f"recipe {name}: data.image_key: '{recipe.data.image_key}' is not an image stream")
        if img.shape[0] != recipe.data.image_size or img.shape[1] != recipe.data.image_size:
            raise ConfigError(f"recipe {name}: data.image_size: {recipe.data.image_size}, but the store's "
                              f"{recipe.data.image_key} is {img.shape[0]}x{img.shape[1]} (re-ingest with --image-size)")
    elif not recipe.data.proprio_keys:
        raise ConfigError(f"recipe {name}: data: a state-space recipe (image_key null) needs proprio_keys")
    for k in recipe.data.proprio_keys:
        if k not in specs:
            raise ConfigError(f"recipe {name}: data.proprio_keys: the store has no stream '{k}'")
        if specs[k].kind == "image":
            raise ConfigError(f"recipe {name}: data.proprio_keys: '{k}' is an image stream, not a low-dim one")
    if "action" not in specs:
        raise ConfigError(f"recipe {name}: the store has no action stream: nothing can train the IDM")

    vae = _select(store, recipe, recipe.vae, "vae") if recipe.data.image_key is not None else []  # state: no VAE
    planner_sel = recipe.planner
    if planner_sel.include_suboptimal:
        planner_sel = planner_sel.model_copy(update={"where": ""})
    planner = _select(store, recipe, planner_sel, "planner")
    if not planner_sel.include_suboptimal:
        bad = [r.id for r in planner if r.optimal is not True]
        if bad:
            raise ConfigError(f"recipe {name}: planner.where selects {len(bad)} non-optimal episodes "
                              f"(e.g. {bad[0]}); set planner.include_suboptimal to plan on them")
    idm = [r for r in _select(store, recipe, recipe.idm, "idm") if r.has_actions]
    if recipe.idm.optimal_from is not None:
        idm_opt, idm_sub = _labels_from_score(store, recipe, idm)
    else:
        idm_opt = [r for r in idm if r.optimal is True]
        idm_sub = [r for r in idm if r.optimal is not True]
    val = ([r for r in store.episodes() if recipe.split and r.splits.get(recipe.split) in recipe.val_parts]
           if recipe.split else [])
    roles = (("planner", planner),) if recipe.data.image_key is None else (("vae", vae), ("planner", planner))
    for label_, recs in roles:
        if not recs:
            raise ConfigError(f"recipe {name}: {label_}: the selection is empty "
                              f"(where '{getattr(recipe, label_).where}', parts {getattr(recipe, label_).parts})")
    frac = recipe.idm.optimal_fraction
    if frac > 0 and not idm_opt:
        raise ConfigError(f"recipe {name}: idm: optimal_fraction {frac} but the selection has no optimal "
                          "episodes with actions")
    if frac < 1 and not idm_sub:
        raise ConfigError(f"recipe {name}: idm.optimal_fraction: {frac} asks for suboptimal transitions, but "
                          "the IDM selection has no suboptimal episodes with actions (use 1.0 for expert-only)")
    window = recipe.horizons.window
    longest = max(r.length for r in planner)
    if longest < window and recipe.method == "ldp":
        raise ConfigError(f"recipe {name}: horizons.window: {window} is longer than every planner episode "
                          f"(longest {longest} steps)")
    return ResolvedData(vae=[r.id for r in vae], planner=[r.id for r in planner],
                        idm_optimal=[r.id for r in idm_opt], idm_suboptimal=[r.id for r in idm_sub],
                        val=[r.id for r in val])
