"""Every error ldp-data raises on purpose.

The CLI catches :class:`LdpError` once, prints ``Name: message`` on one line and exits 1.
Each class also subclasses the builtin a caller would naturally catch::

    LdpError (Exception)
     ├── SourceError (ValueError)           a source file is unreadable or malformed
     │    └── SourceFieldError              ... in one named episode / field
     ├── StoreError (RuntimeError)          the store is missing, corrupt or of another version
     │    ├── StoreLockedError              another writer holds the store
     │    ├── ReadOnlyStoreError            a write on a store opened for reading
     │    ├── CollectionError               a collection manifest or its shards do not fit together
     │    └── StoreFormatError (ValueError) an episode does not fit the store's streams
     ├── QueryError (ValueError)            a query string or selection is malformed/impossible
     ├── EpisodeNotFoundError (KeyError)    no episode with that id
     ├── ConfigError (ValueError)           a recipe / mapping / option is invalid
     ├── SimError (RuntimeError)            simulator set-up or replay failed
     └── MissingDependencyError (ImportError) an optional package is not installed

Warnings (the CLI prints them as one ``Name: message`` line too)::

    LdpWarning (UserWarning)
     └── StoreFormatWarning                 a store of an older format version, opened read-only
"""

from __future__ import annotations


class LdpError(Exception):
    """Base class of every deliberate ldp-data error."""


class SourceError(LdpError, ValueError):
    """A source file cannot be read as the format it claims to be."""

    def __init__(self, file: str, message: str) -> None:
        self.file = file
        super().__init__(f"{file}: {message}")


class SourceFieldError(SourceError):
    """A named episode or field inside a source file is malformed."""

    def __init__(self, file: str, episode: str, field: str, message: str) -> None:
        self.episode = episode
        self.field = field
        LdpError.__init__(self, f"{file}: {episode}: {field}: {message}")
        self.file = file


class StoreError(LdpError, RuntimeError):
    """The store is missing, corrupt, or written by an unknown format version."""


class StoreLockedError(StoreError):
    """Another process holds the store's writer lock."""


class ReadOnlyStoreError(StoreError):
    """A write was attempted on a store opened read-only."""


class CollectionError(StoreError):
    """A collection manifest is malformed, or its shards do not fit together (streams, counts)."""


class StoreFormatError(StoreError, ValueError):
    """An episode's streams do not fit the streams the store already has."""


class QueryError(LdpError, ValueError):
    """A query is malformed, or a selection asks for more than the store has."""


class EpisodeNotFoundError(LdpError, KeyError):
    """No episode has the requested id."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class ConfigError(LdpError, ValueError):
    """A recipe, mapping file or option value is invalid."""


class SimError(LdpError, RuntimeError):
    """A simulator could not be built, or a replay does not fit its model."""


class MissingDependencyError(LdpError, ImportError):
    """An optional dependency is missing; the message gives the install line."""


def require(module: str, extra: str) -> object:
    """Import ``module`` or raise :class:`MissingDependencyError` naming the extra."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingDependencyError(
            f"'{module}' is required for this command: pip install 'ldp-data[{extra}]'"
        ) from None


class LdpWarning(UserWarning):
    """Base class of every deliberate ldp-data warning."""


class StoreFormatWarning(LdpWarning):
    """A store of an older format version: it opens read-only until ``ldp-data migrate``."""
