"""A pinhole camera with OpenCV's radial-tangential distortion, for the simulator.

Frame: OpenCV optical frame C (x right, y down, z forward), metres. Pixel coordinates follow
OpenCV: the centre of the top-left pixel is (0, 0). Distortion is OpenCV's five-coefficient
model ``(k1, k2, p1, p2, k3)``, so ``cv2.projectPoints`` with :meth:`PinholeCamera.K` and
:attr:`PinholeCamera.dist` is the exact forward model of what the renderer draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from softpipe.errors import ArgumentError

FloatArray = NDArray[np.float64]

MIN_SIZE = (320, 240)
MAX_SIZE = (3840, 2160)


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics of a simulated camera.

    ``fx, fy, cx, cy`` in pixels; ``dist`` = (k1, k2, p1, p2, k3), dimensionless; image
    ``width`` x ``height`` in pixels.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        if not (MIN_SIZE[0] <= self.width <= MAX_SIZE[0] and MIN_SIZE[1] <= self.height <= MAX_SIZE[1]):
            raise ArgumentError(
                f"camera size: found {self.width}x{self.height}; expected between "
                f"{MIN_SIZE[0]}x{MIN_SIZE[1]} and {MAX_SIZE[0]}x{MAX_SIZE[1]} pixels"
            )
        vals = (self.fx, self.fy, self.cx, self.cy, *self.dist)
        if not all(math.isfinite(v) for v in vals):
            raise ArgumentError(f"camera intrinsics: found non-finite values {vals}; expected finite numbers")
        if self.fx <= 0 or self.fy <= 0:
            raise ArgumentError(f"camera focal length: found fx={self.fx}, fy={self.fy}; expected > 0 pixels")
        if len(self.dist) != 5:
            raise ArgumentError(
                f"camera dist: found {len(self.dist)} coefficients; expected 5 (k1,k2,p1,p2,k3)"
            )

    @property
    def K(self) -> FloatArray:
        """The 3x3 camera matrix in pixels."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_array(self) -> FloatArray:
        """Distortion coefficients as a (5,) array in OpenCV order."""
        return np.asarray(self.dist, dtype=np.float64)

    @property
    def distorted(self) -> bool:
        return any(abs(v) > 0.0 for v in self.dist)

    @classmethod
    def from_fov(
        cls,
        width: int,
        height: int,
        hfov_deg: float,
        dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0),
    ) -> PinholeCamera:
        """Square pixels, principal point at the image centre, horizontal field of view in degrees."""
        if not 1.0 < hfov_deg < 170.0:
            raise ArgumentError(f"hfov_deg: found {hfov_deg}; expected between 1 and 170 degrees")
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0, dist)

    def resized(self, width: int, height: int) -> PinholeCamera:
        """The same horizontal field of view and distortion at another image size (centred, square)."""
        if (width, height) == (self.width, self.height):
            return self
        hfov = 2.0 * math.degrees(math.atan((self.width / 2.0) / self.fx))
        return PinholeCamera.from_fov(width, height, hfov, self.dist)

    @classmethod
    def pi_camera_v2(cls, width: int = 1920, height: int = 1080) -> PinholeCamera:
        """Raspberry Pi camera module v2 (Sony IMX219, 3.04 mm lens) recording 16:9 video.

        Modelled as the full sensor width scaled to ``width`` (62.2 degrees horizontal field of
        view, as the seed paper states for its 1080p recordings), square pixels, so
        f = (width / 2) / tan(31.1 deg) = 1591 px at 1920x1080. The distortion and the
        principal-point offset are mild values chosen for the simulation, not the calibration
        of a particular unit.
        """
        f = (width / 2.0) / math.tan(math.radians(62.2) / 2.0)
        s = width / 1920.0
        return cls(
            width,
            height,
            f,
            f,
            (width - 1) / 2.0 + 3.0 * s,
            (height - 1) / 2.0 - 2.0 * s,
            (0.12, -0.25, 0.0005, -0.0003, 0.1),
        )

    def project(self, points_C: FloatArray) -> FloatArray:
        """Pixel coordinates (N, 2) of points (N, 3) given in the camera frame C, distortion applied."""
        pts = np.asarray(points_C, dtype=np.float64).reshape(-1, 3)
        img, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist_array)
        return np.asarray(img.reshape(-1, 2), dtype=np.float64)

    def undistort_normalized(self, pixels: FloatArray) -> FloatArray:
        """Ideal normalised coordinates (N, 2) (x/z, y/z) of distorted pixels (N, 2).

        Uses ``cv2.undistortPoints`` with a tight stopping rule: the plain 5-iteration
        ``undistortPoints`` leaves errors of tenths of a pixel at the image corners.
        """
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if not self.distorted:
            return np.column_stack([(px[:, 0, 0] - self.cx) / self.fx, (px[:, 0, 1] - self.cy) / self.fy])
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
        und = cv2.undistortPoints(px, self.K, self.dist_array, None, None, None, crit)
        return np.asarray(und.reshape(-1, 2), dtype=np.float64)
