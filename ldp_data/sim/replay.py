"""Render observations for state-only files by replaying their simulator states.

Inputs are robomimic HDF5 files (``data.attrs['env_args']``, per-demo ``states`` and
``model_file`` XML) and raw robosuite demo files (``env`` / ``env_info`` attrs, 1-based
``demo_1``, ``model_file`` a file *name* found next to the HDF5 or in its ``models/`` folder).

Per demo, following robomimic's ``dataset_states_to_obs.py`` (formats.md §1.8):

1. build the env from the file's metadata (once per worker) and, when the stored model loads in
   this robosuite, load it; otherwise keep the env's own model (recorded in the episode's attrs);
2. for every recorded state: set it (no physics step), render the cameras, read the low-dim obs,
   the task success and the reward of that state;
3. step the last action once from the last state to get the final observation, which becomes a
   terminal row (no action after it) — what robomimic stores as ``next_obs[-1]``.

Rows are ``N + 1`` for ``N`` recorded states: ``action[t]`` is the recorded action taken from
row ``t``; ``reward[t]`` / ``done[t]`` are robomimic's (reward of the state after the action;
done when that state succeeds or the demo ends); the terminal row has NaN action and reward,
done True. ``success[t]`` is ``env._check_success()`` at row ``t``'s state.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ldp_data.episode import Episode, StreamInfo
from ldp_data.errors import SimError, SourceError
from ldp_data.sim.env import (
    DEFAULT_LOW_DIM_KEYS,
    EnvSpec,
    SimEnv,
    env_spec_from_robomimic,
    env_spec_from_robosuite,
)

SOURCE_KIND = "robosuite-render"

# robosuite env name -> ldp_data.tasks name
TASK_NAMES = {"Lift": "lift", "PickPlaceCan": "can", "NutAssemblySquare": "square"}


def task_name(env_name: str) -> str:
    return TASK_NAMES.get(env_name, env_name)


@dataclass
class RenderOptions:
    cameras: list[str] = field(default_factory=lambda: ["agentview"])
    image_size: tuple[int, int] = (64, 64)
    obs_keys: Sequence[str] = DEFAULT_LOW_DIM_KEYS
    optimal: bool | None = True  # human demos are expert data
    model: str = "auto"  # auto | stored | default: which MJCF model to replay in
    max_demos: int | None = None  # render only the first N demos of each file
    tags: Sequence[str] = ()
    strict_replay: bool = False  # a replay whose success disagrees with the file's record is an error


@dataclass
class DemoJob:
    """One demo to render: everything a worker process needs (picklable)."""

    file: str
    demo: str
    spec: EnvSpec
    model_xml: str | None
    model_note: str
    file_format: str  # "robomimic" | "robosuite-raw"
    demo_attrs: dict[str, Any]
    recorded_success: bool | None = None  # what the file records (success attr, dones, rewards)
    recorded_from: str = ""


# -- reading state files -----------------------------------------------------------------------


def _text(value: Any) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    return str(value)


def _resolve_model_file(file: Path, name: str) -> Path | None:
    """A ``model_file`` file name: next to the HDF5, in ``models/``, or ``models/<prefix>_<name>``."""
    base = Path(name).name
    candidates = [file.parent / base, file.parent / "models" / base]
    stem = file.stem
    for suffix in ("_demo", "-demo", "_demos"):
        if stem.endswith(suffix):
            candidates.append(file.parent / "models" / f"{stem[: -len(suffix)]}_{base}")
    candidates.append(file.parent / "models" / f"{stem}_{base}")
    for c in candidates:
        if c.is_file():
            return c
    return None


def read_state_file(path: str | Path, opts: RenderOptions) -> list[DemoJob]:
    """Parse a state file's metadata into one :class:`DemoJob` per demo (no rendering)."""
    import h5py

    from ldp_data.sources.robomimic import demo_keys_sorted

    p = Path(path)
    file = str(p.resolve()) if p.exists() else str(p)
    if not p.is_file():
        raise SourceError(str(p), "no such file")
    if not h5py.is_hdf5(str(p)):
        raise SourceError(str(p), "not an HDF5 file")
    with h5py.File(str(p), "r") as f:
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise SourceError(str(p), "no 'data' group: not a robomimic or robosuite demo file")
        data = f["data"]
        attrs = data.attrs
        if "env_args" in attrs:
            fmt = "robomimic"
            spec = env_spec_from_robomimic(str(p), _text(attrs["env_args"]), opts.cameras, opts.image_size)
        elif "env_info" in attrs:
            fmt = "robosuite-raw"
            env = _text(attrs["env"]) if "env" in attrs else None
            spec = env_spec_from_robosuite(str(p), env, _text(attrs["env_info"]), opts.cameras, opts.image_size)
        else:
            raise SourceError(str(p), "data.attrs has neither env_args (robomimic) nor env_info (robosuite)")
        demos = demo_keys_sorted(list(data.keys()))
        if not demos:
            raise SourceError(str(p), "no data/demo_* groups")
        if opts.max_demos is not None:
            demos = demos[: opts.max_demos]
        jobs = []
        for demo in demos:
            g = data[demo]
            if "states" not in g:
                raise SimError(f"{p}: {demo}: states: missing (nothing to replay)")
            st = g["states"]
            if st.ndim != 2 or st.shape[0] == 0:
                raise SimError(f"{p}: {demo}: states: expected (N, D) with N > 0, got shape {st.shape}")
            if "actions" not in g:
                raise SimError(f"{p}: {demo}: actions: missing (needed for the final step)")
            if g["actions"].shape[0] != st.shape[0]:
                raise SimError(
                    f"{p}: {demo}: actions: {g['actions'].shape[0]} steps but states has {st.shape[0]}"
                )
            xml, note = None, "env default model (no model_file)"
            if "model_file" in g.attrs:
                mf = _text(g.attrs["model_file"])
                if mf.lstrip().startswith("<"):
                    xml, note = mf, "stored model_file XML"
                else:
                    found = _resolve_model_file(p, mf)
                    if found is None:
                        if opts.model == "stored":
                            raise SimError(
                                f"{p}: {demo}: model_file: '{mf}' not found next to the file or in models/"
                            )
                        note = f"env default model (model_file '{mf}' not found)"
                    else:
                        xml, note = found.read_text(), f"model_file {found.name}"
            demo_attrs = {}
            for k, v in g.attrs.items():
                if k == "model_file":
                    t = _text(v)
                    demo_attrs[k] = t if not t.lstrip().startswith("<") else f"<xml sha1 {_sha1(t)}>"
                elif isinstance(v, (bytes, str)):
                    demo_attrs[k] = _text(v)
                elif isinstance(v, np.generic):
                    demo_attrs[k] = v.item()
            recorded, recorded_from = _recorded_success(g)
            jobs.append(DemoJob(file, demo, spec, xml, note, fmt, demo_attrs, recorded, recorded_from))
    return jobs


