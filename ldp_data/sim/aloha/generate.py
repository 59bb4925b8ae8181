"""Generate ALOHA sim transfer-cube episodes with the scripted policy, in two phases.

1. **End-effector rollout** (EE scene, mocap-driven arms): the waypoint policy runs open-loop
   for ``horizon`` steps. The joint trajectory it produces is recorded: the 14-d qpos at every
   step, with the two gripper entries replaced by the *commanded* (normalised) finger positions.
2. **Joint replay** (joint scene, position actuators): the same cube pose is set, and the recorded
   trajectory is sent as joint commands; observations (qpos, qvel, camera frames) and rewards
   come from this replay. ``action[t]`` is the command sent after observing step ``t``
   (``action[0]`` is the start pose), as in ACT's recorder.

Success is the replay's maximum reward reaching 4 (the left hand holds the cube off the table).
Nothing is rendered in phase 1, and phase 2 renders only the requested cameras at the requested
size (64×64 by default): rendering is most of the cost on a CPU (about 20-40 ms per 64×64 frame
with software EGL), physics alone runs at several hundred steps per second.

Noise options (all default 0) make failures on purpose: a wrong belief about the cube position,
jitter on the end-effector targets, and noise on the executed joint commands (which is what the
``action`` stream then records, so ``(obs_t, action_t, obs_t+1)`` stays consistent).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from ldp_data.episode import Episode, StreamInfo
from ldp_data.errors import ConfigError, SimError
from ldp_data.sim.aloha.policy import TransferCubePolicy
from ldp_data.sim.aloha.scene import (
    CAMERAS,
    EE_SCENE,
    JOINT_NAMES,
    JOINT_SCENE,
    RATE_HZ,
    AlohaScene,
)
from ldp_data.sources.aloha import UNITS

TASK = "aloha_cube"
MAX_REWARD = 4
BOX_X_RANGE = (0.0, 0.2)
BOX_Y_RANGE = (0.4, 0.6)
BOX_Z = 0.05
GENERATOR_NAME = "ldp-data aloha-transfer-cube"


class NoiseConfig(BaseModel):
    """Perturbations that make the scripted policy fail some of the time (all off by default)."""

    model_config = ConfigDict(extra="forbid")

    box_xy_std: float = Field(
        0.0, ge=0.0, le=0.1, description="std (m) of the error in the cube x/y the policy believes"
    )
    ee_xyz: float = Field(
        0.0, ge=0.0, le=0.1, description="half-width (m) of uniform per-step jitter on the EE targets"
    )
    action_std: float = Field(
        0.0,
        ge=0.0,
        le=0.5,
        description="std of Gaussian noise on the executed joint commands (rad; grippers in normalised units)",
    )

    @property
    def any(self) -> bool:
        return self.box_xy_std > 0 or self.ee_xyz > 0 or self.action_std > 0

    @classmethod
    def parse(cls, text: str | None) -> NoiseConfig:
        """``"box_xy_std=0.03,action_std=0.05"`` (or empty) -> NoiseConfig."""
        if not text:
            return cls()
        values: dict[str, float] = {}
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            key, sep, val = part.partition("=")
            key = key.strip().replace("-", "_")
            if not sep or key not in cls.model_fields:
                raise ConfigError(f"--noise: '{part}' is not NAME=VALUE with NAME one of {', '.join(cls.model_fields)}")
            try:
                values[key] = float(val)
            except ValueError:
                raise ConfigError(f"--noise: {key}: '{val}' is not a number") from None
        try:
            return cls(**values)
        except Exception as exc:  # pydantic ValidationError: keep one line
            msg = str(exc).splitlines()
            raise ConfigError(
                f"--noise: {msg[1].strip() if len(msg) > 1 else msg[0]}: {msg[2].strip() if len(msg) > 2 else ''}"
            ) from None


class GeneratorConfig(BaseModel):
    """What to generate: how many episodes, from which seed, with which cameras and noise."""

    model_config = ConfigDict(extra="forbid")

    episodes: int = Field(1, ge=1)
    seed: int = 0
    cameras: list[str] = Field(default_factory=lambda: ["right_wrist"])
    image_height: int = Field(64, ge=8, le=1080)
    image_width: int = Field(64, ge=8, le=1920)
    horizon: int = Field(400, ge=1, le=2000)
    noise: NoiseConfig = Field(default_factory=NoiseConfig)

    @field_validator("cameras")
    @classmethod
    def _known_cameras(cls, v: list[str]) -> list[str]:
        bad = [c for c in v if c not in CAMERAS]
        if bad:
            raise ValueError(f"unknown camera(s) {bad}; the ALOHA scene has {list(CAMERAS)}")
        if len(set(v)) != len(v):
            raise ValueError(f"camera listed twice in {v}")
        return v


@dataclass
class GeneratedEpisode:
    """One generated episode: arrays in ACT's layout plus what the simulator knows."""

    index: int
    seed: list[int]
    qpos: np.ndarray  # (T, 14) float32
    qvel: np.ndarray  # (T, 14) float32
    action: np.ndarray  # (T, 14) float32
    reward: np.ndarray  # (T,) float32: reward level after executing action t
    images: dict[str, np.ndarray]  # cam -> (T, H, W, 3) uint8
    box_pose: np.ndarray  # (7,) initial cube pose (xyz, quat wxyz)
    ee_max_reward: int  # max reward reached in the EE rollout (phase 1)
    noise: NoiseConfig
    seconds: float = 0.0
    attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.qpos.shape[0])

    @property
    def max_reward(self) -> int:
        return int(self.reward.max()) if self.reward.size else 0

    @property
    def success(self) -> bool:
        return self.max_reward >= MAX_REWARD

    def file_attrs(self) -> dict[str, Any]:
        """Root attributes written to the ACT file (``sim`` plus what ACT files lack)."""
        return {
            "sim": True,
            "task": TASK,
            "generator": GENERATOR_NAME,
            "seed": json.dumps(self.seed),
            "box_pose": self.box_pose.astype(np.float64),
            "success": bool(self.success),
            "max_reward": int(self.max_reward),
            "ee_max_reward": int(self.ee_max_reward),
            "noise": self.noise.model_dump_json(),
        }

    def to_episode(self, source_uri: str = "sim:aloha-transfer-cube") -> Episode:
        """The episode as the store takes it (the same streams ingesting its ACT file gives)."""
        streams: dict[str, np.ndarray] = {}
        info: dict[str, StreamInfo] = {}
        for cam, frames in self.images.items():
            streams[f"obs/{cam}_image"] = frames
            info[f"obs/{cam}_image"] = StreamInfo(rate_hz=RATE_HZ, source=f"render:{cam}")
        streams["obs/qpos"] = self.qpos
        streams["obs/qvel"] = self.qvel
        streams["action"] = self.action
        streams["reward"] = self.reward
        for name in ("obs/qpos", "obs/qvel", "action"):
            info[name] = StreamInfo(
                names=list(JOINT_NAMES), units=UNITS[name], rate_hz=RATE_HZ, source="sim:joint-replay"
            )
        info["reward"] = StreamInfo(rate_hz=RATE_HZ, units="level 0-4", source="sim:contacts")
        return Episode(
            streams=streams,
            source_kind="aloha-sim",
            source_uri=source_uri,
            source_key=f"episode_{self.index}",
            task=TASK,
            optimal=self.success,
            success=self.success,
            tags=["scripted"] + (["noisy"] if self.noise.any else []),
            attrs={
                "generator": GENERATOR_NAME,
                "seed": self.seed,
                "box_pose": [float(x) for x in self.box_pose],
                "max_reward": self.max_reward,
                "ee_max_reward": self.ee_max_reward,
                "noise": self.noise.model_dump(),
            },
            stream_info=info,
        )


