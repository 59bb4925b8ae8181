"""One training loop for every model (nanoGPT order), driven by ``compute_loss(batch)``.

Each iteration: set the learning rate (linear warm-up then cosine decay, as optax's
``warmup_cosine_decay_schedule``), evaluate / checkpoint on their intervals, then forward,
backward and step, then log a row to ``train_log.csv``.

* Any model with ``compute_loss(batch) -> (loss, metrics)`` trains; batches come from any
  iterable (tensors, numpy arrays and nested dicts of them are moved to the device), or from a
  callable ``start_step -> iterable`` so that a resumed run continues the data stream.
* Checkpoints (``latest.pt``, plus ``step_XXXXXXX.pt`` when ``keep_checkpoints``) hold the
  model, optimiser, scheduler and EMA state, the step, the train config and the model config.
  ``resume=True`` picks up ``latest.pt`` in ``out_dir`` and continues with the same step
  count, optimiser state and per-step RNG seeds, so 10 + 10 steps equal 20 straight.
* If ``torch.distributed`` is initialised (``torchrun``; gloo on CPU, nccl on GPU) the model is
  wrapped in DDP; only rank 0 evaluates, logs and writes checkpoints.
* EMA of the weights is optional (LDP uses none; Diffusion Policy samples with EMA weights):
  a fixed ``ema_decay`` or DP's warm-up ``1 - (1 + step) ** -ema_power`` capped at ``ema_max``.
"""

from __future__ import annotations

import copy
import csv
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
from pydantic import BaseModel, ConfigDict, Field

from ldp_data.errors import ConfigError

Batches = Iterable[Any] | Callable[[int], Iterable[Any]]


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    out_dir: str
    max_steps: int = Field(500_000, ge=1)
    lr: float = Field(1e-4, gt=0)
    """Peak learning rate after warm-up."""
    init_lr: float = Field(1e-6, ge=0)
    """Learning rate at step 0 (the warm-up starts here)."""
    min_lr: float = Field(1e-6, ge=0)
    """Learning rate at the end of the cosine decay."""
    warmup_steps: int = Field(1000, ge=0)
    decay_steps: int | None = None
    """Length of warm-up + decay (optax's ``decay_steps``); None: ``max_steps``. Set it when
    you mean to extend a run, so that the schedule does not depend on where you stopped."""
    optimizer: str = Field("adam", pattern="^(adam|adamw)$")
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.0
    grad_clip: float | None = None
    """Global norm clip; None (as the original LDP, whose grad_clip: 100 is never applied)."""
    ema_decay: float | None = None
    ema_power: float | None = None
    ema_max: float = 0.9999
    log_every: int = Field(10, ge=1)
    eval_every: int = Field(10_000, ge=0)
    eval_steps: int = Field(10, ge=1)
    checkpoint_every: int = Field(100_000, ge=0)
    keep_checkpoints: bool = True
    device: str = "auto"
    seed: int = 1
    resume: bool = True
    find_unused_parameters: bool = False


def lr_at(step: int, c: TrainConfig) -> float:
    """Warm-up from ``init_lr`` to ``lr`` over ``warmup_steps``, cosine down to ``min_lr``."""
    decay = c.decay_steps or c.max_steps
    if step < c.warmup_steps:
        return c.init_lr + (c.lr - c.init_lr) * step / c.warmup_steps
    span = max(decay - c.warmup_steps, 1)
    frac = min((step - c.warmup_steps) / span, 1.0)
    return c.min_lr + (c.lr - c.min_lr) * 0.5 * (1 + math.cos(math.pi * frac))


