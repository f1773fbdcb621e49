"""ORB vocabularies in DBoW2's text format, the format ORB-SLAM3's ``loadFromTextFile`` reads.

A vocabulary is a tree of binary ORB descriptors built by hierarchical k-majority clustering
(k-medians in Hamming space: each centroid is the bitwise majority of its cluster's descriptors;
k-means++ seeding). Its leaves are the visual words; each carries the inverse document frequency
``log(N_images / n_i)`` (``n_i`` = training images holding that word), used by TF-IDF scoring.

The text file (DBoW2 ``TemplatedVocabulary::saveToTextFile`` / ORB-SLAM3 ``loadFromTextFile``):

- first line ``k L scoring weighting`` (softpipe writes scoring 0 = L1 norm, weighting 0 = TF-IDF);
- then one line per node except the root, breadth first, so a parent precedes its children:
  ``parent_id is_leaf d0 d1 ... d31 weight`` with the 32 descriptor bytes as decimal integers and
  node ids counted in line order from 1 (the root is node 0);
- no newline after the last node: the reader loops ``while (!f.eof())`` and would turn an empty
  last line into a bogus node whose parent is uninitialised.

The clustering is written here with numpy rather than taken from a library because neither OpenCV
nor scipy clusters binary descriptors under the Hamming metric with majority centroids, and DBoW2
itself has no Python binding among softpipe's dependencies.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from softpipe.errors import ArgumentError, VocabularyError

DESCRIPTOR_BYTES = 32  # ORB: 256 bits
SCORING_L1 = 0
WEIGHTING_TF_IDF = 0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
VIDEO_SUFFIXES = (".mp4", ".mkv", ".avi", ".mov", ".h264", ".264", ".webm")

#: The default vocabulary shipped with softpipe: k = 5, L = 6, trained by :func:`build_default` on
#: :func:`default_training_images` (docs/slam-backends.md: why this shape). ORB-SLAM3 matches
#: features inside the tree's nodes 4 levels above the leaves (its direct index), so a vocabulary
#: needs L >= 5 for that to narrow anything: with L = 4 every feature pair is compared and tracking
#: of a bending tip camera fails.
DEFAULT_SHAPE = (5, 6)
DEFAULT_VOCABULARY = Path(__file__).resolve().parents[1] / "data" / "orb_vocab_k5_L6.txt"

Progress = Callable[[str], None]


@dataclass(frozen=True)
class Vocabulary:
    """A DBoW2 vocabulary tree. Node 0 is the root and is not stored; arrays are over nodes 1..n.

    Attributes:
        k: branching factor; L: depth (levels below the root).
        scoring, weighting: DBoW2 enum values (0, 0 = L1 norm, TF-IDF).
        parent: int64 (n,), parent node id (0 = root) of node ``i + 1``.
        is_leaf: bool (n,).
        descriptors: uint8 (n, 32), the node centroids.
        weights: float64 (n,), idf weight of leaves, 0 for inner nodes.
    """

    k: int
    L: int
    scoring: int
    weighting: int
    parent: NDArray[np.int64]
    is_leaf: NDArray[np.bool_]
    descriptors: NDArray[np.uint8]
    weights: NDArray[np.float64]

    @property
    def n_nodes(self) -> int:
        """Nodes stored in the file (the root excluded)."""
        return int(self.parent.shape[0])

    @property
    def n_words(self) -> int:
        return int(self.is_leaf.sum())

    def children(self) -> list[NDArray[np.int64]]:
        """Child node ids of every node id 0..n (index 0 = root)."""
        order = np.argsort(self.parent, kind="stable")
        ids = order + 1
        bounds = np.searchsorted(self.parent[order], np.arange(self.n_nodes + 2))
        return [ids[bounds[i] : bounds[i + 1]] for i in range(self.n_nodes + 1)]


# ----------------------------------------------------------------------------- features


def orb_extractor(n_features: int = 1000) -> object:
    """cv2.ORB with ORB-SLAM's settings: 8 levels, scale 1.2, FAST threshold 20, 31-px patch.

    ``edgeThreshold=19`` matches ORB-SLAM's border (it pads by 19 px before its FAST grid).
    """
    import cv2

    return cv2.ORB_create(  # type: ignore[attr-defined]
        nfeatures=n_features,
        scaleFactor=1.2,
        nlevels=8,
        edgeThreshold=19,
        firstLevel=0,
        WTA_K=2,
        scoreType=cv2.ORB_HARRIS_SCORE,
        patchSize=31,
        fastThreshold=20,
    )


def orb_descriptors(gray: NDArray[np.uint8], n_features: int = 1000) -> NDArray[np.uint8]:
    """ORB descriptors, uint8 (n, 32), of a grayscale image; ORB-SLAM's fallback FAST threshold 7
    is used when threshold 20 finds fewer than half the features asked for (low-texture images)."""

    orb = orb_extractor(n_features)
    _, des = orb.detectAndCompute(gray, None)  # type: ignore[attr-defined]
    if des is None or len(des) < n_features // 2:
        orb.setFastThreshold(7)  # type: ignore[attr-defined]
        _, des = orb.detectAndCompute(gray, None)  # type: ignore[attr-defined]
    if des is None:
        return np.zeros((0, DESCRIPTOR_BYTES), np.uint8)
    return np.ascontiguousarray(des, dtype=np.uint8)


def iter_images(
    inputs: Sequence[Path | str], video_step: int = 10
) -> Iterator[tuple[str, NDArray[np.uint8]]]:
    """Yield ``(name, gray uint8 (H, W))`` from image files, image folders (sorted) and videos.

    Videos are decoded with PyAV, keeping every ``video_step``-th frame (neighbouring frames would
    repeat the same words and bias the idf weights).
    """
    import cv2

    if video_step < 1:
        raise ArgumentError(f"video_step: found {video_step}; expected >= 1")
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES + VIDEO_SUFFIXES)
            if not files:
                raise VocabularyError(
                    f"{path}: folder holds no images or videos ({', '.join(IMAGE_SUFFIXES + VIDEO_SUFFIXES)})"
                )
            yield from iter_images(files, video_step)
        elif path.suffix.lower() in IMAGE_SUFFIXES:
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise VocabularyError(f"{path}: cannot be read as an image")
            yield str(path), np.asarray(img, dtype=np.uint8)
        elif path.suffix.lower() in VIDEO_SUFFIXES:
            import av

            try:
                with av.open(str(path)) as container:
                    for i, frame in enumerate(container.decode(video=0)):
                        if i % video_step == 0:
                            yield f"{path}#{i}", np.asarray(frame.to_ndarray(format="gray"), np.uint8)
            except av.FFmpegError as err:
                raise VocabularyError(f"{path}: cannot be decoded as a video ({err})") from err
        elif not path.exists():
            raise VocabularyError(f"{path}: no such file or folder; expected a video, an image or a folder")
        else:
            raise VocabularyError(
                f"{path}: suffix {path.suffix!r} is neither an image ({', '.join(IMAGE_SUFFIXES)}) "
                f"nor a video ({', '.join(VIDEO_SUFFIXES)})"
            )


# ----------------------------------------------------------------------------- clustering


def _bits(des: NDArray[np.uint8]) -> NDArray[np.float32]:
    return np.unpackbits(des, axis=1).astype(np.float32)


def _hamming_to(bits: NDArray[np.float32], centers: NDArray[np.float32]) -> NDArray[np.float32]:
    """Hamming distances (n, k) between bit rows, via |a| + |b| - 2 a.b (one BLAS product)."""
    return bits.sum(1, keepdims=True) + centers.sum(1)[None, :] - 2.0 * (bits @ centers.T)


def _kmajority(
    bits: NDArray[np.float32], k: int, rng: np.random.Generator, max_iter: int
) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """Cluster bit rows (n, 256) into k groups; returns centroids (k, 256) in {0, 1} and labels (n,)."""
    n = bits.shape[0]
    # k-means++ seeding: next seed drawn with probability proportional to squared distance.
    centers = [int(rng.integers(n))]
    d2 = _hamming_to(bits, bits[centers[-1]][None, :])[:, 0] ** 2
    for _ in range(1, k):
        total = float(d2.sum())
        nxt = int(rng.choice(n, p=d2 / total)) if total > 0 else int(rng.integers(n))
        centers.append(nxt)
        d2 = np.minimum(d2, _hamming_to(bits, bits[nxt][None, :])[:, 0] ** 2)
    C = bits[centers].copy()
    labels = np.full(n, -1, np.int64)
    for _ in range(max_iter):
        dist = _hamming_to(bits, C)
        new = np.argmin(dist, axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
        counts = np.bincount(labels, minlength=k)
        sums = np.zeros_like(C)
        np.add.at(sums, labels, bits)
        for j in np.flatnonzero(counts == 0):
            # An empty cluster takes the point farthest from its centre, so k children survive.
            far = int(np.argmax(dist[np.arange(n), labels]))
            labels[far] = j
            counts = np.bincount(labels, minlength=k)
            sums = np.zeros_like(C)
            np.add.at(sums, labels, bits)
        # Bitwise majority; ties (exactly half) go to 0, as DBoW2's FORB::meanValue does.
        C = (sums > counts[:, None] / 2.0).astype(np.float32)
    return C, labels


def build_vocabulary(
    descriptor_sets: Sequence[NDArray[np.uint8]],
    k: int = 10,
    levels: int = 4,
    *,
    seed: int = 0,
    max_iter: int = 25,
    progress: Progress | None = None,
) -> Vocabulary:
    """Train a vocabulary from ORB descriptors, one uint8 (n_i, 32) array per training image.

    A node with at most ``k`` descriptors gets one child per descriptor (as DBoW2 does) and stops,
    so a tree is complete (``sum_{l=1..L} k**l`` nodes) only when the data are rich enough.
    Deterministic for a given ``seed``.
    """
    if not 2 <= k <= 20:
        raise ArgumentError(f"k: found {k}; expected 2..20 (ORB-SLAM3's loader refuses other values)")
    if not 1 <= levels <= 10:
        raise ArgumentError(
            f"levels: found {levels}; expected 1..10 (ORB-SLAM3's loader refuses other values)"
        )
    sets = [np.asarray(d) for d in descriptor_sets]
    for i, d in enumerate(sets):
        if d.dtype != np.uint8 or d.ndim != 2 or d.shape[1] != DESCRIPTOR_BYTES:
            raise ArgumentError(
                f"descriptor_sets[{i}]: found dtype {d.dtype} shape {d.shape}; expected uint8 (n, 32)"
            )
    sets = [d for d in sets if len(d)]
    if not sets:
        raise VocabularyError("no ORB descriptors to train on: every training image was empty or textureless")
    des = np.concatenate(sets)
    total = des.shape[0]
    if total < k:
        raise VocabularyError(f"only {total} ORB descriptors to train on; expected at least k = {k}")
    rng = np.random.default_rng(seed)
    bits = _bits(des)
    t0 = time.perf_counter()

    parent: list[int] = []
    leaf: list[bool] = []
    centroid: list[NDArray[np.float32]] = []
    # Breadth-first: each queue entry is (node id, level, member indices).
    queue: list[tuple[int, int, NDArray[np.int64]]] = [(0, 0, np.arange(total))]
    head = 0
    while head < len(queue):
        node, level, members = queue[head]
        head += 1
        if level == levels:
            continue
        sub = bits[members]
        if len(members) <= k:
            groups = [np.array([i]) for i in range(len(members))]
            C = sub
        else:
            C, labels = _kmajority(sub, k, rng, max_iter)
            groups = [np.flatnonzero(labels == j) for j in range(k)]
        for j, g in enumerate(groups):
            parent.append(node)
            centroid.append(C[j])
            leaf.append(level + 1 == levels or len(g) <= 1)
            if not leaf[-1]:
                queue.append((len(parent), level + 1, members[g]))
        if progress and level == 1 and node % max(1, k // 2) == 0:
            progress(f"vocab: clustered node {node} of level 1 ({time.perf_counter() - t0:.1f} s)")
    # A node with one descriptor has no children: it is a leaf even above level L.
    n = len(parent)
    vocab = Vocabulary(
        k=k,
        L=levels,
        scoring=SCORING_L1,
        weighting=WEIGHTING_TF_IDF,
        parent=np.asarray(parent, np.int64),
        is_leaf=np.asarray(leaf, bool),
        descriptors=np.packbits(np.asarray(centroid, np.uint8), axis=1),
        weights=np.zeros(n),
    )
    # idf from the words the finished tree assigns (the same greedy descent ORB-SLAM3 does at run
    # time), not from the clustering labels, so that training and use agree.
    n_docs = len(sets)
    doc_freq = np.zeros(n + 1, np.int64)
    for d in sets:
        doc_freq[np.unique(transform(vocab, d))] += 1
    weights = np.zeros(n)
    nodes = np.arange(1, n + 1)
    seen = vocab.is_leaf & (doc_freq[nodes] > 0)
    weights[seen] = np.log(n_docs / doc_freq[nodes][seen])
    if progress:
        progress(
            f"vocab: {n} nodes, {int(vocab.is_leaf.sum())} words from {total} descriptors of {n_docs} images "
            f"in {time.perf_counter() - t0:.1f} s"
        )
    return Vocabulary(
        vocab.k,
        vocab.L,
        vocab.scoring,
        vocab.weighting,
        vocab.parent,
        vocab.is_leaf,
        vocab.descriptors,
        weights,
    )


def transform(vocab: Vocabulary, descriptors: NDArray[np.uint8]) -> NDArray[np.int64]:
    """Node id (1..n) of the leaf each descriptor (uint8 (m, 32)) descends to, DBoW2-style: at every
    level the child at the smallest Hamming distance (the first on ties)."""
    des = np.asarray(descriptors, np.uint8)
    if des.ndim != 2 or des.shape[1] != DESCRIPTOR_BYTES:
        raise ArgumentError(f"descriptors: found shape {des.shape}; expected (m, 32) uint8")
    kids = vocab.children()
    width = max((len(c) for c in kids), default=0)
    table = np.zeros((vocab.n_nodes + 1, max(width, 1)), np.int64)  # 0 = no child
    for i, c in enumerate(kids):
        table[i, : len(c)] = c
    node_des = np.vstack([np.zeros((1, DESCRIPTOR_BYTES), np.uint8), vocab.descriptors])
    leaf = np.concatenate([[False], vocab.is_leaf])
    cur = np.zeros(len(des), np.int64)
    while True:
        active = np.flatnonzero(~leaf[cur] & (table[cur, 0] > 0))
        if active.size == 0:
            return cur
        cand = table[cur[active]]  # (a, width)
        dist = np.bitwise_count(des[active][:, None, :] ^ node_des[cand]).sum(axis=2, dtype=np.int64)
        dist[cand == 0] = np.iinfo(np.int64).max
        cur[active] = cand[np.arange(active.size), np.argmin(dist, axis=1)]


# ----------------------------------------------------------------------------- text file


def write_text(vocab: Vocabulary, path: Path | str) -> Path:
    """Write the DBoW2 text format (see the module docstring) atomically; returns the path."""
    from softpipe.sources.tables import atomic_path

    path = Path(path)
    lines = [f"{vocab.k} {vocab.L} {vocab.scoring} {vocab.weighting}"]
    for p, lf, d, w in zip(vocab.parent, vocab.is_leaf, vocab.descriptors, vocab.weights, strict=True):
        lines.append(f"{int(p)} {int(lf)} {' '.join(map(str, d.tolist()))} {float(w):.6g}")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines), encoding="ascii")  # no trailing newline, see module docstring
    return path


def read_text(path: Path | str) -> Vocabulary:
    """Parse a DBoW2 text vocabulary, checking what ORB-SLAM3's loader relies on."""
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as err:
        raise VocabularyError(f"{path}: cannot be read as an ASCII text vocabulary ({err})") from err
    if text.endswith("\n"):
        raise VocabularyError(
            f"{path}: ends with a newline; expected none (ORB-SLAM3 would read a bogus node)"
        )
    rows = text.split("\n")
    head = rows[0].split()
    if len(head) != 4 or not all(h.lstrip("-").isdigit() for h in head):
        raise VocabularyError(f"{path}:1: header {rows[0]!r}; expected 'k L scoring weighting' (4 integers)")
    k, L, scoring, weighting = map(int, head)
    if not (0 <= k <= 20 and 1 <= L <= 10 and 0 <= scoring <= 5 and 0 <= weighting <= 3):
        raise VocabularyError(
            f"{path}:1: header {rows[0]!r} out of range; "
            "expected k 0..20, L 1..10, scoring 0..5, weighting 0..3"
        )
    n = len(rows) - 1
    parent = np.zeros(n, np.int64)
    is_leaf = np.zeros(n, bool)
    des = np.zeros((n, DESCRIPTOR_BYTES), np.uint8)
    weights = np.zeros(n)
    for i, row in enumerate(rows[1:]):
        f = row.split()
        where = f"{path}:{i + 2}"
        if len(f) != DESCRIPTOR_BYTES + 3:
            raise VocabularyError(f"{where}: found {len(f)} fields; expected {DESCRIPTOR_BYTES + 3}")
        try:
            p, lf = int(f[0]), int(f[1])
            d = [int(x) for x in f[2 : 2 + DESCRIPTOR_BYTES]]
            w = float(f[-1])
        except ValueError as err:
            raise VocabularyError(f"{where}: {err}; expected integers and a float weight") from err
        if not 0 <= p <= i:
            raise VocabularyError(f"{where}: parent {p}; expected an earlier node id in 0..{i}")
        if lf not in (0, 1) or not all(0 <= x <= 255 for x in d):
            raise VocabularyError(f"{where}: is_leaf {lf} or a byte outside 0..255; expected 0/1 and bytes")
        parent[i], is_leaf[i], des[i], weights[i] = p, bool(lf), d, w
    return Vocabulary(k, L, scoring, weighting, parent, is_leaf, des, weights)