def _recorded_success(g: Any) -> tuple[bool | None, str]:
    """The success a demo group records: its ``success`` attribute, else ``dones[-1]``, else
    ``max(rewards) >= 1``; ``(None, "")`` when it records none."""
    if "success" in g.attrs:
        try:
            return bool(np.asarray(g.attrs["success"]).item()), "success attribute"
        except (TypeError, ValueError):
            pass
    for name, how in (("dones", "last done"), ("rewards", "max reward")):
        if name in g and getattr(g[name], "size", 0):
            v = np.asarray(g[name][()])
            return (bool(v.reshape(-1)[-1]) if name == "dones" else bool(v.max() >= 1.0)), how
    return None, ""


def replay_check(job: DemoJob, replayed: bool, opts: RenderOptions) -> dict[str, Any] | None:
    """Compare the replayed success with what the file records (or, for demos stored as
    optimal with no record, the success a demo should end in); ``None`` when they agree."""
    expected, why = job.recorded_success, job.recorded_from
    if expected is None:
        if opts.optimal is not True:
            return None
        expected, why = True, "a demo stored as optimal should end in success"
    if replayed == expected:
        return None
    note = (f"{job.file}: {job.demo}: success: the replay {'succeeds' if replayed else 'never succeeds'} but "
            f"the file says {'success' if expected else 'failure'} ({why}); task progress may not be part of "
            "the simulator state")
    return {"replayed_success": replayed, "expected_success": expected, "expected_from": why, "note": note}