class EMA:
    """Exponential moving average of a model's parameters (and a copy of its buffers)."""

    def __init__(self, model: nn.Module, c: TrainConfig) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.fixed, self.power, self.max = c.ema_decay, c.ema_power, c.ema_max

    def decay(self, step: int) -> float:
        if self.fixed is not None:
            return self.fixed
        return min(max(1 - (1 + step) ** -float(self.power or 0.75), 0.0), self.max)

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        d = self.decay(step)
        for e, p in zip(self.model.parameters(), model.parameters(), strict=True):
            e.lerp_(p.detach(), 1 - d)
        for e, b in zip(self.model.buffers(), model.buffers(), strict=True):
            e.copy_(b)


class _LossForward(nn.Module):
    """Routes ``forward`` to ``compute_loss`` so DDP's gradient hooks see the call."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        return self.inner.compute_loss(batch)


@dataclass
class TrainResult:
    step: int
    start_step: int
    losses: list[float] = field(default_factory=list)
    """Training loss of every step run by this call (rank 0)."""
    last_eval: dict[str, float] | None = None
    checkpoint: Path | None = None


class CsvLog:
    """Append rows to a CSV whose header grows when new keys appear."""

    def __init__(self, path: Path, truncate_after: int | None) -> None:
        self.path = path
        self.rows: list[dict[str, Any]] = []
        if path.exists():
            with path.open(newline="") as f:
                self.rows = [r for r in csv.DictReader(f) if truncate_after is None or int(r["step"]) <= truncate_after]
            self._rewrite()

    def _header(self) -> list[str]:
        keys: list[str] = []
        for r in self.rows:
            keys += [k for k in r if k not in keys]
        return keys

    def _rewrite(self) -> None:
        with self.path.open("w", newline="") as f:
            w = csv.DictWriter(f, self._header())
            w.writeheader()
            w.writerows(self.rows)

    def write(self, row: dict[str, Any]) -> None:
        new_key = any(k not in self._header() for k in row)
        self.rows.append(row)
        if new_key or not self.path.exists():
            self._rewrite()
            return
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, self._header()).writerow(row)


def to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, np.ndarray):
        return torch.from_numpy(batch).to(device)
    if isinstance(batch, Mapping):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


def pick_device(name: str) -> torch.device:
    if name != "auto":
        return torch.device(name)
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", 0))
        return torch.device("cuda", local)
    return torch.device("cpu")


def _model_config(model: nn.Module) -> dict[str, Any] | None:
    cfg = getattr(model, "config", None)
    return cfg.model_dump() if isinstance(cfg, BaseModel) else None


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`train` (model, optimizer, scheduler, ema, step, ...)."""
    return torch.load(path, map_location=map_location, weights_only=False)


