"""What :meth:`Store.append_episode <ldp_data.store.store.Store.append_episode>` does to an
episode before it touches the store, where an ingest worker can do it: canonical task name,
checks, content hash, and optionally the frames' compression.

Kept apart from the store (no zarr, no store records) so a worker process starts quickly.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from ldp_data.episode import Episode
from ldp_data.store._frames import EncodedRows, FrameEncoding


@dataclass(frozen=True)
class PreparedEpisode:
    """An episode checked and hashed, ready for :meth:`Store.append_episode`; streams in
    ``encoded`` are no longer in ``episode.streams`` but compressed, one chunk per row."""

    episode: Episode
    digest: str
    encoded: dict[str, EncodedRows] = field(default_factory=dict)


def prepare_episode(ep: Episode, encodings: dict[str, FrameEncoding] | Callable[[], dict[str, FrameEncoding]] | None = None,
                    spellings: Mapping[str, str] | None = None) -> PreparedEpisode:
    """What :meth:`Store.append_episode` does before it touches the store — canonical task name,
    zero-width streams dropped, :meth:`Episode.validate`, the content hash — so an ingest worker
    can do it beside the writer. Raises what ``append_episode`` would.

    ``encodings`` (:meth:`Store.frame_encodings`, the writer's) also moves the compression of
    those streams here: a worker hands over finished chunks, smaller to pass than the frames,
    and the writer only places them. A stream whose dtype or row shape differs stays raw (the
    writer then casts or refuses it as it would), as do all of an episode with nothing else.
    A callable ``encodings`` is asked only once the episode is checked and hashed (a worker may
    wait there for the writer's first encodings). ``spellings``: :data:`ldp_data.tasks.TASK_SPELLINGS`,
    handed to a worker so it need not import the task registry (looked up there if None)."""
    ep = _with_canonical_task(ep.without_empty_streams(), spellings)
    ep.validate()
    digest = ep.content_hash()
    if callable(encodings):
        encodings = encodings()
    if not encodings:
        return PreparedEpisode(ep, digest)
    todo = [k for k, enc in encodings.items() if k in ep.streams and enc.fits(ep.streams[k])]
    if not todo or len(todo) == len(ep.streams):  # the episode's length lives in a stream left raw
        return PreparedEpisode(ep, digest)
    encoded = {k: encodings[k].encode(ep.streams[k]) for k in todo}
    rest = dataclasses.replace(ep, streams={k: v for k, v in ep.streams.items() if k not in encoded})
    return PreparedEpisode(rest, digest, encoded)


def canonical_name(name: str, spellings: Mapping[str, str]) -> str:
    """``name``'s task in ``spellings`` (lower-cased spellings to task names), compared without
    case or surrounding space; a name it lacks is returned as given."""
    return spellings.get((name or "").strip().lower(), name)


def _with_canonical_task(ep: Episode, spellings: Mapping[str, str] | None = None) -> Episode:
    """The episode under its task's canonical name; the source's spelling kept in ``source_task``."""
    if spellings is None:
        from ldp_data.tasks import TASK_SPELLINGS as spellings

    name = canonical_name(ep.task, spellings)
    if name == ep.task:
        return ep
    return dataclasses.replace(ep, task=name, attrs={**ep.attrs, "source_task": ep.task})
