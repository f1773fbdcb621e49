"""softpipe: shape sensing of soft continuum robots with cameras.

Monocular SLAM estimates each camera's pose; the poses are projected onto the Piecewise
Constant Curvature (PCC) kinematic model; the result is evaluated against motion capture.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("softpipe")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