def _sha1(text: str) -> str:
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def _read_arrays(job: DemoJob) -> tuple[np.ndarray, np.ndarray]:
    import h5py

    with h5py.File(job.file, "r") as f:
        g = f["data"][job.demo]
        return np.asarray(g["states"][()], dtype=np.float64), np.asarray(g["actions"][()], dtype=np.float64)


# -- the per-worker env cache -------------------------------------------------------------------

_ENVS: dict[str, tuple[SimEnv, str]] = {}  # spec key -> (env, loaded model key)
_BAD_MODELS: dict[str, str] = {}  # xml sha -> why it does not load


def _spec_key(spec: EnvSpec) -> str:
    import json

    return json.dumps([spec.env_name, spec.env_kwargs, spec.cameras, list(spec.image_size)], sort_keys=True,
                      default=str)


def _env_for(job: DemoJob, model_mode: str) -> tuple[SimEnv, str]:
    """The cached env for a job's spec, with the job's model loaded when it can be."""
    key = _spec_key(job.spec)
    want = "default"
    note = job.model_note
    if job.model_xml is not None and model_mode != "default":
        sha = _sha1(job.model_xml)
        if sha in _BAD_MODELS:
            if model_mode == "stored":
                raise SimError(f"{job.file}: {job.demo}: model_file: does not load in this robosuite: {_BAD_MODELS[sha]}")
            note = f"env default model ({job.model_note} does not load here: {_BAD_MODELS[sha]})"
        else:
            want = sha
    elif job.model_xml is not None:
        note = f"env default model (--model default; file has {job.model_note})"
    cached = _ENVS.get(key)
    if cached is not None and cached[1] != want and cached[1] != "default":
        cached[0].close()  # a stored model is loaded; rebuild rather than guess how to undo it
        cached = None
    if cached is None:
        env = SimEnv(job.spec, seed=0)
        cached = (env, "default")
        _ENVS[key] = cached
    env = cached[0]
    if want != "default" and cached[1] != want:
        assert job.model_xml is not None
        problem = _model_problem(env, job.model_xml)
        if problem is None:
            try:
                env.load_model_xml(job.model_xml)
                _ENVS[key] = (env, want)
                return env, job.model_note
            except Exception as exc:  # the sim is gone after a failed reload: rebuild it
                problem = _one_line(exc)
                env.close()
                env = SimEnv(job.spec, seed=0)
                _ENVS[key] = (env, "default")
        _BAD_MODELS[want] = problem
        if model_mode == "stored":
            raise SimError(f"{job.file}: {job.demo}: model_file: does not load in this robosuite: {problem}")
        note = f"env default model ({job.model_note} does not load here: {problem})"
    elif want != "default":
        note = job.model_note
    return env, note


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]


def _model_problem(env: SimEnv, xml: str) -> str | None:
    """Why a stored MJCF does not compile here (e.g. meshes renamed since it was recorded)."""
    import mujoco

    try:
        mujoco.MjModel.from_xml_string(env.env.edit_model_xml(xml))
    except Exception as exc:
        return _one_line(exc)
    return None


def close_envs() -> None:
    for env, _ in _ENVS.values():
        env.close()
    _ENVS.clear()