# ----------------------------------------------------------------------------- high level


def descriptors_of(
    images: Iterable[tuple[str, NDArray[np.uint8]]], n_features: int = 1000, progress: Progress | None = None
) -> list[NDArray[np.uint8]]:
    """ORB descriptors of each image, uint8 (n_i, 32) per image."""
    out = []
    for i, (name, img) in enumerate(images):
        out.append(orb_descriptors(img, n_features))
        if progress and i % 50 == 0:
            progress(f"vocab: features of image {i} ({name}): {len(out[-1])}")
    return out


#: ORB-SLAM3 groups a frame's features by their vocabulary node this many levels above the leaves
#: (``levelsup`` of its bag-of-words computation) and matches only within a group: a tree of at most
#: this many levels puts all features in the root's group.
SHALLOW_LEVELS = 4


def build_from_inputs(
    inputs: Sequence[Path | str],
    out: Path | str,
    k: int = 5,
    levels: int = 6,
    *,
    n_features: int = 1000,
    video_step: int = 10,
    seed: int = 0,
    progress: Progress | None = None,
) -> Vocabulary:
    """``softpipe vocab build``: ORB features of videos / images / folders -> vocabulary file ``out``."""
    sets = descriptors_of(iter_images(inputs, video_step), n_features, progress)
    vocab = build_vocabulary(sets, k, levels, seed=seed, progress=progress)
    write_text(vocab, out)
    return vocab