def train(
    model: nn.Module,
    batches: Batches,
    config: TrainConfig,
    *,
    eval_batches: Iterable[Any] | Callable[[], Iterable[Any]] | None = None,
) -> TrainResult:
    """Train ``model`` until ``config.max_steps``; see the module docstring."""
    c = config
    if not hasattr(model, "compute_loss"):
        raise ConfigError(f"train: {type(model).__name__} has no compute_loss(batch) method")
    ddp = dist.is_available() and dist.is_initialized()
    rank = dist.get_rank() if ddp else 0
    master = rank == 0
    device = pick_device(c.device)
    out = Path(c.out_dir)
    if master:
        out.mkdir(parents=True, exist_ok=True)

    model.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    opt_cls = torch.optim.AdamW if c.optimizer == "adamw" else torch.optim.Adam
    optimizer = opt_cls(params, lr=c.lr, betas=c.betas, eps=c.eps, weight_decay=c.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_at(s, c) / c.lr)
    ema = EMA(model, c) if (c.ema_decay is not None or c.ema_power is not None) else None

    step = 0
    latest = out / "latest.pt"
    if c.resume and latest.exists():
        ck = load_checkpoint(latest, device)
        model.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        scheduler.load_state_dict(ck["scheduler"])
        if ema is not None and ck.get("ema") is not None:
            ema.model.load_state_dict(ck["ema"])
        step = int(ck["step"])
    start_step = step
    result = TrainResult(step=step, start_step=start_step)

    fwd: nn.Module = _LossForward(model)
    if ddp:
        from torch.nn.parallel import DistributedDataParallel as DDP

        fwd = DDP(
            fwd,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=c.find_unused_parameters,
        )
    train_log = CsvLog(out / "train_log.csv", start_step) if master else None
    eval_log = CsvLog(out / "eval_log.csv", start_step) if master else None

    def save() -> Path:
        ck = {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "ema": ema.model.state_dict() if ema is not None else None,
            "step": step,
            "config": c.model_dump(),
            "model_class": f"{type(model).__module__}.{type(model).__qualname__}",
            "model_config": _model_config(model),
        }
        tmp = out / "latest.pt.tmp"
        torch.save(ck, tmp)
        os.replace(tmp, latest)
        if c.keep_checkpoints:
            torch.save(ck, out / f"step_{step:07d}.pt")
        return latest

    def evaluate() -> dict[str, float]:
        assert eval_batches is not None
        src = eval_batches() if callable(eval_batches) else eval_batches
        totals: dict[str, float] = {}
        n = 0
        model.eval()
        torch.manual_seed(c.seed + 7)  # the same diffusion noise at every evaluation
        with torch.no_grad():
            for b in islice(iter(src), c.eval_steps):
                loss, metrics = model.compute_loss(to_device(b, device))
                for k, v in {"eval_loss": loss.item(), **{f"eval_{k}": v for k, v in metrics.items()}}.items():
                    totals[k] = totals.get(k, 0.0) + float(v)
                n += 1
                if ema is not None:
                    el, _ = ema.model.compute_loss(to_device(b, device))
                    totals["eval_loss_ema"] = totals.get("eval_loss_ema", 0.0) + el.item()
        model.train()
        return {k: v / max(n, 1) for k, v in totals.items()}

    def eval_and_save(force_save: bool) -> None:
        if not master:
            return
        if eval_batches is not None and c.eval_every and (step % c.eval_every == 0 or force_save):
            result.last_eval = evaluate()
            eval_log.write({"step": step, **result.last_eval})  # type: ignore[union-attr]
        if force_save or (c.checkpoint_every and step % c.checkpoint_every == 0 and step > start_step):
            result.checkpoint = save()

    data: Iterator[Any] = iter(batches(step) if callable(batches) else batches)
    model.train()
    t_last = time.perf_counter()
    while step < c.max_steps:
        # 1. learning rate for this step (LambdaLR already holds it; mirrored for the log)
        lr = optimizer.param_groups[0]["lr"]
        # 2. evaluate / checkpoint on their intervals
        if step > start_step or step == 0:
            eval_and_save(force_save=False)
        # 3. forward, backward, step
        try:
            batch = to_device(next(data), device)
        except StopIteration:
            raise ConfigError(f"train: the batch iterable ran out at step {step}") from None
        torch.manual_seed(c.seed * 1_000_003 + step * 64 + rank)  # resumable per-step RNG
        loss, metrics = fwd(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if c.grad_clip is not None:
            metrics = {**metrics, "grad_norm": float(nn.utils.clip_grad_norm_(params, c.grad_clip))}
        optimizer.step()
        scheduler.step()
        step += 1
        if ema is not None:
            ema.update(model, step)
        # 4. log
        loss_value = loss.item()
        result.losses.append(loss_value)
        if master and (step % c.log_every == 0 or step == c.max_steps):
            now = time.perf_counter()
            n_since = step % c.log_every or c.log_every
            train_log.write(
                {  # type: ignore[union-attr]
                    "step": step,
                    "lr": lr,
                    "loss": loss_value,
                    **metrics,
                    "step_time_s": (now - t_last) / n_since,
                }
            )
            t_last = now
    if step > start_step or not latest.exists():
        eval_and_save(force_save=True)
    if ddp:
        dist.barrier()
    result.step = step
    return result
