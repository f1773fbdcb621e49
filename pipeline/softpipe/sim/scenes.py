"""Scenes for the simulator: planar textured quads in the scene frame E.

Frame E: metres, z up. A :class:`Quad` is the parallelogram ``origin + a u + b v`` for
``a, b`` in [0, 1]; it is seen from the side its normal ``u x v`` points to (back faces are
culled). Texel ``(s, r)`` (column, row; pixel centres at integers) of its texture of size
``w x h`` sits at ``a = (s + 0.5) / w, b = (r + 0.5) / h``, so the texture's outer edges
are the quad's edges.

Textures are photographs shipped inside scikit-image (``skimage.data``; the files live in
the installed package, nothing is downloaded), recoloured, cropped and laid out at random so
that the views are rich in ORB features and not repetitive. Every scene is a deterministic
function of its seed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache

import cv2
import numpy as np
from numpy.typing import NDArray

from softpipe.errors import ArgumentError, SimulationError

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]

# Images of skimage.data that ship inside the package (checked: none needs the network).
PHOTOS: tuple[str, ...] = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "hubble_deep_field",
    "immunohistochemistry",
    "retina",
    "coins",
    "camera",
    "moon",
    "page",
    "text",
    "clock",
    "colorwheel",
    "cell",
    "cat",
)
SURFACES: tuple[str, ...] = ("brick", "gravel", "grass")
# The room keeps x < FREE_X_MAX, |y| < FREE_Y_MAX (m) free of furniture: the robots' space.
FREE_X_MAX, FREE_Y_MAX = 1.6, 2.0


@dataclass(frozen=True)
class Quad:
    """A textured parallelogram ``origin + a u + b v`` in E (metres); ``base`` is the index of
    the quad it is glued onto (itself when free-standing), which fixes the painter's order of
    decals."""

    origin: FloatArray
    u: FloatArray
    v: FloatArray
    texture: int
    base: int

    @property
    def normal(self) -> FloatArray:
        n = np.cross(self.u, self.v)
        return np.asarray(n / np.linalg.norm(n), dtype=np.float64)

    @property
    def corners(self) -> FloatArray:
        """The four corners (4, 3) in E: origin, +u, +u+v, +v."""
        o, u, v = self.origin, self.u, self.v
        return np.stack([o, o + u, o + u + v, o + v])

    def point(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """Points (N, 3) in E at quad coordinates a, b (N,)."""
        return np.asarray(
            self.origin + np.multiply.outer(a, self.u) + np.multiply.outer(b, self.v), dtype=np.float64
        )


@dataclass(frozen=True)
class Board:
    """A printed checkerboard: inner-corner grid ``pattern`` = (cols, rows) as OpenCV counts
    it, square size in metres and the inner corners (cols*rows, 3) in E, row-major."""

    pattern: tuple[int, int]
    square_m: float
    corners_E: FloatArray


@dataclass
class Scene:
    """Quads, their textures (H, W, 3) uint8 RGB, and the checkerboards they hold."""

    name: str
    quads: list[Quad] = field(default_factory=list)
    textures: list[Image] = field(default_factory=list)
    boards: list[Board] = field(default_factory=list)
    # Where a camera may be: inside ``free_space`` (lo, hi corners in E) and outside every
    # obstacle (axis-aligned boxes (lo, hi) in E, conservative for rotated furniture).
    free_space: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-1e9,) * 3, (1e9,) * 3)
    obstacles: list[tuple[FloatArray, FloatArray]] = field(default_factory=list)

    def blocked(self, points_E: FloatArray, margin_m: float = 0.05) -> NDArray[np.bool_]:
        """True for points (N, 3) in E outside the free space or within ``margin_m`` of an obstacle."""
        p = np.asarray(points_E, dtype=np.float64).reshape(-1, 3)
        lo, hi = np.asarray(self.free_space[0]), np.asarray(self.free_space[1])
        out = np.any((p < lo + margin_m) | (p > hi - margin_m), axis=1)
        for blo, bhi in self.obstacles:
            out |= np.all((p > blo - margin_m) & (p < bhi + margin_m), axis=1)
        return np.asarray(out)

    def add(
        self, origin: FloatArray, u: FloatArray, v: FloatArray, texture: Image, base: int | None = None
    ) -> int:
        """Append a quad with its own texture; returns its index."""
        o, uu, vv = (np.asarray(x, dtype=np.float64) for x in (origin, u, v))
        if np.linalg.norm(np.cross(uu, vv)) < 1e-9:
            raise ArgumentError(
                f"scene '{self.name}': quad edges u={uu}, v={vv} are parallel; expected a plane"
            )
        self.textures.append(np.ascontiguousarray(texture))
        idx = len(self.quads)
        self.quads.append(Quad(o, uu, vv, len(self.textures) - 1, idx if base is None else base))
        return idx

    def add_facing(
        self, origin: FloatArray, u: FloatArray, v: FloatArray, toward: FloatArray, texture: Image
    ) -> int:
        """Append a quad whose front side faces the point ``toward`` (mirrors u if needed)."""
        o, uu, vv = (np.asarray(x, dtype=np.float64) for x in (origin, u, v))
        if np.dot(np.cross(uu, vv), np.asarray(toward) - o) < 0:
            o, uu = o + uu, -uu
        return self.add(o, uu, vv, texture)


# ----------------------------------------------------------------------------- textures


@cache
def _photo(name: str) -> Image:
    try:
        import skimage.data
    except ImportError as err:  # the photographs ship with the optional 'sim' extra
        raise SimulationError(
            "scenes: scikit-image is not installed; expected the 'sim' extra (pip install 'softpipe[sim]')"
        ) from err

    loader: Callable[[], NDArray[np.generic]] = getattr(skimage.data, name)
    img = np.asarray(loader())
    if img.dtype != np.uint8:
        img = (255 * (img.astype(np.float64) / max(float(img.max()), 1e-9))).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    out = np.ascontiguousarray(img[:, :, :3])
    out.setflags(write=False)
    return out


def _tint(img: Image, rng: np.random.Generator, strength: float = 0.5) -> Image:
    gain = 1.0 + strength * (rng.random(3) - 0.5)
    return np.clip(img.astype(np.float32) * gain.astype(np.float32), 0, 255).astype(np.uint8)


def _surface(rng: np.random.Generator, width: int, height: int) -> Image:
    """A tiled, tinted natural surface (brick / gravel / grass) with random flips per tile."""
    src = _photo(SURFACES[int(rng.integers(len(SURFACES)))])
    tile = cv2.resize(src, (256, 256), interpolation=cv2.INTER_AREA)
    tint = (0.45 + 0.55 * rng.random(3)).astype(np.float32)
    ny, nx = -(-height // 256), -(-width // 256)
    rows = []
    for _ in range(ny):
        row = [tile[:: int(rng.choice([-1, 1])), :: int(rng.choice([-1, 1]))] for _ in range(nx)]
        rows.append(np.concatenate(row, axis=1))
    big = np.concatenate(rows, axis=0)[:height, :width]
    # A smooth brightness gradient (walls are not evenly lit), separable in x and y, folded with
    # the tint into one multiply per channel.
    a, b = rng.normal(0, 0.15, 2)
    gx = (a * (np.arange(width, dtype=np.float32) / max(width, 1) - 0.5)).astype(np.float32)
    gy = (b * (np.arange(height, dtype=np.float32) / max(height, 1) - 0.5)).astype(np.float32)
    shade = 1.0 + gy[:, None] + gx[None, :]
    out = np.empty((height, width, 3), np.uint8)
    for c in range(3):
        out[:, :, c] = np.clip(big[:, :, c] * (shade * tint[c]), 0, 255)
    return out


def _paste_photos(tex: Image, rng: np.random.Generator, count: int, size_frac: tuple[float, float]) -> Image:
    """Paste ``count`` random photographs (random crop, size, tint, flip) onto ``tex`` in place."""
    h, w = tex.shape[:2]
    for _ in range(count):
        img = _photo(PHOTOS[int(rng.integers(len(PHOTOS)))])
        ih, iw = img.shape[:2]
        cw, ch = int(iw * rng.uniform(0.6, 1.0)), int(ih * rng.uniform(0.6, 1.0))
        x0, y0 = int(rng.integers(0, iw - cw + 1)), int(rng.integers(0, ih - ch + 1))
        crop = img[y0 : y0 + ch, x0 : x0 + cw]
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        side = rng.uniform(*size_frac) * min(h, w)
        scale = side / max(ch, cw)
        tw, th = max(8, min(w, int(cw * scale))), max(8, min(h, int(ch * scale)))
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC
        resized = np.asarray(cv2.resize(np.ascontiguousarray(crop), (tw, th), interpolation=interp), np.uint8)
        patch = _tint(resized, rng, 0.4)
        px, py = int(rng.integers(0, w - tw + 1)), int(rng.integers(0, h - th + 1))
        tex[py : py + th, px : px + tw] = patch
    return tex


def _texture_size(width_m: float, height_m: float, texel_m: float, cap: int = 2048) -> tuple[int, int]:
    s = max(width_m, height_m) / texel_m
    k = min(1.0, cap / s)
    return max(16, round(width_m / texel_m * k)), max(16, round(height_m / texel_m * k))


def checkerboard_texture(cols: int, rows: int, texels_per_square: int) -> tuple[Image, int]:
    """A printed board of ``cols x rows`` inner corners with one white square of margin.

    Returns the texture and the margin in squares; the board has (cols+1) x (rows+1) squares.
    """
    nx, ny, m = cols + 1, rows + 1, 1
    sq = texels_per_square
    jj, ii = np.mgrid[0 : (ny + 2 * m) * sq, 0 : (nx + 2 * m) * sq]
    cx, cy = ii // sq - m, jj // sq - m
    inside = (cx >= 0) & (cx < nx) & (cy >= 0) & (cy < ny)
    black = inside & ((cx + cy) % 2 == 0)
    img = np.where(black, 20, 235).astype(np.uint8)
    return np.repeat(img[:, :, None], 3, axis=2), m


# ----------------------------------------------------------------------------- builders


def _box(
    scene: Scene,
    rng: np.random.Generator,
    center_xy: tuple[float, float],
    size: tuple[float, float, float],
    yaw: float,
    texel_m: float,
) -> None:
    """Four sides and the top of a box standing on the floor, textures facing outwards."""
    sx, sy, sz = size
    c, s = np.cos(yaw), np.sin(yaw)
    ex, ey = np.array([c, s, 0.0]) * sx, np.array([-s, c, 0.0]) * sy
    ez = np.array([0.0, 0.0, sz])
    o = np.array([center_xy[0], center_xy[1], 0.0]) - ex / 2 - ey / 2
    center = o + ex / 2 + ey / 2 + ez / 2
    faces = [(o, ex, ez), (o + ey, ex, ez), (o, ey, ez), (o + ex, ey, ez), (o + ez, ex, ey)]
    corners = np.array([o + a * ex + b * ey + cz * ez for a in (0, 1) for b in (0, 1) for cz in (0, 1)])
    scene.obstacles.append((corners.min(axis=0), corners.max(axis=0)))
    for origin, u, v in faces:
        tw, th = _texture_size(float(np.linalg.norm(u)), float(np.linalg.norm(v)), texel_m, cap=1024)
        tex = _surface(rng, tw, th)
        _paste_photos(tex, rng, int(rng.integers(1, 3)), (0.5, 0.9))
        # Mirror the orientation test: the centre of the box must be behind the face.
        toward = 2 * (origin + u / 2 + v / 2) - center
        scene.add_facing(origin, u, v, toward, tex)


def room_scene(seed: int, size_m: tuple[float, float, float] = (8.0, 6.0, 3.0)) -> Scene:
    """A furnished room centred on the origin of E, floor at z = 0, of ``size_m`` (x, y, z).

    Walls, floor and ceiling carry tiled surfaces with photographs (posters, rugs); boxes of
    table / shelf / cabinet size stand along the walls and in the far part of the room,
    keeping the space x < FREE_X_MAX, |y| < FREE_Y_MAX free for the robot and its reach.
    """
    lx, ly, lz = size_m
    if min(size_m) < 2.0:
        raise ArgumentError(f"room size_m: found {size_m}; expected every side >= 2 m")
    rng = np.random.default_rng([seed, 101])
    scene = Scene("room")
    inside = np.array([0.0, 0.0, lz / 2])
    x0, y0 = -lx / 2, -ly / 2
    texel = 0.004
    planes = [
        ((x0, y0, 0.0), (lx, 0, 0), (0, ly, 0)),  # floor
        ((x0, y0, lz), (lx, 0, 0), (0, ly, 0)),  # ceiling
        ((x0, y0, 0.0), (lx, 0, 0), (0, 0, lz)),  # wall y = -ly/2
        ((x0, -y0, 0.0), (lx, 0, 0), (0, 0, lz)),  # wall y = +ly/2
        ((x0, y0, 0.0), (0, ly, 0), (0, 0, lz)),  # wall x = -lx/2
        ((-x0, y0, 0.0), (0, ly, 0), (0, 0, lz)),  # wall x = +lx/2
    ]
    for i, (o, u, v) in enumerate(planes):
        wm, hm = float(np.linalg.norm(u)), float(np.linalg.norm(v))
        tw, th = _texture_size(wm, hm, texel)
        tex = _surface(rng, tw, th)
        n_posters = int(wm * hm / (1.2 if i >= 2 else 2.5))
        _paste_photos(tex, rng, n_posters, (0.15, 0.45) if i >= 2 else (0.1, 0.25))
        scene.add_facing(np.array(o, float), np.array(u, float), np.array(v, float), inside, tex)
    # Furniture: a few along each wall, some in the far half; sizes of tables and cabinets.
    spots: list[tuple[float, float, tuple[float, float, float]]] = []
    for _ in range(80):
        if len(spots) >= 11:
            break
        x = rng.uniform(x0 + 0.5, -x0 - 0.5)
        y = rng.uniform(y0 + 0.5, -y0 - 0.5)
        size = (rng.uniform(0.4, 1.2), rng.uniform(0.4, 0.9), rng.uniform(0.5, 1.9))
        reach = float(np.hypot(size[0], size[1])) / 2  # any yaw stays within this radius
        if x - reach < FREE_X_MAX and abs(y) - reach < FREE_Y_MAX:
            continue  # keep the robot's space free
        if any(np.hypot(x - a, y - b) < 1.1 for a, b, _ in spots):
            continue
        spots.append((x, y, size))
    for x, y, size in spots:
        _box(scene, rng, (x, y), size, rng.uniform(-0.4, 0.4), texel * 0.75)
    scene.free_space = ((x0, y0, 0.0), (-x0, -y0, lz))
    return scene


def cage_scene(
    seed: int, side_m: float = 0.75, board: tuple[int, int] = (9, 6), square_m: float = 0.025
) -> Scene:
    """The lab set-up: a cube cage of ``side_m`` whose floor (z = 0) carries printed boards.

    E has its origin at the centre of the cage floor, z up; the top plane is z = side_m.
    The floor is a textured mat with photographs; four checkerboards of ``board`` inner
    corners and ``square_m`` squares lie on it, one per quadrant, slightly rotated. The cage
    stands in a lab room (4 x 4 x 2.6 m) whose walls carry photographs.
    """
    if side_m <= 0.2:
        raise ArgumentError(f"cage side_m: found {side_m}; expected > 0.2 m")
    rng = np.random.default_rng([seed, 202])
    scene = Scene("cage")
    h = side_m / 2
    tw, th = _texture_size(side_m, side_m, 0.0004)
    floor_tex = _surface(rng, tw, th)
    _paste_photos(floor_tex, rng, 14, (0.12, 0.3))
    floor = scene.add(np.array([-h, -h, 0.0]), np.array([side_m, 0, 0]), np.array([0, side_m, 0]), floor_tex)
    cols, rows = board
    tex, margin = checkerboard_texture(cols, rows, 64)
    bw, bh = (cols + 1 + 2 * margin) * square_m, (rows + 1 + 2 * margin) * square_m
    if bw > h or np.hypot(bw, bh) > side_m / 2 * 1.05:
        raise ArgumentError(
            f"cage board {board} x {square_m} m: does not fit a quadrant of a {side_m} m floor"
        )
    for qx in (-1, 1):
        for qy in (-1, 1):
            yaw = rng.uniform(-0.25, 0.25) + (np.pi if rng.random() < 0.5 else 0.0)
            c, s = np.cos(yaw), np.sin(yaw)
            u = np.array([c, s, 0.0]) * bw
            v = np.array([-s, c, 0.0]) * bh
            slack = max(0.0, h - np.hypot(bw, bh)) / 2
            center = np.array(
                [qx * h / 2 + rng.uniform(-slack, slack), qy * h / 2 + rng.uniform(-slack, slack), 0.0]
            )
            origin = center - u / 2 - v / 2 + np.array([0.0, 0.0, 0.0005])
            q = scene.add(origin, u, v, tex, base=floor)
            w_t, h_t = tex.shape[1], tex.shape[0]
            sq = tex.shape[1] // (cols + 1 + 2 * margin)
            ii, jj = np.meshgrid(np.arange(cols), np.arange(rows))
            # Inner corner (i, j) is the texel edge at (margin + 1 + i) squares: a = that / width.
            a = ((margin + 1 + ii.ravel()) * sq) / w_t
            b = ((margin + 1 + jj.ravel()) * sq) / h_t
            scene.boards.append(Board(board, square_m, scene.quads[q].point(a, b)))
    scene.free_space = ((-h, -h, 0.0), (h, h, side_m))
    # The lab around the cage.
    room = (4.0, 4.0, 2.6)
    inside = np.array([0.0, 0.0, 1.0])
    rx, ry, rz = room[0] / 2, room[1] / 2, room[2]
    walls = [
        ((-rx, -ry, -0.01), (2 * rx, 0, 0), (0, 2 * ry, 0)),
        ((-rx, -ry, 0.0), (2 * rx, 0, 0), (0, 0, rz)),
        ((-rx, ry, 0.0), (2 * rx, 0, 0), (0, 0, rz)),
        ((-rx, -ry, 0.0), (0, 2 * ry, 0), (0, 0, rz)),
        ((rx, -ry, 0.0), (0, 2 * ry, 0), (0, 0, rz)),
    ]
    for wo, wu, wv in walls:
        wu_a, wv_a = np.array(wu, float), np.array(wv, float)
        tw, th = _texture_size(float(np.linalg.norm(wu_a)), float(np.linalg.norm(wv_a)), 0.004)
        wtex = _surface(rng, tw, th)
        _paste_photos(wtex, rng, 10, (0.15, 0.4))
        scene.add_facing(np.array(wo, float), wu_a, wv_a, inside, wtex)
    return scene
