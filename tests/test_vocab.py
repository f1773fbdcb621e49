"""DBoW2 text vocabularies: known-answer clustering and idf, the file format, loading in ORB-SLAM3."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from softpipe.cli import app
from softpipe.errors import ArgumentError, VocabularyError
from softpipe.slam import vocab as V


def _clustered(
    rng: np.random.Generator, bases: np.ndarray, counts: list[int], flip: float = 0.1
) -> np.ndarray:
    """Descriptors around base patterns (uint8 (k, 32)); each bit flipped with probability ``flip``."""
    out = []
    for b, c in zip(bases, counts, strict=True):
        bits = np.unpackbits(np.repeat(b[None], c, 0), axis=1)
        bits ^= (rng.random(bits.shape) < flip).astype(np.uint8)
        out.append(np.packbits(bits, axis=1))
    return np.concatenate(out)


@pytest.fixture(scope="module")
def bases() -> np.ndarray:
    return np.random.default_rng(1).integers(0, 256, size=(3, 32), dtype=np.uint8)


def test_kmajority_recovers_majority_centroids_and_idf(bases: np.ndarray) -> None:
    rng = np.random.default_rng(0)
    # Four "images": word 0 in all four, word 1 in two, word 2 in one.
    docs = [
        _clustered(rng, bases[[0, 1, 2]], [40, 40, 40]),
        _clustered(rng, bases[[0, 1]], [40, 40]),
        _clustered(rng, bases[[0]], [40]),
        _clustered(rng, bases[[0]], [40]),
    ]
    voc = V.build_vocabulary(docs, k=3, levels=1, seed=3)
    assert voc.n_nodes == 3 and voc.is_leaf.all() and (voc.parent == 0).all()
    # With 10 % bit noise the bitwise majority of each cluster is its base pattern exactly.
    order = [int(np.argmin(np.bitwise_count(voc.descriptors ^ b).sum(1))) for b in bases]
    assert sorted(order) == [0, 1, 2]
    assert np.array_equal(voc.descriptors[order], bases)
    assert np.allclose(voc.weights[order], [np.log(4 / 4), np.log(4 / 2), np.log(4 / 1)], atol=1e-12)
    # transform(): a base descends to its own leaf (node ids are 1-based).
    assert V.transform(voc, bases).tolist() == [o + 1 for o in order]


def test_file_format_round_trip(tmp_path: Path, bases: np.ndarray) -> None:
    rng = np.random.default_rng(2)
    des = [
        _clustered(rng, np.random.default_rng(i).integers(0, 256, (9, 32), dtype=np.uint8), [30] * 9)
        for i in range(3)
    ]
    voc = V.build_vocabulary(des, k=3, levels=2, seed=0)
    path = V.write_text(voc, tmp_path / "voc.txt")
    text = path.read_text()
    lines = text.split("\n")
    assert lines[0] == "3 2 0 0"  # k L scoring=L1 weighting=TF-IDF
    assert not text.endswith("\n")
    assert len(lines) - 1 == voc.n_nodes == 3 + 9  # complete tree: sum of k^l for l = 1..L
    for i, line in enumerate(lines[1:], start=1):
        f = line.split()
        assert len(f) == 35
        parent, leaf = int(f[0]), int(f[1])
        assert 0 <= parent < i  # breadth first: parents come first
        assert all(0 <= int(x) <= 255 for x in f[2:34])
        assert (float(f[34]) > 0) == bool(leaf) or float(f[34]) == 0.0
    assert [int(ln.split()[1]) for ln in lines[1:]] == [0] * 3 + [1] * 9
    back = V.read_text(path)
    assert np.array_equal(back.parent, voc.parent) and np.array_equal(back.descriptors, voc.descriptors)
    assert np.allclose(back.weights, voc.weights, rtol=1e-5)
    assert (back.weights[~back.is_leaf] == 0).all() and (back.weights[back.is_leaf] >= 0).all()


def test_shipped_vocabulary_loads_in_orbslam3() -> None:
    pytest.importorskip("pyorbslam3")
    from softpipe.slam.orbslam3 import OrbSlam3Backend

    from .test_orbslam3 import intrinsics

    voc = V.read_text(V.DEFAULT_VOCABULARY)
    assert (voc.k, voc.L) == V.DEFAULT_SHAPE == (5, 6) and voc.weights[voc.is_leaf].max() > 0
    tr = OrbSlam3Backend().run([], intrinsics(320, 240), {})
    assert len(tr) == 0
    assert "Vocabulary loaded" in tr.info["log_tail"]
    assert tr.info["vocabulary"] == str(V.DEFAULT_VOCABULARY)


def test_orbslam3_refuses_bad_vocabulary_before_loading(tmp_path: Path) -> None:
    pytest.importorskip("pyorbslam3")
    from softpipe.slam.orbslam3 import OrbSlam3Backend

    from .test_orbslam3 import intrinsics

    bad = tmp_path / "voc.txt"
    bad.write_text("30 4 0 0\n0 1 " + "0 " * 32 + "0")
    with pytest.raises(VocabularyError, match=r"k 2\.\.20"):
        OrbSlam3Backend().run([], intrinsics(320, 240), {"vocabulary": bad})
    bad.write_text("10 4 0 0\n0 1 " + "0 " * 32 + "0\n")
    with pytest.raises(VocabularyError, match="ends with a newline"):
        OrbSlam3Backend().run([], intrinsics(320, 240), {"vocabulary": bad})
    with pytest.raises(VocabularyError, match="does not exist"):
        OrbSlam3Backend().run([], intrinsics(320, 240), {"vocabulary": tmp_path / "none.txt"})


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("10 4 0", "header '10 4 0'"),
        ("10 4 0 0\n0 1 " + "0 " * 32 + "0\n", "ends with a newline"),
        ("30 4 0 0", "out of range"),
        ("3 1 0 0\n0 1 1 2", "found 4 fields; expected 35"),
        ("3 1 0 0\n2 1 " + "0 " * 32 + "0", "parent 2; expected an earlier node id"),
        ("3 1 0 0\n0 1 " + "0 " * 31 + "300 0", "byte outside 0..255"),
        ("3 1 0 0\n0 1 " + "0 " * 31 + "x 0", "expected integers"),
    ],
)
def test_read_text_rejects(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "v.txt"
    p.write_text(text)
    with pytest.raises(VocabularyError, match=match):
        V.read_text(p)


def test_build_rejects_bad_arguments() -> None:
    ok = [np.zeros((20, 32), np.uint8)]
    with pytest.raises(ArgumentError, match=r"k: found 1; expected 2\.\.20"):
        V.build_vocabulary(ok, k=1)
    with pytest.raises(ArgumentError, match="levels: found 11"):
        V.build_vocabulary(ok, levels=11)
    with pytest.raises(ArgumentError, match=r"descriptor_sets\[0\]: found dtype float64"):
        V.build_vocabulary([np.zeros((20, 32))])
    with pytest.raises(VocabularyError, match="no ORB descriptors"):
        V.build_vocabulary([np.zeros((0, 32), np.uint8)])
    with pytest.raises(VocabularyError, match="only 3 ORB descriptors"):
        V.build_vocabulary([np.zeros((3, 32), np.uint8)], k=10)


def test_iter_images_rejects(tmp_path: Path) -> None:
    with pytest.raises(VocabularyError, match="no such file or folder"):
        list(V.iter_images([tmp_path / "missing.png.d"]))
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(VocabularyError, match=r"suffix '\.txt' is neither an image"):
        list(V.iter_images([tmp_path / "notes.txt"]))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(VocabularyError, match="folder holds no images"):
        list(V.iter_images([empty]))
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.raises(VocabularyError, match="cannot be read as an image"):
        list(V.iter_images([tmp_path / "broken.png"]))


def test_cli_vocab_build_and_info(tmp_path: Path) -> None:
    from skimage import data

    folder = tmp_path / "imgs"
    folder.mkdir()
    for name in ("camera", "coins", "brick"):
        cv2.imwrite(str(folder / f"{name}.png"), getattr(data, name)())
    out = tmp_path / "voc.txt"
    res = CliRunner().invoke(
        app, ["vocab", "build", str(folder), "--out", str(out), "--k", "4", "--levels", "2"]
    )
    assert res.exit_code == 0, res.output
    assert "warning: --levels 2" in res.stderr and "use --levels 5 or more" in res.stderr
    voc = V.read_text(out)
    assert (voc.k, voc.L, voc.n_nodes) == (4, 2, 4 + 16)
    res = CliRunner().invoke(app, ["vocab", "info", str(out)])
    info = json.loads(res.stdout.strip().splitlines()[-1])
    assert info["nodes"] == 20 and info["complete"] is True and info["words"] == 16