#: Real photographs shipped inside scikit-image (no download) that the default vocabulary is
#: trained on: people, animals, objects, textures, microscopy and astronomy, for diverse words.
SKIMAGE_PHOTOS: tuple[str, ...] = (
    "astronaut",
    "brick",
    "camera",
    "cat",
    "chelsea",
    "clock",
    "coffee",
    "coins",
    "grass",
    "gravel",
    "horse",
    "hubble_deep_field",
    "immunohistochemistry",
    "moon",
    "rocket",
    "cell",
)


def default_training_images(
    views_per_photo: int = 8, seed: int = 0
) -> Iterator[tuple[str, NDArray[np.uint8]]]:
    """Grayscale training views (name, uint8 (H, W)) of :data:`SKIMAGE_PHOTOS`.

    Each photograph gives ``views_per_photo`` views: the original and random perspective warps
    (scale 0.6-1.6, rotation up to 40 deg, tilt) resized to 640x480, so that the words cover the
    viewpoint and scale changes a bending tip camera sees. Needs scikit-image (the ``sim`` extra).
    """
    import cv2

    try:
        from skimage import data as skdata
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise VocabularyError(
            "the default training set needs scikit-image: pip install 'softpipe[sim]'"
        ) from err
    rng = np.random.default_rng(seed)
    for name in SKIMAGE_PHOTOS:
        img = np.asarray(getattr(skdata, name)())
        if img.ndim == 3:
            img = cv2.cvtColor(img[:, :, :3].astype(np.uint8), cv2.COLOR_RGB2GRAY)
        img = img.astype(np.uint8)
        h, w = img.shape
        yield f"{name}#0", np.asarray(cv2.resize(img, (640, 480), interpolation=cv2.INTER_AREA), np.uint8)
        src = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float32)
        for v in range(1, views_per_photo):
            s = rng.uniform(0.6, 1.6)
            a = np.deg2rad(rng.uniform(-40, 40))
            c, sn = np.cos(a), np.sin(a)
            ctr = np.array([320.0, 240.0])
            corners = (src - np.array([w / 2, h / 2])) * np.array([640 / w * s, 480 / h * s])
            corners = corners @ np.array([[c, -sn], [sn, c]]).T
            corners = corners + ctr + rng.normal(0, 40, size=(4, 2))  # tilt: perspective jitter
            H = cv2.getPerspectiveTransform(src, corners.astype(np.float32))
            view = cv2.warpPerspective(
                img, H, (640, 480), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
            )
            yield f"{name}#{v}", np.asarray(view, np.uint8)


def build_default(out: Path | str, progress: Progress | None = None) -> Vocabulary:
    """Rebuild the shipped vocabulary (:data:`DEFAULT_SHAPE`, seed 0) into ``out``."""
    sets = descriptors_of(default_training_images(), progress=progress)
    vocab = build_vocabulary(sets, *DEFAULT_SHAPE, seed=0, progress=progress)
    write_text(vocab, out)
    return vocab


def stderr_progress(msg: str) -> None:
    """A progress callback for command-line use (library functions never print on their own)."""
    sys.stderr.write(msg + "\n")