def sample_box_pose(rng: np.random.Generator) -> np.ndarray:
    """Cube pose: x ~ U[0, 0.2], y ~ U[0.4, 0.6], z = 0.05, upright."""
    x = rng.uniform(*BOX_X_RANGE)
    y = rng.uniform(*BOX_Y_RANGE)
    return np.array([x, y, BOX_Z, 1.0, 0.0, 0.0, 0.0])


class TransferCubeGenerator:
    """Holds the two scenes (and their renderers) across episodes; use as a context manager."""

    def __init__(self, config: GeneratorConfig) -> None:
        self.config = config
        self.ee = AlohaScene(EE_SCENE)
        self.joint = AlohaScene(JOINT_SCENE)

    def __enter__(self) -> TransferCubeGenerator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.ee.close()
        self.joint.close()

    def episode(self, index: int) -> GeneratedEpisode:
        """Generate episode ``index`` (deterministic in ``(config.seed, index)``)."""
        cfg = self.config
        seed = [int(cfg.seed), int(index)]
        ss = np.random.SeedSequence(seed)
        box_rng, noise_rng = (np.random.default_rng(s) for s in ss.spawn(2))
        box_pose = sample_box_pose(box_rng)
        t0 = time.perf_counter()
        traj, ee_max = self._ee_rollout(box_pose, noise_rng)
        if cfg.noise.action_std > 0:
            traj = traj + noise_rng.normal(0.0, cfg.noise.action_std, size=traj.shape)
        out = self._replay(box_pose, traj)
        out.index = index
        out.seed = seed
        out.ee_max_reward = ee_max
        out.seconds = time.perf_counter() - t0
        return out

    def _ee_rollout(self, box_pose: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        cfg = self.config
        scene = self.ee
        scene.reset(box_pose)
        believed = box_pose[:3].copy()
        if cfg.noise.box_xy_std > 0:
            believed[:2] += rng.normal(0.0, cfg.noise.box_xy_std, size=2)
        policy = TransferCubePolicy(believed)
        traj = np.empty((cfg.horizon, 14))
        max_reward = 0
        for t in range(cfg.horizon):
            q = scene.qpos14()
            q[6], q[13] = scene.commanded_grippers()
            traj[t] = q
            left, right = policy(t)
            if cfg.noise.ee_xyz > 0:
                left[:3] += rng.uniform(-cfg.noise.ee_xyz, cfg.noise.ee_xyz, size=3)
                right[:3] += rng.uniform(-cfg.noise.ee_xyz, cfg.noise.ee_xyz, size=3)
            scene.set_ee_command(left, right)
            scene.step()
            max_reward = max(max_reward, scene.reward())
        if not np.isfinite(traj).all():
            raise SimError("EE rollout diverged (non-finite joint positions)")
        return traj, max_reward

    def _replay(self, box_pose: np.ndarray, traj: np.ndarray) -> GeneratedEpisode:
        cfg = self.config
        scene = self.joint
        scene.reset(box_pose)
        T = traj.shape[0]
        h, w = cfg.image_height, cfg.image_width
        qpos = np.empty((T, 14), np.float32)
        qvel = np.empty((T, 14), np.float32)
        reward = np.empty((T,), np.float32)
        images = {c: np.empty((T, h, w, 3), np.uint8) for c in cfg.cameras}
        for t in range(T):
            qpos[t] = scene.qpos14()
            qvel[t] = scene.qvel14()
            for c in cfg.cameras:
                images[c][t] = scene.render(c, h, w)
            scene.set_joint_command(traj[t])
            scene.step()
            reward[t] = scene.reward()
        if not (np.isfinite(qpos).all() and np.isfinite(qvel).all()):
            raise SimError("joint replay diverged (non-finite state)")
        return GeneratedEpisode(
            index=-1,
            seed=[],
            qpos=qpos,
            qvel=qvel,
            action=traj.astype(np.float32),
            reward=reward,
            images=images,
            box_pose=box_pose,
            ee_max_reward=0,
            noise=cfg.noise,
        )


def generate_episodes(config: GeneratorConfig, start: int = 0) -> Iterator[GeneratedEpisode]:
    """Yield episodes ``start .. start + config.episodes - 1``."""
    with TransferCubeGenerator(config) as gen:
        for i in range(start, start + config.episodes):
            yield gen.episode(i)


def write_act_episode(path: str | Path, ep: GeneratedEpisode) -> Path:
    """Write one episode as an ACT sim file (``episode_N.hdf5``); returns the path.

    Layout: ``attrs sim=True``; ``/observations/qpos``, ``/observations/qvel`` (T, 14) float32;
    ``/observations/images/<cam>`` (T, H, W, 3) uint8 chunked per frame; ``/action`` (T, 14)
    float32. Extras ACT files lack, which readers may ignore: ``/reward`` (T,) and root attrs
    ``task``, ``success``, ``max_reward``, ``seed``, ``box_pose``, ``noise``, ``generator``.
    The file is written to a temporary name and renamed, so a crash leaves no partial file.
    """
    import h5py

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w", rdcc_nbytes=2 * 1024**2) as f:
        for k, v in ep.file_attrs().items():
            f.attrs[k] = v
        obs = f.create_group("observations")
        img = obs.create_group("images")
        for cam, frames in ep.images.items():
            img.create_dataset(cam, data=frames, chunks=(1, *frames.shape[1:]))
        obs.create_dataset("qpos", data=ep.qpos)
        obs.create_dataset("qvel", data=ep.qvel)
        f.create_dataset("action", data=ep.action)
        f.create_dataset("reward", data=ep.reward)
    tmp.replace(path)
    return path


_WORKER: TransferCubeGenerator | None = None


def _worker_init(config: GeneratorConfig) -> None:
    global _WORKER
    _WORKER = TransferCubeGenerator(config)


def _worker_episode(index: int) -> GeneratedEpisode:
    assert _WORKER is not None
    return _WORKER.episode(index)


def _episodes(config: GeneratorConfig, indices: range, workers: int) -> Iterator[GeneratedEpisode]:
    """Episodes in index order, from this process or a pool of ``workers`` processes."""
    if workers <= 1 or len(indices) <= 1:
        with TransferCubeGenerator(config) as gen:
            for i in indices:
                yield gen.episode(i)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")  # a fresh interpreter per worker: no inherited GL state
    with ProcessPoolExecutor(min(workers, len(indices)), mp_context=ctx, initializer=_worker_init,
                             initargs=(config,)) as pool:  # fmt: skip
        yield from pool.map(_worker_episode, indices)


@dataclass
class GenerationSummary:
    """What a generation run made: per-episode success, where the episodes went, and speed."""

    episodes: int = 0
    successes: int = 0
    kept: int = 0
    steps: int = 0
    seconds: float = 0.0
    files: list[str] = field(default_factory=list)
    added_ids: list[int] = field(default_factory=list)
    duplicates: int = 0
    per_episode: list[dict[str, Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "successes": self.successes,
            "success_rate": self.successes / self.episodes if self.episodes else 0.0,
            "kept": self.kept,
            "steps": self.steps,
            "seconds": round(self.seconds, 2),
            "steps_per_s": round(self.steps / self.seconds, 1) if self.seconds > 0 else None,
            "files": self.files,
            "added_ids": self.added_ids,
            "duplicates": self.duplicates,
            "per_episode": self.per_episode,
        }


def run_generation(
    config: GeneratorConfig,
    *,
    out_dir: str | Path | None = None,
    store: Any = None,
    start: int = 0,
    drop_failures: bool = False,
    workers: int = 1,
    on_episode: Callable[[GeneratedEpisode], None] | None = None,
) -> GenerationSummary:
    """Generate episodes ``start ..`` into ACT files under ``out_dir`` and/or a writable ``store``.

    Existing ``episode_<i>.hdf5`` files are refused before anything runs. Store appends happen
    inside one provenance operation; if anything fails, every episode this run appended is
    rolled back (files already written stay: each is complete). ``workers > 1`` simulates in that
    many processes (each with its own scenes and renderer); results are handled in index order
    and are identical to a single-process run.
    """
    if workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers}")
    if out_dir is None and store is None:
        raise ConfigError("give an output directory, a store, or both")
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        clash = [out / f"episode_{i}.hdf5" for i in range(start, start + config.episodes)]
        clash = [p for p in clash if p.exists()]
        if clash:
            raise ConfigError(f"{clash[0]}: already exists; choose another output directory or start index")
    summary = GenerationSummary()
    t0 = time.perf_counter()

    def produce() -> None:
        for ep in _episodes(config, range(start, start + config.episodes), workers):
            i = ep.index
            summary.episodes += 1
            summary.successes += int(ep.success)
            summary.steps += ep.length
            summary.per_episode.append(
                {"index": i, "success": ep.success, "max_reward": ep.max_reward, "seconds": round(ep.seconds, 3)}
            )
            if not (drop_failures and not ep.success):
                summary.kept += 1
                if out is not None:
                    summary.files.append(str(write_act_episode(out / f"episode_{i}.hdf5", ep)))
                if store is not None:
                    res = store.append_episode(ep.to_episode())
                    if res.duplicate:
                        summary.duplicates += 1
                    else:
                        summary.added_ids.append(int(res.id))
            if on_episode is not None:
                on_episode(ep)

    if store is None:
        produce()
    else:
        before = store.snapshot()
        args = {"config": config.model_dump(), "start": start, "out": str(out) if out else None,
                "drop_failures": drop_failures}  # fmt: skip
        with store.operation(f"generate {GENERATOR_NAME.split()[-1]}", args) as op:
            try:
                produce()
            except BaseException:
                store.rollback(before)
                raise
            op.summary.update({k: getattr(summary, k) for k in ("episodes", "successes", "kept", "steps")})
    summary.seconds = time.perf_counter() - t0
    return summary
