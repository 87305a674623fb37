"""Global image descriptors for loop-closure pairs, learnt from the map's own photos.

No pretrained weights can be downloaded here, so the vocabulary is a k-means codebook of
the map's own RootSIFT descriptors, and each photo becomes a VLAD vector (residuals to the
words, intra-normalised, signed square root, L2). Similar places give similar vectors
whatever their order in the capture, which is what windowed pairs miss: the walk returning
to where it started. The index is saved in the bundle (retrieval.npz) and reused by grow.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

NUM_WORDS = 64
SAMPLE_PER_IMAGE = 300  # descriptors per photo used to learn the words
MAX_SAMPLE = 60_000


KMEANS_ITERATIONS = 15


def kmeans(data: np.ndarray, k: int, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """(k, D) centres of the (N, D) float32 rows: k-means++ seeding, then Lloyd's
    iterations, every distance as a matrix product (BLAS). scipy's kmeans2 computes them
    one by one: on 60,000 descriptors and 64 words it took 17.8 s of one core, the whole
    retrieval stage of a 300-photo build; this takes 1-2.3 s, with the same error
    (bench/results/matching.json `retrieval_words`). An emptied cluster keeps its centre."""
    data = np.ascontiguousarray(data, np.float32)
    n = len(data)
    sq = np.einsum("ij,ij->i", data, data)

    def sq_dist(c: np.ndarray) -> np.ndarray:  # (n,) squared distances to one centre
        return np.maximum(sq - 2.0 * (data @ c) + float(c @ c), 0.0)

    centres = np.empty((k, data.shape[1]), np.float32)
    centres[0] = data[rng.integers(n)]
    d2 = sq_dist(centres[0])
    for c in range(1, k):
        total = float(d2.sum())
        pick = rng.choice(n, p=d2 / total) if total > 0 else rng.integers(n)
        centres[c] = data[pick]
        d2 = np.minimum(d2, sq_dist(centres[c]))
    for _ in range(iterations):
        # nearest centre: the largest x.c - |c|^2 / 2
        assign = np.argmax(data @ centres.T - 0.5 * np.einsum("ij,ij->i", centres, centres), axis=1)
        order = np.argsort(assign, kind="stable")
        counts = np.bincount(assign, minlength=k)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        full = counts > 0
        sums = np.add.reduceat(data[order], starts[full], axis=0)
        moved = sums / counts[full, None]
        if np.array_equal(moved, centres[full]):
            break
        centres[full] = moved
    return centres


def _as_float(desc: np.ndarray) -> np.ndarray:
    d = desc.astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    return d


@dataclass
class RetrievalIndex:
    words: np.ndarray  # (K, 128) float32
    names: list[str]
    vectors: np.ndarray  # (N, K*128) float32, one unit row per photo

    @classmethod
    def learn(cls, descriptors: list[np.ndarray], seed: int = 0) -> RetrievalIndex:
        rng = np.random.default_rng(seed)
        per = max(20, min(SAMPLE_PER_IMAGE, MAX_SAMPLE // max(1, len(descriptors))))
        sample = []
        for d in descriptors:
            take = rng.choice(len(d), size=min(per, len(d)), replace=False) if len(d) else []
            sample.append(d[take])
        data = _as_float(np.concatenate(sample))
        k = min(NUM_WORDS, max(2, len(data) // 20))
        words = kmeans(data, k, KMEANS_ITERATIONS, rng)
        return cls(words.astype(np.float32), [], np.zeros((0, k * 128), np.float32))

    def describe(self, desc: np.ndarray) -> np.ndarray:
        """VLAD vector of one photo's descriptors."""
        k = len(self.words)
        d = _as_float(desc)
        if len(d) == 0:
            return np.zeros(k * 128, np.float32)
        # nearest word by dot product: both sides are unit vectors
        assign = np.argmax(d @ self.words.T, axis=1)
        v = np.zeros((k, 128), np.float32)
        np.add.at(v, assign, d - self.words[assign])
        v /= np.linalg.norm(v, axis=1, keepdims=True) + 1e-12  # intra-normalisation
        v = v.ravel()
        v = np.sign(v) * np.sqrt(np.abs(v))  # burstiness: repeated texture counts less
        return v / (np.linalg.norm(v) + 1e-12)

    def add(self, names: list[str], descriptors: list[np.ndarray]) -> None:
        vecs = np.stack([self.describe(d) for d in descriptors]) if descriptors else None
        if vecs is not None:
            self.vectors = np.concatenate([self.vectors, vecs]) if len(self.names) else vecs
            self.names = list(self.names) + list(names)

    def scores(self, vectors: np.ndarray) -> np.ndarray:
        """(M, N) cosine similarities of M query vectors to the indexed photos."""
        return np.asarray(vectors, np.float32) @ self.vectors.T

    def save(self, path: str | os.PathLike) -> None:
        tmp = f"{os.fspath(path)}.tmp.npz"
        np.savez_compressed(tmp, words=self.words, names=np.array(self.names), vectors=self.vectors)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> RetrievalIndex:
        with np.load(path) as z:
            return cls(z["words"], [str(n) for n in z["names"]], z["vectors"])
