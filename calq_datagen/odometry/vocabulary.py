"""A small DBoW2 ORB vocabulary built from a sequence's own frames, and its text format.

ORB-SLAM3 needs a DBoW2 vocabulary of binary ORB descriptors (the official ``ORBvoc.txt``, 139 MB,
is trained on a large image collection and gives better relocalisation and loop closure). When
it is not available, :func:`build_vocabulary` makes a small one: hierarchical k-medians in
Hamming space (k-means++ seeding, assignment by Hamming distance, the bitwise majority as the
median), ``k`` children per node and ``L`` levels, as DBoW2's ``TemplatedVocabulary::create``
does; leaf weights are the inverse document frequency ``log(N_docs / n_docs(word))`` (TF-IDF
weighting, L1 scoring).

DBoW2 text format (``TemplatedVocabulary::saveToTextFile`` / ``loadFromTextFile``)::

    k L scoring weighting                      header: 4 integers
    parent_id is_leaf b0 b1 ... b31 weight     one line per node except the root (id 0);
    ...                                        node ids are 1, 2, ... in line order

``b0 .. b31`` are the descriptor bytes (0..255); internal nodes have weight 0. The file is
written without a trailing newline, since DBoW2's reader would turn an empty last line into
an extra node.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calq_common.atomic import atomic_write_text
from calq_common.errors import CalqError
from calq_common.pixels import to_gray
from calq_common.progress import Progress

DESCRIPTOR_BYTES = 32
SCORING_L1 = 0
WEIGHTING_TF_IDF = 0
DEFAULT_K = 10
DEFAULT_LEVELS = 5
DEFAULT_FEATURES = 1000
_MAX_ITER = 20
_CHECK_LINES = 2000


class VocabularyError(CalqError, ValueError):
    """A file given as an ORB vocabulary is missing or not in the DBoW2 text format."""


@dataclass(frozen=True, eq=False)
class Vocabulary:
    """A DBoW2 vocabulary tree; node 0 is the root.

    Attributes:
        k: branching factor; L: depth (levels below the root).
        parent: (n,) int64 parent id of each node (``parent[0] = -1``), parents before children.
        descriptors: (n, 32) uint8 node centres (the root's is zeros).
        is_leaf: (n,) bool, True for words.
        weights: (n,) float64 word weights (idf); 0 for internal nodes.
        scoring, weighting: DBoW2 enum values (0, 0: L1 norm, TF-IDF).
    """

    k: int
    L: int
    parent: np.ndarray
    descriptors: np.ndarray
    is_leaf: np.ndarray
    weights: np.ndarray
    scoring: int = SCORING_L1
    weighting: int = WEIGHTING_TF_IDF

    @property
    def n_nodes(self) -> int:
        return len(self.parent)

    @property
    def n_words(self) -> int:
        return int(self.is_leaf.sum())

    def children(self, node: int) -> np.ndarray:
        """Ids of the children of ``node``, in id order."""
        return np.flatnonzero(self.parent == node)

    def _children_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Children of every node: ``kids[start[n]:start[n + 1]]`` (ids in id order)."""
        kids = np.argsort(self.parent[1:], kind="stable") + 1
        start = np.searchsorted(self.parent[kids], np.arange(self.n_nodes + 1))
        return kids, start

    def transform(self, descriptors: np.ndarray) -> np.ndarray:
        """Word node id of each descriptor ``(N, 32) uint8`` by DBoW2's greedy descent.

        At each level the nearest child wins (the first one on ties), until a leaf.
        """
        packed = _packed(np.asarray(descriptors, dtype=np.uint8).reshape(-1, DESCRIPTOR_BYTES))
        centres = _packed(self.descriptors)
        kids, start = self._children_table()
        node = np.zeros(len(packed), dtype=np.int64)
        active = np.flatnonzero(~self.is_leaf[node])
        while len(active):
            order = active[np.argsort(node[active], kind="stable")]
            parents, first = np.unique(node[order], return_index=True)
            for p, sel in zip(parents, np.split(order, first[1:]), strict=True):
                ch = kids[start[p] : start[p + 1]]
                d = _hamming(packed[sel], centres[ch])
                node[sel] = ch[np.argmin(d, axis=1)]
            active = active[~self.is_leaf[node[active]]]
        return node


def _packed(descriptors: np.ndarray) -> np.ndarray:
    """(N, 32) uint8 descriptors -> (N, 4) uint64 words, for fast Hamming distances."""
    return np.ascontiguousarray(descriptors, dtype=np.uint8).view(np.uint64)


def _hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances (Na, Nb) int64 between packed descriptors (Na, 4) and (Nb, 4)."""
    return np.bitwise_count(a[:, None, :] ^ b[None, :, :]).sum(axis=2, dtype=np.int64)


def _seed_kmeanspp(packed: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most ``k`` distinct k-means++ seeds among the rows of ``packed``."""
    first = int(rng.integers(len(packed)))
    seeds = [first]
    d_min = _hamming(packed, packed[[first]])[:, 0].astype(np.float64)
    while len(seeds) < k:
        p = d_min**2
        total = p.sum()
        if total <= 0:  # all remaining descriptors coincide with a seed
            break
        nxt = int(rng.choice(len(packed), p=p / total))
        seeds.append(nxt)
        d_min = np.minimum(d_min, _hamming(packed, packed[[nxt]])[:, 0])
    return np.asarray(seeds)


def _majority(bits: np.ndarray) -> np.ndarray:
    """Bitwise majority (the Hamming median) of bit rows (n, 256) uint8, packed (4,) uint64."""
    return _packed(np.packbits(bits.mean(axis=0) > 0.5)[None, :])[0]


def _kmedians(
    packed: np.ndarray, bits: np.ndarray, k: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Cluster descriptors into at most ``k`` groups in Hamming space (Lloyd iterations).

    Args:
        packed: (N, 4) uint64 descriptors; bits: the same as (N, 256) uint8 bits.

    Returns the centres (c, 4) uint64 (bitwise majority of each group) and the group label
    (N,) of each descriptor. Empty groups are dropped.
    """
    centres = packed[_seed_kmeanspp(packed, k, rng)]
    labels = np.full(len(packed), -1)
    for _ in range(_MAX_ITER):
        new = np.argmin(_hamming(packed, centres), axis=1)
        if np.array_equal(new, labels):
            break
        used, labels = np.unique(new, return_inverse=True)
        centres = np.stack([_majority(bits[labels == c]) for c in range(len(used))])
    return centres, labels


def build_vocabulary(
    descriptors_per_image: Sequence[np.ndarray],
    k: int = DEFAULT_K,
    L: int = DEFAULT_LEVELS,
    seed: int = 0,
) -> Vocabulary:
    """Train a DBoW2 vocabulary tree by hierarchical k-medians.

    Args:
        descriptors_per_image: one (n_i, 32) uint8 ORB descriptor array per training image (the
            images are the documents of the idf weights).
        k: branching factor (2..20); L: levels (1..10), DBoW2's limits.
        seed: seed of the k-means++ draws.
    """
    if not 2 <= k <= 20 or not 1 <= L <= 10:
        raise VocabularyError(f"expected 2 <= k <= 20 and 1 <= L <= 10, got k={k}, L={L}")
    arrays = [
        np.asarray(d, dtype=np.uint8).reshape(-1, DESCRIPTOR_BYTES) for d in descriptors_per_image
    ]
    if sum(len(a) for a in arrays) < k:
        raise VocabularyError(
            f"expected at least k={k} ORB descriptors to build a vocabulary, got "
            f"{sum(len(a) for a in arrays)} (images without texture?)"
        )
    desc = np.concatenate(arrays)
    packed = _packed(desc)
    bits = np.unpackbits(desc, axis=1)
    rng = np.random.default_rng(seed)
    parent: list[int] = [-1]
    centres: list[np.ndarray] = [np.zeros(DESCRIPTOR_BYTES // 8, dtype=np.uint64)]
    # Breadth first, so that every parent precedes its children (as the text format needs).
    queue: list[tuple[int, np.ndarray, int]] = [(0, np.arange(len(desc)), 0)]
    head = 0
    while head < len(queue):
        node, members, level = queue[head]
        head += 1
        if len(members) <= k:  # DBoW2's trivial case: one cluster per descriptor
            child_centres, labels = packed[members], np.arange(len(members))
        else:
            child_centres, labels = _kmedians(packed[members], bits[members], k, rng)
        for c in range(len(child_centres)):
            parent.append(node)
            centres.append(child_centres[c])
            group = members[labels == c]
            if level + 1 < L and len(group) > 1:
                queue.append((len(parent) - 1, group, level + 1))
    parent_arr = np.asarray(parent, dtype=np.int64)
    has_child = np.zeros(len(parent_arr), dtype=bool)
    has_child[parent_arr[1:]] = True
    node_desc = np.stack(centres).view(np.uint8).reshape(-1, DESCRIPTOR_BYTES)
    vocab = Vocabulary(
        k=k,
        L=L,
        parent=parent_arr,
        descriptors=node_desc,
        is_leaf=~has_child,
        weights=np.zeros(len(parent_arr)),
    )
    return _with_idf(vocab, arrays)


def _with_idf(vocab: Vocabulary, arrays: Sequence[np.ndarray]) -> Vocabulary:
    """The vocabulary with leaf weights ``log(N_docs / n_docs(word))`` (0 for unseen words)."""
    n_docs = np.zeros(vocab.n_nodes)
    for a in arrays:
        if len(a):
            n_docs[np.unique(vocab.transform(a))] += 1
    weights = np.zeros(vocab.n_nodes)
    seen = vocab.is_leaf & (n_docs > 0)
    weights[seen] = np.log(len(arrays) / n_docs[seen])
    return Vocabulary(
        k=vocab.k,
        L=vocab.L,
        parent=vocab.parent,
        descriptors=vocab.descriptors,
        is_leaf=vocab.is_leaf,
        weights=weights,
        scoring=vocab.scoring,
        weighting=vocab.weighting,
    )


def orb_descriptors(image: np.ndarray, n_features: int = DEFAULT_FEATURES) -> np.ndarray:
    """ORB descriptors (n, 32) uint8 of one image with ORB-SLAM's pyramid (8 levels, 1.2)."""
    orb = cv2.ORB.create(nfeatures=n_features, scaleFactor=1.2, nlevels=8, fastThreshold=20)
    _, desc = orb.detectAndCompute(to_gray(image), None)
    return np.zeros((0, DESCRIPTOR_BYTES), np.uint8) if desc is None else desc


def vocabulary_text(vocab: Vocabulary) -> str:
    """The vocabulary in DBoW2's text format (no trailing newline)."""
    lines = [f"{vocab.k} {vocab.L} {vocab.scoring} {vocab.weighting}"]
    for node in range(1, vocab.n_nodes):
        body = " ".join(str(int(b)) for b in vocab.descriptors[node])
        weight = f"{vocab.weights[node]:.6g}" if vocab.is_leaf[node] else "0"
        lines.append(f"{vocab.parent[node]} {int(vocab.is_leaf[node])} {body} {weight}")
    return "\n".join(lines)


def write_vocabulary(path: str | Path, vocab: Vocabulary) -> Path:
    """Write ``vocab`` to ``path`` atomically (temp name, then rename)."""
    return atomic_write_text(path, vocabulary_text(vocab))


def read_vocabulary(path: str | Path) -> Vocabulary:
    """Read a whole DBoW2 text vocabulary (small ones; the official file takes a while)."""
    p = check_vocabulary(path)
    lines = p.read_text(encoding="ascii").splitlines()
    k, L, scoring, weighting = (int(v) for v in lines[0].split())
    rows = [ln.split() for ln in lines[1:] if ln.strip()]
    parent = np.array([-1] + [int(r[0]) for r in rows], dtype=np.int64)
    is_leaf = np.array([False] + [r[1] != "0" for r in rows])
    desc = np.zeros((len(parent), DESCRIPTOR_BYTES), dtype=np.uint8)
    if rows:
        desc[1:] = np.array([[int(v) for v in r[2:-1]] for r in rows], dtype=np.uint8)
    weights = np.array([0.0] + [float(r[-1]) for r in rows])
    return Vocabulary(k, L, parent, desc, is_leaf, weights, scoring, weighting)


def _check_node_line(line: str, node: int, p: Path) -> None:
    parts = line.split()
    where = f"{p}: line {node + 1}"
    if len(parts) != 3 + DESCRIPTOR_BYTES:
        raise VocabularyError(
            f"{where}: expected 'parent is_leaf <32 descriptor bytes> weight' "
            f"({3 + DESCRIPTOR_BYTES} fields), got {len(parts)} fields; not a DBoW2 ORB vocabulary"
        )
    try:
        parent, leaf = int(parts[0]), int(parts[1])
        values = [int(v) for v in parts[2:-1]]
        weight = float(parts[-1])
    except ValueError as exc:
        raise VocabularyError(
            f"{where}: expected integers and a weight, got {line[:40]!r}"
        ) from exc
    if not 0 <= parent < node or leaf not in (0, 1):
        raise VocabularyError(
            f"{where}: expected a parent id below {node} and is_leaf 0 or 1, "
            f"got {parent} and {leaf}"
        )
    if min(values) < 0 or max(values) > 255 or not math.isfinite(weight):
        raise VocabularyError(f"{where}: expected descriptor bytes 0..255 and a finite weight")


def check_vocabulary(path: str | Path) -> Path:
    """Check that ``path`` is a DBoW2 ORB text vocabulary; return it as a Path.

    Checks the header against DBoW2's limits and the layout of the first nodes and of the
    last one (a full parse of the official 139 MB file would take long). Raises
    :class:`VocabularyError` naming the file otherwise.
    """
    p = Path(path)
    if not p.is_file():
        raise VocabularyError(f"{p}: vocabulary file not found")
    try:
        with p.open("rb") as f:
            head = f.read(1 << 20)
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 4096))
            tail = f.read()
    except OSError as exc:
        raise VocabularyError(f"{p}: cannot read vocabulary ({exc.strerror})") from exc
    try:
        text = head.decode("ascii")
        tail_text = tail.decode("ascii")
    except UnicodeDecodeError as exc:
        raise VocabularyError(
            f"{p}: expected a DBoW2 ORB vocabulary in text format (ORBvoc.txt), got binary data"
        ) from exc
    lines = text.split("\n")
    if size > len(head):
        lines = lines[:-1]  # the last one may be cut by the read
    header = lines[0].split()
    try:
        k, L, scoring, weighting = (int(v) for v in header)
    except ValueError:
        raise VocabularyError(
            f"{p}: expected a DBoW2 header 'k L scoring weighting' (4 integers), got "
            f"{lines[0][:40]!r}; not an ORB vocabulary"
        ) from None
    if not (2 <= k <= 20 and 1 <= L <= 10 and 0 <= scoring <= 5 and 0 <= weighting <= 3):
        raise VocabularyError(
            f"{p}: header {lines[0]!r} is out of DBoW2's range "
            "(2 <= k <= 20, 1 <= L <= 10, scoring 0..5, weighting 0..3)"
        )
    nodes = [ln for ln in lines[1 : 1 + _CHECK_LINES] if ln.strip()]
    if not nodes:
        raise VocabularyError(f"{p}: expected node lines after the header, found none")
    for i, ln in enumerate(nodes, start=1):
        _check_node_line(ln, i, p)
    last = [ln for ln in tail_text.split("\n") if ln.strip()][-1]
    if len(last.split()) != 3 + DESCRIPTOR_BYTES:
        raise VocabularyError(f"{p}: the last line is not a vocabulary node (truncated file?)")
    return p


