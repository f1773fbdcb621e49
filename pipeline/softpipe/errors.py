"""The exceptions softpipe raises.

Every error softpipe raises on purpose derives from :class:`SoftpipeError`; there is one
subclass per concern. Messages state the broken rule and name the file, line, field or
argument, what was found and what was expected. The CLI prints one line and exits 1;
library code never prints or exits.
"""

from __future__ import annotations


class SoftpipeError(Exception):
    """Base class of every error softpipe raises on purpose."""


class ArgumentError(SoftpipeError, ValueError):
    """A function argument has the wrong shape, is not finite, or is out of range."""


class NotBuiltError(SoftpipeError):
    """A command or feature that this version of softpipe does not provide yet."""


class ConfigError(SoftpipeError):
    """params.yaml or a command-line option is invalid."""


class TrialError(SoftpipeError):
    """A trial folder or its trial.yaml breaks the trial-folder contract."""


class TableError(SoftpipeError):
    """A Parquet table is missing, has the wrong schema version, or wrong columns."""


class TrajectoryFileError(SoftpipeError):
    """A TUM / EuRoC / KITTI trajectory file cannot be parsed."""


class MotiveCSVError(SoftpipeError):
    """An OptiTrack Motive CSV export cannot be read."""


class RosbagError(SoftpipeError):
    """A ROS1 or ROS2 bag cannot be read or does not hold what was asked for."""


class VideoError(SoftpipeError):
    """A video file or its timestamps file cannot be read or do not agree."""


class IntrinsicsError(SoftpipeError):
    """A camera calibration file cannot be read or does not fit the video."""


class CalibrationError(SoftpipeError):
    """Camera calibration from a checkerboard video failed or was too poor to keep."""


class SyncError(SoftpipeError):
    """The camera-to-motion-capture clock offset cannot be established."""


class SlamError(SoftpipeError):
    """A SLAM backend failed on a camera's video."""


class BackendUnavailableError(SlamError):
    """A SLAM backend's optional dependency is not installed (the message names the extra)."""


class VocabularyError(SoftpipeError):
    """An ORB vocabulary cannot be built, read or written."""


class ProjectionError(SoftpipeError):
    """The PCC projection (Algorithm 1) cannot be run on the given poses."""


class SimulationError(SoftpipeError):
    """A simulated study or trial cannot be generated as asked."""


class EvaluationError(SoftpipeError):
    """Metrics cannot be computed for a trial."""


class ReportError(SoftpipeError):
    """The report cannot be written."""
