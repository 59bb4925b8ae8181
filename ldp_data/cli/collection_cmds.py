"""Shards and collections: ``collection create``, ``merge`` (and ``inspect`` on a manifest)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ldp_data.cli._common import console, print_json

JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout.")]


def register(app: typer.Typer, ingest_app: typer.Typer) -> None:
    collection_app = typer.Typer(help="Store shards read as one store (a JSON manifest naming them).",
                                 no_args_is_help=True)
    app.add_typer(collection_app, name="collection")

    @collection_app.command("create")
    def create_cmd(
        manifest: Annotated[Path, typer.Argument(help="The manifest file to write, e.g. lift.collection.json.")],
        shards: Annotated[list[Path], typer.Argument(help="Shard store directories, in collection order.")],
        live: Annotated[bool, typer.Option(
            "--live", help="Do not pin the shards' episode counts: the collection follows shards that grow "
                           "(ids of later shards then shift).")] = False,
        json_out: JsonOpt = False,
    ) -> None:
        """Write a collection manifest naming store shards: every reader then takes it where it takes a store.

        Works with train, inspect, label, split, score and a recipe's store:. Shard paths are kept relative to the manifest; the shards' streams are checked to agree first, and each shard's episode count is pinned (ids stay fixed if a shard grows; --live follows it).

        Example: ldp-data collection create lift.collection.json shards/part-*.zarr
        """
        from ldp_data.store.collection import Collection, write_manifest

        write_manifest(manifest, shards, pin=not live)
        with Collection.open(manifest) as coll:
            d = {"manifest": str(manifest), "episodes": coll.n_episodes, "steps": coll.n_steps, **coll.describe()}
        if json_out:
            print_json(d)
        else:
            console.print(f"{manifest}: {len(d['shards'])} shards, {d['episodes']} episodes, {d['steps']} steps"
                          + (f"; {d['duplicate_episodes']} episodes repeat another's content"
                             if d["duplicate_episodes"] else ""))

    @app.command("merge")
    def merge_cmd(
        sources: Annotated[list[str], typer.Argument(help="Shard store directories and/or collection manifests.")],
        store: Annotated[Path, typer.Option("--store", "-s", help="The merged store (created when missing).")],
        json_out: JsonOpt = False,
    ) -> None:
        """Fold shards (or collections) into one store: episodes with their flags, tags, splits, trims, scores.

        Duplicates (same content) are counted, not copied. A new store appears only complete; an existing one takes the episodes as one transaction. Latent streams are not copied (train encodes them again).

        Example: ldp-data merge lift.collection.json --store lift.zarr
        """
        from ldp_data.cli.store_cmds import progress
        from ldp_data.store.merge import merge

        with progress() as bar:
            task = bar.add_task("merge", total=None)
            res = merge(sources, store, on_total=lambda n: bar.update(task, total=n),
                        on_episode=lambda: bar.advance(task))
        d = res.as_dict()
        if json_out:
            print_json(d)
        else:
            console.print(f"merged {d['episodes_in']} episodes from {len(d['sources'])} shard(s) into {store}: "
                          f"{d['added']} added ({d['steps_added']} steps), {d['duplicates']} already there"
                          + (f"; derived streams not copied: {', '.join(d['derived_streams_not_copied'])}"
                             if d["derived_streams_not_copied"] else ""))
