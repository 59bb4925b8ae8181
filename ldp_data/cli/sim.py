"""Simulation commands: ``ingest render`` (observations from states) and ``rollout``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from ldp_data.cli._common import console, print_json, print_warnings

JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout.")]


def _progress() -> Progress:
    return Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[note]}"), TimeElapsedColumn(), console=console, transient=True)


def _cameras(text: str) -> list[str]:
    if text.strip().lower() in ("", "none"):
        return []
    return [c.strip() for c in text.split(",") if c.strip()]


def _size(text: str) -> tuple[int, int]:
    from ldp_data.errors import ConfigError
    from ldp_data.sources.base import parse_image_size

    size = parse_image_size(text)
    if size is None:
        raise ConfigError(f"--image-size: expected N or HxW, got '{text}'")
    return size


def _optimal(text: str) -> Any:
    from ldp_data.errors import ConfigError

    v = text.lower()
    if v in ("optimal", "true"):
        return True
    if v in ("suboptimal", "false"):
        return False
    if v in ("unknown", "none"):
        return None
    raise ConfigError(f"--optimality: expected optimal, suboptimal or unknown, got '{text}'")


def register(app: typer.Typer, ingest_app: typer.Typer) -> None:
    @ingest_app.command("render")
    def ingest_render(
        files: Annotated[list[Path], typer.Argument(help="State-only files: robomimic HDF5 or raw robosuite demo.hdf5.")],
        store: Annotated[Path, typer.Option("--store", "-s", help="Store directory (created if missing).")],
        cameras: Annotated[str, typer.Option("--cameras", help="Comma-separated cameras to render.")] = "agentview",
        image_size: Annotated[str, typer.Option("--image-size", help="Render size: N or HxW.")] = "64",
        obs_keys: Annotated[str | None, typer.Option(
            "--obs-keys", help="Comma-separated low-dim obs keys (default: eef pos/quat, gripper qpos, joint pos, object).")] = None,
        optimality: Annotated[str, typer.Option("--optimality", help="optimal | suboptimal | unknown.")] = "optimal",
        model: Annotated[str, typer.Option(
            "--model", help="auto (stored model_file when it loads, else the env's) | stored | default.")] = "auto",
        workers: Annotated[int, typer.Option("--workers", "-j", help="Worker processes (one env each).")] = 1,
        max_demos: Annotated[int | None, typer.Option("--max-demos", help="Render only the first N demos per file.")] = None,
        tag: Annotated[list[str] | None, typer.Option("--tag", help="Extra tag for every episode (repeatable).")] = None,
        strict_replay: Annotated[bool, typer.Option(
            "--strict-replay", help="Fail when a replay's success disagrees with the file (default: store the "
            "episode with optimal unknown and warn).")] = False,
        json_out: JsonOpt = False,
    ) -> None:
        """Render observations for state-only files by replaying their simulator states.

        Builds the robosuite env from the file (robomimic env_args, or robosuite env_info +
        model_file), sets each recorded state, renders the cameras upright and recomputes the
        low-dim obs and per-step success. Demos already in the store are skipped (resumable).

        Example: ldp-data ingest render demo.hdf5 --store lift.zarr --cameras agentview --image-size 64 -j 2
        """
        from ldp_data.errors import ConfigError
        from ldp_data.sim.env import DEFAULT_LOW_DIM_KEYS
        from ldp_data.sim.replay import RenderOptions, render_into_store
        from ldp_data.store import Store

        if model not in ("auto", "stored", "default"):
            raise ConfigError(f"--model: expected auto, stored or default, got '{model}'")
        if workers < 1:
            raise ConfigError(f"--workers: must be at least 1, got {workers}")
        opts = RenderOptions(
            cameras=_cameras(cameras),
            image_size=_size(image_size),
            obs_keys=tuple(k.strip() for k in obs_keys.split(",") if k.strip()) if obs_keys else DEFAULT_LOW_DIM_KEYS,
            optimal=_optimal(optimality),
            model=model,
            max_demos=max_demos,
            tags=tuple(tag or ()),
            strict_replay=strict_replay,
        )
        from ldp_data.sim.replay import read_state_file

        for f in files:  # unreadable files fail before the store is created or touched
            read_state_file(f, opts)
        with Store.open_or_create(store, command="ingest render") as st:
            with _progress() as bar:
                tid = bar.add_task("render", total=None, note="")
                summary = render_into_store(
                    st, [str(f) for f in files], opts, workers=workers,
                    on_total=lambda n: bar.update(tid, total=n),
                    on_episode=lambda ep: bar.update(tid, advance=1, note=f"{ep.source_key} ({ep.length} steps)"),
                )
        d = summary.as_dict()
        print_warnings(d)
        if json_out:
            print_json(d)
        else:
            fps = f", {d['frames_per_s']} frames/s" if d["frames_per_s"] else ""
            console.print(f"rendered {d['added']} demos ({d['steps_added']} steps{fps}) from {d['files']} file(s); "
                          f"{d['skipped_already_stored']} already in the store")
            if d["replay_mismatches"]:
                console.print(f"{d['replay_mismatches']} replay(s) did not reproduce the recorded success: stored "
                              "with optimal unknown (--strict-replay makes this an error)")

    @app.command("rollout")
    def rollout_cmd(
        env: Annotated[str, typer.Option("--env", help="Lift | PickPlaceCan | NutAssemblySquare (or lift/can/square).")] = "Lift",
        policy: Annotated[str, typer.Option(
            "--policy", help="scripted | scripted-noisy | random | module:Class (see docs/simulation.md).")] = "scripted",
        episodes: Annotated[int, typer.Option("--episodes", "-n", help="Attempts to run.")] = 10,
        horizon: Annotated[int, typer.Option("--horizon", help="Max steps per attempt.")] = 400,
        seed: Annotated[int, typer.Option("--seed", help="Attempt i resets the env with seed+i.")] = 0,
        store: Annotated[Path | None, typer.Option("--store", "-s", help="Store to append kept episodes to.")] = None,
        keep: Annotated[str, typer.Option("--keep", help="all | failures | successes.")] = "all",
        until_kept: Annotated[int | None, typer.Option(
            "--until-kept", help="Keep attempting until N episodes are kept (ignores --episodes).")] = None,
        max_attempts: Annotated[int | None, typer.Option(
            "--max-attempts", help="Cap on attempts with --until-kept (default 20 x N).")] = None,
        workers: Annotated[int, typer.Option("--workers", "-j", help="Worker processes (one env each).")] = 1,
        cameras: Annotated[str, typer.Option("--cameras", help="Comma-separated cameras to record ('none': low-dim only).")] = "none",
        image_size: Annotated[str, typer.Option("--image-size", help="Camera size: N or HxW.")] = "64",
        action_noise: Annotated[float | None, typer.Option(
            "--action-noise", help="Gaussian std on the arm actions (scripted policies).")] = None,
        grasp_offset: Annotated[float | None, typer.Option(
            "--grasp-offset", help="Metres to move the grasp point off the object (scripted).")] = None,
        early_release: Annotated[float | None, typer.Option(
            "--early-release", help="Probability of opening the gripper while carrying (scripted).")] = None,
        idle_head: Annotated[int | None, typer.Option(
            "--idle-head", help="Steps of standing still before starting (scripted).")] = None,
        pause_prob: Annotated[float | None, typer.Option(
            "--pause-prob", help="Chance per step of pausing for --pause-steps steps (scripted).")] = None,
        pause_steps: Annotated[int | None, typer.Option("--pause-steps", help="Length of one pause (scripted).")] = None,
        stop_on_success: Annotated[bool, typer.Option(
            "--stop-on-success/--no-stop-on-success", help="End an attempt at its first success.")] = True,
        success_optimal: Annotated[bool, typer.Option(
            "--success-optimal/--success-unknown", help="Flag successful attempts optimal (else unknown).")] = True,
        out: Annotated[Path | None, typer.Option("--out", help="Also write kept episodes as robomimic HDF5.")] = None,
        out_flipped: Annotated[bool, typer.Option(
            "--out-flipped", help="Write --out images flipped vertically, as released robomimic files are.")] = False,
        tag: Annotated[list[str] | None, typer.Option("--tag", help="Extra tag for every episode (repeatable).")] = None,
        json_out: JsonOpt = False,
    ) -> None:
        """Run a policy in a robosuite env and store each attempt with its success and flags.

        A failed attempt is stored as suboptimal with actions; a successful one as optimal.
        --keep failures --until-kept 500 makes the paper's suboptimal set.

        Example: ldp-data rollout --env Lift --policy scripted-noisy --episodes 50 --keep failures --store lift.zarr --cameras agentview
        """
        from ldp_data.errors import ConfigError
        from ldp_data.sim.experts import Perturbation
        from ldp_data.sim.rollout import RolloutOptions, run_rollouts
        from ldp_data.store import Store

        if workers < 1:
            raise ConfigError(f"--workers: must be at least 1, got {workers}")
        pert = None
        if any(v is not None for v in (action_noise, grasp_offset, early_release, idle_head, pause_prob, pause_steps)):
            if policy not in ("scripted", "scripted-noisy"):
                raise ConfigError("--action-noise/--grasp-offset/--early-release/--idle-head/--pause-* apply to "
                                  "scripted policies only")
            base = Perturbation.noisy_default() if policy == "scripted-noisy" else Perturbation()
            pert = Perturbation(
                action_noise_std=base.action_noise_std if action_noise is None else action_noise,
                grasp_offset=base.grasp_offset if grasp_offset is None else grasp_offset,
                early_release_prob=base.early_release_prob if early_release is None else early_release,
                idle_head=base.idle_head if idle_head is None else idle_head,
                pause_prob=base.pause_prob if pause_prob is None else pause_prob,
                pause_steps=base.pause_steps if pause_steps is None else pause_steps,
            )
        elif policy == "scripted-noisy":
            pert = Perturbation.noisy_default()
        opts = RolloutOptions(
            env=env, policy=policy, episodes=episodes, horizon=horizon, seed=seed,
            keep=keep,  # type: ignore[arg-type]
            until_kept=until_kept, max_attempts=max_attempts,
            cameras=_cameras(cameras), image_size=_size(image_size),
            stop_on_success=stop_on_success, success_optimal=success_optimal,
            perturbation=pert, tags=tuple(tag or ()),
        )
        if store is None and out is None:
            raise ConfigError("rollout: give --store and/or --out, or the episodes go nowhere")
        from ldp_data.sim.env import resolve_env_name

        resolve_env_name(env)  # an unknown env fails before the store is touched

        def go(st: Any) -> Any:
            with _progress() as bar:
                total = until_kept if until_kept is not None else episodes
                tid = bar.add_task("kept" if until_kept is not None else "attempts", total=total, note="")
                counts = {"n": 0, "ok": 0, "kept": 0}

                def on_attempt(att: Any) -> None:
                    counts["n"] += 1
                    counts["ok"] += att.success
                    counts["kept"] += att.kept
                    note = f"{counts['ok']}/{counts['n']} succeeded, {counts['kept']} kept"
                    bar.update(tid, completed=counts["kept"] if until_kept is not None else counts["n"], note=note)

                return run_rollouts(opts, store=st, out=str(out) if out else None, out_flip_images=out_flipped,
                                    workers=workers, on_attempt=on_attempt)

        if store is not None:
            with Store.open_or_create(store, command="rollout") as st:
                summary = go(st)
        else:
            summary = go(None)
        d = summary.as_dict()
        if json_out:
            print_json(d)
        else:
            rate = f"{100 * d['success_rate']:.0f}%" if d["success_rate"] is not None else "n/a"
            where = []
            if store is not None:
                where.append(f"{d['added']} added to {store}" + (f" ({d['duplicates']} already there)" if d["duplicates"] else ""))
            if out is not None:
                where.append(f"written to {out}")
            console.print(f"{d['env']} / {d['policy']}: {d['attempts']} attempts, {d['successes']} succeeded ({rate}); "
                          f"kept {d['kept']} ({'; '.join(where)}); {d['steps_per_s']} steps/s")
            if d["reached_target"] is False:
                console.print(f"[yellow]warning: only {d['kept']} of {until_kept} wanted episodes kept "
                              f"before the attempt cap[/yellow]")