# -- replay ------------------------------------------------------------------------------------


def render_demo(job: DemoJob, opts: RenderOptions) -> Episode:
    """Replay one demo's states and return it as an :class:`Episode`."""
    states, actions = _read_arrays(job)
    env, model_note = _env_for(job, opts.model)
    where = f"{job.file}: {job.demo}"
    if states.shape[1] != env.state_dim:
        raise SimError(
            f"{where}: states: dimension {states.shape[1]} does not fit the {job.spec.env_name} model"
            f" (its flattened MuJoCo state has {env.state_dim})"
        )
    if actions.shape[1] != env.action_dim:
        raise SimError(
            f"{where}: actions: dimension {actions.shape[1]} does not fit the {job.spec.env_name}"
            f" controller (expects {env.action_dim})"
        )
    n = states.shape[0]
    env.reset(seed=0)  # the same controller/robot state before every demo, whichever came before
    rows: list[dict[str, np.ndarray]] = []
    success = np.zeros(n + 1, dtype=bool)
    state_reward = np.zeros(n, dtype=np.float32)
    for t in range(n):
        env.set_state(states[t])
        rows.append(env.observe())
        success[t] = env.success()
        state_reward[t] = env.reward()
    # the observation after the last action: robomimic steps physics here, and only here
    env.set_state(states[-1])
    final_obs, final_reward, final_success = env.step(actions[-1])
    rows.append(final_obs)
    success[n] = final_success
    final_state = env.get_state()

    streams = _obs_streams(rows, opts, env, where)
    act = np.concatenate([actions.astype(np.float32), np.full((1, actions.shape[1]), np.nan, np.float32)])
    reward = np.empty(n + 1, dtype=np.float32)
    reward[: n - 1] = state_reward[1:]
    reward[n - 1] = final_reward
    reward[n] = np.nan
    done = np.zeros(n + 1, dtype=bool)
    done[:n] = success[1:]
    done[n - 1] = True
    done[n] = True
    streams["action"] = act
    streams["reward"] = reward
    streams["done"] = done
    streams["success"] = success
    streams["state"] = np.concatenate([states, final_state[None, :]])

    info = _stream_info(opts, job.spec)
    info["action"] = StreamInfo(source="actions", units="normalized",
                                names=["dx", "dy", "dz", "drx", "dry", "drz", "gripper"] if actions.shape[1] == 7 else None)
    info["state"] = StreamInfo(source="states", units="mujoco flattened state")
    check = replay_check(job, bool(success.any()), opts)
    if check and opts.strict_replay:
        raise SimError(check["note"] + " (--strict-replay)")
    attrs = {
        "env_args": job.spec.env_args(),
        "file_format": job.file_format,
        "model": model_note,
        "render": _render_attrs(opts),
        "versions": _versions(),
        "demo_attrs": job.demo_attrs,
        "dropped_env_kwargs": job.spec.dropped_kwargs,
        "rows": "N recorded states + 1 terminal row (the state after stepping the last action)",
    }
    if check:
        attrs["replay_check"] = check
    return Episode(
        streams=streams,
        source_kind=SOURCE_KIND,
        source_uri=job.file,
        source_key=f"data/{job.demo}",
        task=task_name(job.spec.env_name),
        optimal=None if check else opts.optimal,  # a replay that does not reproduce the demo: unknown
        success=None if check else bool(success.any()),
        tags=sorted(set(opts.tags)),
        attrs=attrs,
        stream_info=info,
        terminal_obs=True,
    )


