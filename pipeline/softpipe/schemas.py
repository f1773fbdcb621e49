"""Every JSON schema softpipe exports to ``schemas/``: tables and files (trial.yaml, *.json).

Table schemas come from :mod:`softpipe.sources.tables`. File schemas come from the modules in
:data:`PROVIDERS`; each exposes ``JSON_SCHEMAS: dict[str, Callable[[], dict]]`` mapping a
schema name (file ``schemas/<name>.schema.json``) to a function returning the schema.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from softpipe.sources import tables

PROVIDERS: tuple[str, ...] = (
    "softpipe.sources.trial",
    "softpipe.stages.ingest",
    "softpipe.stages.estimate",
    "softpipe.stages.evaluate",
)


def file_schemas() -> dict[str, dict[str, Any]]:
    """JSON schemas of the files softpipe reads and writes, by name."""
    docs: dict[str, dict[str, Any]] = {}
    for module_name in PROVIDERS:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name == module_name:  # that provider is not part of this build
                continue
            raise
        for name, build in getattr(module, "JSON_SCHEMAS", {}).items():
            docs[name] = build()
    return docs


def all_schemas() -> dict[str, dict[str, Any]]:
    docs = {name: s.to_json() for name, s in tables.SCHEMAS.items()}
    docs.update(file_schemas())
    return docs


def export_all(out_dir: Path | str) -> list[Path]:
    """Write ``<name>.schema.json`` for every schema into ``out_dir``; return the paths."""
    return tables.export_schemas(out_dir, extra=file_schemas())
