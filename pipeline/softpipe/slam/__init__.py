"""SLAM backends behind one registry, plus scale/frame alignment (:mod:`softpipe.slam.align`).

``BACKENDS`` maps a backend name to a zero-argument factory; :func:`get_backend` builds one. The
factories import their optional dependency only when called, so that a missing extra fails with
:class:`~softpipe.errors.BackendUnavailableError` naming it (``pip install 'softpipe[orbslam3]'``)
instead of breaking ``import softpipe``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from types import ModuleType

from softpipe.errors import BackendUnavailableError, ConfigError
from softpipe.slam.base import TRACK_STATES, CameraTrack, SlamBackend

__all__ = ["BACKENDS", "TRACK_STATES", "CameraTrack", "SlamBackend", "get_backend", "require"]


def require(module: str, extra: str, backend: str) -> ModuleType:
    """Import an optional dependency or raise BackendUnavailableError naming the extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise BackendUnavailableError(
            f"backend {backend!r} needs the Python package {module!r}, which cannot be imported ({err}); "
            f"install it with: pip install 'softpipe[{extra}]'"
        ) from err


def _orbslam3() -> SlamBackend:
    require("pyorbslam3", "orbslam3", "orbslam3")
    from softpipe.slam.orbslam3 import OrbSlam3Backend

    return OrbSlam3Backend()


def _colmap() -> SlamBackend:
    require("pycolmap", "colmap", "colmap")
    from softpipe.slam.colmap import ColmapBackend

    return ColmapBackend()


def _replay() -> SlamBackend:
    from softpipe.slam.replay import ReplayBackend

    return ReplayBackend()


#: name -> factory. A plain dict so that tests and plug-ins can add or patch entries.
BACKENDS: dict[str, Callable[[], SlamBackend]] = {
    "orbslam3": _orbslam3,
    "colmap": _colmap,
    "replay": _replay,
}


def get_backend(name: str) -> SlamBackend:
    """Build the backend registered under ``name`` (ConfigError for an unknown name)."""
    try:
        factory = BACKENDS[name]
    except KeyError:
        raise ConfigError(
            f"estimate.backend: unknown SLAM backend {name!r}; expected one of {sorted(BACKENDS)}"
        ) from None
    return factory()