def _obs_streams(rows: list[dict[str, np.ndarray]], opts: RenderOptions, env: SimEnv, where: str) -> dict[str, np.ndarray]:
    streams: dict[str, np.ndarray] = {}
    first = rows[0]
    for key in opts.obs_keys:
        if key not in first:
            lowdim = sorted(k for k, v in first.items() if not k.endswith("_image"))
            raise SimError(f"{where}: obs/{key}: the {env.spec.env_name} env has no such observation"
                           f" (it has {', '.join(lowdim)})")
        streams[f"obs/{key}"] = np.stack([r[key] for r in rows]).astype(np.float32)
    for cam in opts.cameras:
        frames = np.stack([r[f"{cam}_image"] for r in rows])
        check_frames(frames, len(rows), where, f"obs/{cam}_image")
        streams[f"obs/{cam}_image"] = frames
    return streams


def check_frames(frames: np.ndarray, expected: int, where: str, name: str) -> None:
    """Frame count matches and no frame is all black (robomimic/robocasa issue: silent black frames)."""
    if frames.shape[0] != expected:
        raise SimError(f"{where}: {name}: rendered {frames.shape[0]} frames, expected {expected}")
    peak = frames.reshape(frames.shape[0], -1).max(axis=1)
    black = np.flatnonzero(peak == 0)
    if black.size:
        raise SimError(f"{where}: {name}: step {int(black[0])} rendered all black ({black.size} frames)")


def _stream_info(opts: RenderOptions, spec: EnvSpec) -> dict[str, StreamInfo]:
    info = {}
    h, w = spec.image_size
    for cam in opts.cameras:
        info[f"obs/{cam}_image"] = StreamInfo(
            source=f"render:{cam}", rate_hz=20.0,
            extra={"upright": True, "size": [h, w], "renderer": "mujoco offscreen (MUJOCO_GL)"},
        )
    for key in opts.obs_keys:
        info[f"obs/{key}"] = StreamInfo(source=f"robosuite obs {key if key != 'object' else 'object-state'}")
    return info


def _render_attrs(opts: RenderOptions) -> dict[str, Any]:
    return {
        "cameras": list(opts.cameras),
        "image_size": list(opts.image_size),
        "orientation": "upright (row 0 is the top; robosuite's OpenGL frames flipped back)",
        "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
    }


def _versions() -> dict[str, str]:
    import mujoco
    import robosuite

    return {"robosuite": str(robosuite.__version__), "mujoco": str(mujoco.__version__)}


# -- driving many demos -------------------------------------------------------------------------


def _worker_init() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")


def _worker_render(job: DemoJob, opts: RenderOptions) -> Episode:
    return render_demo(job, opts)


def validate_jobs(jobs: list[DemoJob], opts: RenderOptions) -> None:
    """Check cameras, obs keys and state/action dimensions for every demo before rendering.

    Builds one env per distinct spec (cameras must exist in its model); reads only shapes.
    """
    import h5py

    seen: dict[str, SimEnv] = {}
    try:
        for job in jobs:
            key = _spec_key(job.spec)
            if key not in seen:
                spec = EnvSpec(job.spec.env_name, job.spec.env_kwargs, list(opts.cameras), (16, 16))
                seen[key] = SimEnv(spec, seed=0)
            env = seen[key]
            with h5py.File(job.file, "r") as f:
                g = f["data"][job.demo]
                d = int(g["states"].shape[1])
                a = int(g["actions"].shape[1])
            if d != env.state_dim:
                raise SimError(
                    f"{job.file}: {job.demo}: states: dimension {d} does not fit the {job.spec.env_name}"
                    f" model (its flattened MuJoCo state has {env.state_dim})"
                )
            if a != env.action_dim:
                raise SimError(
                    f"{job.file}: {job.demo}: actions: dimension {a} does not fit the {job.spec.env_name}"
                    f" controller (expects {env.action_dim})"
                )
            obs = env.observe()
            for k in opts.obs_keys:
                if k not in obs:
                    lowdim = sorted(x for x in obs if not x.endswith("_image"))
                    raise SimError(f"{job.file}: {job.demo}: obs/{k}: the {job.spec.env_name} env has no such"
                                   f" observation (it has {', '.join(lowdim)})")
    finally:
        for env in seen.values():
            env.close()


