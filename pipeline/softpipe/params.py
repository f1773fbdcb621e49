"""Loading stage parameters from ``params.yaml`` (one group per stage, as DVC expects).

Each stage defines a pydantic model of its group with defaults; :func:`load_group` reads the
group from a params file (or returns ``{}`` when no file is given) and :func:`parse_params`
validates it, turning pydantic's errors into a :class:`~softpipe.errors.ConfigError` that
names the file, the key path and the value found.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from softpipe.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


def load_group(path: Path | str | None, group: str) -> dict[str, Any]:
    """The ``group`` mapping of a params.yaml file; ``{}`` when ``path`` is None or the group is absent."""
    if path is None:
        return {}
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: params file not found")
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err
    if not isinstance(doc, dict):
        raise ConfigError(
            f"{path}: expected a mapping of stage groups at the top level, found {type(doc).__name__}"
        )
    value = doc.get(group, {})
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"{path}: group '{group}' must be a mapping, found {type(value).__name__}")
    return value


def parse_params(model: type[M], values: dict[str, Any], source: str = "params") -> M:
    """Validate ``values`` with ``model``; errors name ``source``, the key path and the value."""
    try:
        return model.model_validate(values)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "(root)"
        raise ConfigError(
            f"{source}: {where}: {first['msg']} (found {first.get('input')!r}; {len(err.errors())} error(s))"
        ) from err


def load_params(model: type[M], path: Path | str | None, group: str) -> M:
    """Read and validate one stage's group of a params.yaml file."""
    return parse_params(model, load_group(path, group), source=f"{path or 'defaults'} [{group}]")
