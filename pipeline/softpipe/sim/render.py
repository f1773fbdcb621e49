"""Render a :class:`~softpipe.sim.scenes.Scene` through a :class:`~softpipe.sim.camera.PinholeCamera`.

How a frame is made (all OpenCV, no GPU):

1. Every front-facing quad is clipped in the camera frame against the near plane and the
   four sides of the view frustum (so faces crossing behind the camera are drawn right).
2. Its texture (from a Gaussian pyramid level matching the on-screen texel density) is warped
   with the exact plane-to-image homography ``K [R u, R v, R o + t]`` by
   ``cv2.warpPerspective`` into the face's bounding box, and copied inside the clipped
   polygon. Faces are drawn far to near (painter's order; decals after the face they lie on).
3. This ideal pinhole image is larger than the output so that the distortion map
   (precomputed once with ``cv2.undistortPoints``, applied with ``cv2.remap``) never
   samples outside it.
4. Realism, all deterministic in (seed, frame): motion blur along the inter-frame optical
   flow, optional rolling shutter, exposure drift, vignetting, signal-dependent sensor noise.

Poses: ``T_E_C`` (4, 4) is the camera C (OpenCV optical frame) in the scene frame E, metres.
Images are (H, W, 3) uint8 RGB.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from softpipe.errors import ArgumentError
from softpipe.geometry import check_transform, invert_transform
from softpipe.sim.camera import PinholeCamera
from softpipe.sim.scenes import Scene

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]

BACKGROUND = 40  # grey level where no face is seen


@dataclass(frozen=True)
class RenderOptions:
    """Realism switches. Defaults describe a small rolling-shutter-free board camera indoors.

    ``exposure_fraction``: exposure time over the frame interval (sets the motion-blur length).
    ``exposure_drift``: std of the log-gain of the slow auto-exposure drift.
    ``read_noise``, ``shot_noise``: noise std is sqrt(shot_noise * I + read_noise^2), grey levels.
    ``rolling_shutter`` with ``readout_fraction`` (readout time over the frame interval): rows
    are shifted by the inter-frame flow times their readout delay from the centre row.
    ``vignetting``: relative brightness loss at the image corners.
    """

    noise: bool = True
    read_noise: float = 1.5
    shot_noise: float = 0.35
    motion_blur: bool = True
    exposure_fraction: float = 0.5
    exposure_drift: float = 0.06
    vignetting: float = 0.2
    rolling_shutter: bool = False
    readout_fraction: float = 0.6
    z_near: float = 0.01

    @classmethod
    def clean(cls) -> RenderOptions:
        """No noise, blur, exposure change or vignetting: the bare geometric image."""
        return cls(noise=False, motion_blur=False, exposure_drift=0.0, vignetting=0.0, rolling_shutter=False)


def _clip_polygon(poly: FloatArray, normal: FloatArray, offset: float) -> FloatArray:
    """Sutherland–Hodgman: keep the part of the polygon (N, 3) where normal . p >= offset."""
    if len(poly) == 0:
        return poly
    d = poly @ normal - offset
    out: list[FloatArray] = []
    n = len(poly)
    for i in range(n):
        j = (i + 1) % n
        if d[i] >= 0:
            out.append(poly[i])
        if (d[i] >= 0) != (d[j] >= 0):
            s = d[i] / (d[i] - d[j])
            out.append(poly[i] + s * (poly[j] - poly[i]))
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)


def _pyramid(tex: Image) -> list[Image]:
    levels = [tex]
    while min(levels[-1].shape[:2]) >= 32 and len(levels) < 8:
        levels.append(np.asarray(cv2.pyrDown(levels[-1]), dtype=np.uint8))
    return levels


class Renderer:
    """Renders frames of one scene through one camera; deterministic in ``seed`` and frame index."""

    def __init__(
        self, camera: PinholeCamera, scene: Scene, options: RenderOptions | None = None, seed: int = 0
    ) -> None:
        if not scene.quads:
            raise ArgumentError(f"scene '{scene.name}': found no quads; expected at least one face")
        self.camera = camera
        self.scene = scene
        self.options = options or RenderOptions()
        self.seed = int(seed)
        self._pyramids = [_pyramid(t) for t in scene.textures]
        self._quads = scene.quads
        self._build_canvas()
        self._build_vignette()
        rng = np.random.default_rng([self.seed, 7])
        # Auto-exposure drift as a few slow sinusoids: a closed form of the frame index, so
        # frames can be rendered in any order (or in parallel) and stay identical.
        self._exp_freq = rng.uniform(0.002, 0.03, 4)
        self._exp_phase = rng.uniform(0, 2 * np.pi, 4)

    # ------------------------------------------------------------------ set-up

    def _build_canvas(self) -> None:
        cam = self.camera
        w, h = cam.width, cam.height
        if not cam.distorted:
            self._canvas_size = (w, h)
            self._Kc = cam.K
            self._map: tuple[NDArray[np.float32], NDArray[np.float32]] | None = None
            self._map_float = None
            return
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        und = cam.undistort_normalized(np.column_stack([uu.ravel(), vv.ravel()]))
        # The distortion polynomial must be invertible over the image: check the round trip
        # distorted -> ideal -> distorted (it fails where the model folds over).
        back = cam.project(np.column_stack([und, np.ones(len(und))]))
        fold = float(np.abs(back - np.column_stack([uu.ravel(), vv.ravel()])).max())
        if fold > 0.01:
            raise ArgumentError(
                f"camera dist {cam.dist}: not invertible over the {w}x{h} image (round-trip error "
                f"{fold:.3g} px); expected a distortion that is monotonic out to the image corners"
            )
        mx = cam.fx * und[:, 0] + cam.cx
        my = cam.fy * und[:, 1] + cam.cy
        pad = 3.0
        x0, y0 = math.floor(mx.min() - pad), math.floor(my.min() - pad)
        x1, y1 = math.ceil(mx.max() + pad), math.ceil(my.max() + pad)
        if (x1 - x0) > 3 * w or (y1 - y0) > 3 * h:
            raise ArgumentError(
                f"camera dist {cam.dist}: the undistorted view spans {x1 - x0}x{y1 - y0} px for a {w}x{h} "
                "image; expected a distortion that stays within 3x the image size"
            )
        self._canvas_size = (x1 - x0, y1 - y0)
        self._Kc = np.array([[cam.fx, 0.0, cam.cx - x0], [0.0, cam.fy, cam.cy - y0], [0.0, 0.0, 1.0]])
        fx_map = (mx - x0).reshape(h, w).astype(np.float32)
        fy_map = (my - y0).reshape(h, w).astype(np.float32)
        self._map_float = (fx_map, fy_map)
        # Fixed-point maps (1/32 px) remap about twice as fast as float maps.
        m1, m2 = cv2.convertMaps(fx_map, fy_map, cv2.CV_16SC2)
        self._map = (m1, m2)

    def _build_vignette(self) -> None:
        w, h = self.camera.width, self.camera.height
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        self._vignette = (1.0 - self.options.vignetting * r2).astype(np.float32)[:, :, None]

    @property
    def canvas_K(self) -> FloatArray:
        """The 3x3 matrix of the undistorted working image (same focal length, shifted centre)."""
        return self._Kc.copy()

    # ------------------------------------------------------------------ geometry

    def _frustum_planes(self) -> list[tuple[FloatArray, float]]:
        """Planes n . p >= c in C bounding what lands on the canvas (plus a 2 px margin)."""
        K = self._Kc
        W, H = self._canvas_size
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        left, right = (-2 - cx) / fx, (W + 1 - cx) / fx
        top, bottom = (-2 - cy) / fy, (H + 1 - cy) / fy
        return [
            (np.array([0.0, 0.0, 1.0]), self.options.z_near),
            (np.array([1.0, 0.0, -left]), 0.0),
            (np.array([-1.0, 0.0, right]), 0.0),
            (np.array([0.0, 1.0, -top]), 0.0),
            (np.array([0.0, -1.0, bottom]), 0.0),
        ]

    def ideal(self, T_E_C: FloatArray) -> Image:
        """The undistorted pinhole image (canvas) seen from ``T_E_C``, no realism effects."""
        T = check_transform("T_E_C", T_E_C)
        T_C_E = invert_transform(T)
        R, t = T_C_E[:3, :3], T_C_E[:3, 3]
        cam_E = T[:3, 3]
        W, H = self._canvas_size
        canvas = np.full((H, W, 3), BACKGROUND, np.uint8)
        planes = self._frustum_planes()
        K = self._Kc
        items = []
        for i, q in enumerate(self._quads):
            if np.dot(np.cross(q.u, q.v), cam_E - q.origin) <= 0:
                continue  # back face
            base = self._quads[q.base]
            dist = float(np.linalg.norm(base.origin + (base.u + base.v) / 2 - cam_E))
            items.append((-dist, 0 if q.base == i else 1, i))
        items.sort()
        for _, _, i in items:
            q = self._quads[i]
            poly = q.corners @ R.T + t
            for n, c in planes:
                poly = _clip_polygon(poly, n, c)
                if len(poly) < 3:
                    break
            if len(poly) < 3:
                continue
            pix = (poly @ K.T)[:, :2] / poly[:, 2:3]
            bx0, by0 = np.floor(pix.min(axis=0)).astype(int)
            bx1, by1 = np.ceil(pix.max(axis=0)).astype(int) + 1
            bx0, by0 = max(bx0, 0), max(by0, 0)
            bx1, by1 = min(bx1, W), min(by1, H)
            if bx1 <= bx0 or by1 <= by0:
                continue
            self._draw_face(canvas, q.texture, R @ q.u, R @ q.v, R @ q.origin + t, pix, (bx0, by0, bx1, by1))
        return canvas

    def _draw_face(
        self,
        canvas: Image,
        tex_id: int,
        Ru: FloatArray,
        Rv: FloatArray,
        Ro: FloatArray,
        pix: FloatArray,
        box: tuple[int, int, int, int],
    ) -> None:
        pyr = self._pyramids[tex_id]
        h0, w0 = pyr[0].shape[:2]
        # Texel (s, r) of level 0 -> quad (a, b) = ((s + 0.5) / w0, (r + 0.5) / h0).
        A0 = np.array([[1.0 / w0, 0.0, 0.5 / w0], [0.0, 1.0 / h0, 0.5 / h0], [0.0, 0.0, 1.0]])
        H0 = self._Kc @ np.column_stack([Ru, Rv, Ro]) @ A0
        # Texels per pixel over the visible polygon picks the pyramid level (mip-mapping):
        # warpPerspective does not filter when it shrinks, which would alias.
        x, y = pix[:, 0], pix[:, 1]
        area_pix = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
        back = np.column_stack([pix, np.ones(len(pix))]) @ np.linalg.inv(H0).T
        st = back[:, :2] / back[:, 2:3]
        area_tex = 0.5 * abs(
            float(np.dot(st[:, 0], np.roll(st[:, 1], -1)) - np.dot(st[:, 1], np.roll(st[:, 0], -1)))
        )
        ratio = math.sqrt(area_tex / max(area_pix, 1e-9))
        level = 0 if ratio <= 1.0 else min(len(pyr) - 1, math.floor(math.log2(ratio) + 0.25))
        # pyrDown keeps texel s of level l at level-0 coordinate 2^l s.
        scale = float(2**level)
        H = H0 @ np.diag([scale, scale, 1.0])
        bx0, by0, bx1, by1 = box
        shift = np.array([[1.0, 0.0, -bx0], [0.0, 1.0, -by0], [0.0, 0.0, 1.0]])
        size = (bx1 - bx0, by1 - by0)
        warped = cv2.warpPerspective(
            pyr[level], shift @ H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        mask = np.zeros((size[1], size[0]), np.uint8)
        pts = np.round((pix - [bx0, by0]) * 16.0).astype(np.int32)
        cv2.fillConvexPoly(mask, pts, 255, lineType=cv2.LINE_8, shift=4)
        roi = canvas[by0:by1, bx0:bx1]
        cv2.copyTo(warped, mask, roi)

    def _ray_hits(self, T_E_C: FloatArray, pixels: FloatArray) -> FloatArray:
        """Nearest scene points (N, 3) in E seen at canvas pixels (N, 2); NaN where nothing is hit."""
        K = self._Kc
        d_C = np.column_stack(
            [(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(pixels))]
        )
        d = d_C @ T_E_C[:3, :3].T
        c = T_E_C[:3, 3]
        best = np.full(len(pixels), np.inf)
        for q in self._quads:
            M = np.stack([np.broadcast_to(q.u, d.shape), np.broadcast_to(q.v, d.shape), -d], axis=-1)
            ok = np.abs(np.linalg.det(M)) > 1e-12
            sol = np.full((len(d), 3), np.nan)
            if ok.any():
                sol[ok] = np.linalg.solve(
                    M[ok], np.broadcast_to(c - q.origin, (int(ok.sum()), 3))[..., None]
                )[..., 0]
            a, b, s = sol[:, 0], sol[:, 1], sol[:, 2]
            hit = ok & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (s > 0)
            best = np.where(hit & (s < best), s, best)
        pts = c + d * best[:, None]
        pts[~np.isfinite(best)] = np.nan
        return np.asarray(pts, dtype=np.float64)

    def image_flow(self, T_E_C: FloatArray, T_E_C_prev: FloatArray) -> FloatArray:
        """Mean optical flow (2,) in pixels from the previous pose to this one, over a 3x3 grid."""
        W, H = self._canvas_size
        gx, gy = np.meshgrid(np.linspace(0.2, 0.8, 3) * W, np.linspace(0.2, 0.8, 3) * H)
        px = np.column_stack([gx.ravel(), gy.ravel()])
        P = self._ray_hits(T_E_C, px)
        good = np.all(np.isfinite(P), axis=1)
        if not good.any():
            return np.zeros(2)
        Pc = P[good] @ invert_transform(T_E_C_prev)[:3, :3].T + invert_transform(T_E_C_prev)[:3, 3]
        front = Pc[:, 2] > self.options.z_near
        if not front.any():
            return np.zeros(2)
        prev = (Pc[front] @ self._Kc.T)[:, :2] / Pc[front, 2:3]
        return np.asarray((px[good][front] - prev).mean(axis=0), dtype=np.float64)

    def view_depths(self, T_E_C: FloatArray, n: int = 7) -> FloatArray:
        """Depths (m, along the optical axis) of the scene at an ``n`` x ``n`` grid spread over the
        view from pose ``T_E_C`` (5 to 95 % of its width and height); NaN where no face is hit."""
        W, H = self._canvas_size
        gx, gy = np.meshgrid(np.linspace(0.05, 0.95, n) * W, np.linspace(0.05, 0.95, n) * H)
        P = self._ray_hits(T_E_C, np.column_stack([gx.ravel(), gy.ravel()]))
        return np.asarray((P - T_E_C[:3, 3]) @ T_E_C[:3, 2], dtype=np.float64)

    # ------------------------------------------------------------------ frames

    def exposure_gain(self, frame: int) -> float:
        """Auto-exposure gain of a frame (1.0 without drift)."""
        if self.options.exposure_drift <= 0:
            return 1.0
        z = float(np.sum(np.sin(2 * np.pi * self._exp_freq * frame + self._exp_phase))) / 2.0
        return math.exp(self.options.exposure_drift * z)

    def render(self, T_E_C: FloatArray, frame: int = 0, T_E_C_prev: FloatArray | None = None) -> Image:
        """The frame (H, W, 3) uint8 RGB seen from ``T_E_C`` (4, 4) at mid-exposure.

        ``T_E_C_prev``: the pose one frame interval earlier; it drives motion blur and rolling
        shutter (none without it). ``frame`` seeds the noise and the exposure drift.
        """
        if frame < 0:
            raise ArgumentError(f"frame: found {frame}; expected a frame index >= 0")
        opt = self.options
        canvas = self.ideal(T_E_C)
        flow = np.zeros(2)
        if T_E_C_prev is not None and (opt.motion_blur or opt.rolling_shutter):
            flow = self.image_flow(
                np.asarray(T_E_C, dtype=np.float64), check_transform("T_E_C_prev", T_E_C_prev)
            )
        if opt.motion_blur:
            blur = flow * opt.exposure_fraction
            length = float(np.linalg.norm(blur))
            if length >= 0.75:
                canvas = np.asarray(
                    cv2.filter2D(canvas, -1, _line_kernel(blur), borderType=cv2.BORDER_REPLICATE),
                    dtype=np.uint8,
                )
        img = self._distort(canvas, flow if opt.rolling_shutter else None)
        return self._photometric(img, frame)

    def _distort(self, canvas: Image, flow: FloatArray | None) -> Image:
        cam = self.camera
        if flow is not None and np.linalg.norm(flow) > 1e-6:
            if self._map_float is None:
                yy, xx = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float32)
                base = (xx, yy)
            else:
                base = self._map_float
            # Row v is read (v / (H-1) - 1/2) * readout later than the centre row; the scene
            # has moved on by that fraction of the inter-frame flow.
            rows = (np.arange(cam.height, dtype=np.float32) / (cam.height - 1) - 0.5)[:, None]
            delay = rows * self.options.readout_fraction
            mx = base[0] - (delay * flow[0]).astype(np.float32)
            my = base[1] - (delay * flow[1]).astype(np.float32)
            out = cv2.remap(canvas, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            return np.asarray(out, dtype=np.uint8)
        if self._map is None:
            return canvas
        out = cv2.remap(canvas, self._map[0], self._map[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return np.asarray(out, dtype=np.uint8)

    def _photometric(self, img: Image, frame: int) -> Image:
        opt = self.options
        gain = self.exposure_gain(frame)
        if not opt.noise and gain == 1.0 and opt.vignetting == 0.0:
            return img
        f = img.astype(np.float32)
        f *= self._vignette * np.float32(gain)
        if opt.noise:
            rng = np.random.default_rng([self.seed, 11, frame])
            sigma = np.sqrt(np.maximum(f, 0.0) * np.float32(opt.shot_noise) + np.float32(opt.read_noise**2))
            f += sigma * rng.standard_normal(f.shape, dtype=np.float32)
        return np.clip(f + 0.5, 0, 255).astype(np.uint8)


def _line_kernel(v: FloatArray) -> NDArray[np.float32]:
    """A normalised line kernel of direction and length ``v`` (pixels), centred so that the blur
    does not move the image (the truth pose is at mid-exposure)."""
    length = float(np.linalg.norm(v))
    half = math.ceil(length / 2) + 1
    size = 2 * half + 1
    k = np.zeros((size, size), np.float32)
    n = max(2, math.ceil(length * 4))
    for s in np.linspace(-0.5, 0.5, n):
        x, y = half + s * v[0], half + s * v[1]
        x0, y0 = math.floor(x), math.floor(y)
        fx, fy = x - x0, y - y0
        k[y0, x0] += (1 - fx) * (1 - fy)
        k[y0, x0 + 1] += fx * (1 - fy)
        k[y0 + 1, x0] += (1 - fx) * fy
        k[y0 + 1, x0 + 1] += fx * fy
    return k / k.sum()