def iter_rendered(jobs: list[DemoJob], opts: RenderOptions, workers: int = 1) -> Iterator[Episode]:
    """Render ``jobs`` in order, in this process (``workers <= 1``) or a spawn process pool."""
    if workers <= 1 or len(jobs) <= 1:
        try:
            for job in jobs:
                yield render_demo(job, opts)
        finally:
            close_envs()
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # never fork a process that may hold a GL context
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init) as pool:
        futures: list[Future[Episode]] = [pool.submit(_worker_render, job, opts) for job in jobs]
        try:
            for fut in futures:
                yield fut.result()
        finally:
            for fut in futures:
                fut.cancel()


@dataclass
class RenderSummary:
    files: int = 0
    demos: int = 0
    skipped: list[str] = field(default_factory=list)  # already in the store
    added: list[int] = field(default_factory=list)
    duplicates: int = 0
    steps_added: int = 0
    seconds: float = 0.0
    frames: int = 0
    replay_mismatches: int = 0
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "files": self.files,
            "demos": self.demos,
            "skipped_already_stored": len(self.skipped),
            "added": len(self.added),
            "added_ids": self.added,
            "duplicates": self.duplicates,
            "steps_added": self.steps_added,
            "frames_rendered": self.frames,
            "seconds": round(self.seconds, 2),
            "frames_per_s": round(self.frames / self.seconds, 2) if self.seconds else None,
            "replay_mismatches": self.replay_mismatches,
            "warnings": list(self.warnings),
        }


def render_into_store(
    store: Any,
    files: Sequence[str | Path],
    opts: RenderOptions,
    *,
    workers: int = 1,
    on_total: Callable[[int], None] | None = None,
    on_episode: Callable[[Episode], None] | None = None,
) -> RenderSummary:
    """Render every demo of ``files`` into ``store`` (a writable :class:`~ldp_data.store.Store`).

    Demos whose (source_uri, source_key) the store already has are skipped, so an interrupted
    run resumes where it stopped. Bad input (states that do not fit the model, unknown camera,
    black frames) undoes everything this call appended.
    """
    import time

    summary = RenderSummary(files=len(files))
    jobs: list[DemoJob] = []
    for f in files:
        jobs.extend(read_state_file(f, opts))
    summary.demos = len(jobs)
    have = {(r.source_uri, r.source_key) for r in store.episodes()}
    todo = []
    for job in jobs:
        if (job.file, f"data/{job.demo}") in have:
            summary.skipped.append(f"{job.file}:data/{job.demo}")
        else:
            todo.append(job)
    if on_total:
        on_total(len(todo))
    if not todo:
        return summary
    validate_jobs(todo, opts)
    args = {"files": [str(f) for f in files], "cameras": list(opts.cameras), "image_size": list(opts.image_size),
            "obs_keys": list(opts.obs_keys), "optimal": opts.optimal, "model": opts.model, "workers": workers,
            "strict_replay": opts.strict_replay}
    before = store.snapshot()
    t0 = time.perf_counter()
    with store.operation("ingest render", args) as op:
        try:
            for ep in iter_rendered(todo, opts, workers):
                res = store.append_episode(ep)
                if res.duplicate:
                    summary.duplicates += 1
                else:
                    summary.added.append(int(res.id))
                    summary.steps_added += ep.length
                summary.frames += ep.length * len(opts.cameras)
                check = ep.attrs.get("replay_check")
                if check and not res.duplicate:
                    summary.replay_mismatches += 1
                    summary.warnings.append(check["note"] + "; stored with optimal and success unknown")
                if on_episode:
                    on_episode(ep)
        except (SimError, SourceError):
            # bad input: leave the store as it was; an interrupt keeps whole episodes (resume)
            store.rollback(before)
            raise
        summary.seconds = time.perf_counter() - t0
        op.summary.update({k: v for k, v in summary.as_dict().items() if k != "added_ids"})
    return summary