MAX_TRAINING_FRAMES = 40
VOCABULARY_PREFIX = "calq-orbvoc"


def _writable(folder: Path) -> bool:
    """A folder we may write into: it exists, is writable, and is not marked read-only."""
    try:
        mode = folder.stat().st_mode
    except OSError:
        return False
    return folder.is_dir() and os.access(folder, os.W_OK) and bool(mode & 0o222)


@dataclass(frozen=True)
class TreeParams:
    """The vocabulary tree built from a sequence: branching ``k``, depth ``L``, ORB features
    per image ``n_features`` and at most ``max_frames`` training frames."""

    k: int = DEFAULT_K
    L: int = DEFAULT_LEVELS
    n_features: int = DEFAULT_FEATURES
    max_frames: int = MAX_TRAINING_FRAMES


def ensure_vocabulary(
    frames: Sequence,
    rectify: Callable[[Any], tuple[np.ndarray, np.ndarray]],
    key: str,
    folders: Sequence[Path],
    tree: TreeParams = TreeParams(),
    progress: Progress | None = None,
) -> Path:
    """A vocabulary built from ``frames``, cached as ``<folder>/calq-orbvoc-<hash>.txt``.

    Args:
        frames: the sequence's frames (objects with ``frame_id``); at most
            ``tree.max_frames`` evenly spaced ones are used, left and right image each a
            document.
        rectify: frame -> the rectified (left, right) images ORB-SLAM3 will see.
        key: text that, with the frame ids and the tree parameters, identifies the result
            (for example the calibration's JSON and the rectification alpha).
        folders: where to look for and write the cache, first choice first (next to the
            sequence, then the output folder); read-only folders are skipped for writing.
        progress: called with 1 per training frame when the vocabulary is built.
    """
    k, L, n_features = tree.k, tree.L, tree.n_features
    idx = np.unique(np.linspace(0, len(frames) - 1, min(tree.max_frames, len(frames))).round())
    chosen = [frames[int(i)] for i in idx]
    ident = json.dumps(
        {"key": key, "frames": [f.frame_id for f in chosen], "k": k, "L": L, "n": n_features}
    )
    digest = hashlib.sha256(ident.encode("utf-8")).hexdigest()[:16]
    name = f"{VOCABULARY_PREFIX}-k{k}L{L}-{digest}.txt"
    for folder in folders:
        cached = Path(folder) / name
        if cached.is_file():
            try:
                return check_vocabulary(cached)
            except VocabularyError:
                continue  # a damaged cache is rebuilt
    target = next((Path(f) for f in folders if _writable(Path(f))), None)
    if target is None:
        raise VocabularyError(
            f"no writable folder for the vocabulary cache among {', '.join(map(str, folders))}"
        )
    docs = []
    for f in chosen:
        left, right = rectify(f)
        docs += [orb_descriptors(left, n_features), orb_descriptors(right, n_features)]
        if progress is not None:
            progress(1)
    vocab = build_vocabulary(docs, k=k, L=L, seed=0)
    return write_vocabulary(target / name, vocab)
