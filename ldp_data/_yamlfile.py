"""Reading the project's YAML files (recipes, studies) with one-line errors naming the field."""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from ldp_data.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


def read_mapping(path: Path, what: str) -> dict[str, Any]:
    """The YAML mapping in ``path``; ``what`` names the kind of file in the errors."""
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {str(exc).splitlines()[0]}") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: a {what} is a mapping of fields")
    return raw


def validate(model: type[M], raw: dict[str, Any], path: Path) -> M:
    """``model`` from ``raw``, or a :class:`ConfigError` naming the first bad field."""
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err["loc"]) or "(root)"
        raise ConfigError(f"{path}: {loc}: {err['msg']}") from None
