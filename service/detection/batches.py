"""Moving batches (paper §5.2.2): batch k of size B holds events k-B+1 … k, like a moving average.

One ring buffer of the last ``B_max`` per-event matrices (float32) serves every batch size.
Each batch keeps a float64 running sum updated in O(n_cells) per event
(``sum_B += R_k - R_{k-B}``), whatever B; the values added and later subtracted are the same
float32 numbers, and every ``refresh_every`` events the sums are recomputed from the ring in a
fixed order, so rounding drift stays bounded and the arithmetic sequence (hence the result,
bit for bit) depends only on the event sequence. Per-event scalar features (speed terms for the
improved indicator) ride along in the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass
class MovingBatches:
    """Ring buffer plus running sums (a thin holder; see the module notes).

    Attributes
    ----------
    batch_sizes : tuple of int
    ring : ndarray, shape (B_max, n_frequencies, n_positions), float32
    features : ndarray, shape (B_max, n_features), float64
    sums : ndarray, shape (n_batch_sizes, n_frequencies, n_positions), float64
    feature_sums : ndarray, shape (n_batch_sizes, n_features), float64
    count : int
        Events pushed so far.
    """

    batch_sizes: tuple[int, ...]
    ring: NDArray[np.float32]
    features: NDArray[np.float64]
    sums: NDArray[np.float64]
    feature_sums: NDArray[np.float64]
    count: int = 0
    refresh_every: int = 1000

    @classmethod
    def empty(
        cls, *, batch_sizes: tuple[int, ...], cell_shape: tuple[int, int], n_features: int
    ) -> MovingBatches:
        b_max = max(batch_sizes)
        return cls(
            batch_sizes=tuple(batch_sizes),
            ring=np.zeros((b_max, *cell_shape), dtype=np.float32),
            features=np.zeros((b_max, n_features)),
            sums=np.zeros((len(batch_sizes), *cell_shape)),
            feature_sums=np.zeros((len(batch_sizes), n_features)),
        )

    @property
    def b_max(self) -> int:
        return int(self.ring.shape[0])

    def push(self, matrix: NDArray[np.float64], feature: NDArray[np.float64]) -> None:
        """Add one event's matrix (rounded to float32) and feature vector."""
        new = np.asarray(matrix, dtype=np.float32)
        new64 = new.astype(np.float64)
        feat = np.asarray(feature, dtype=np.float64)
        k = self.count  # 0-based index of the new event
        for i, b in enumerate(self.batch_sizes):
            self.sums[i] += new64
            self.feature_sums[i] += feat
            if k >= b:
                old = (k - b) % self.b_max
                self.sums[i] -= self.ring[old].astype(np.float64)
                self.feature_sums[i] -= self.features[old]
        slot = k % self.b_max
        self.ring[slot] = new
        self.features[slot] = feat
        self.count = k + 1
        if self.count % self.refresh_every == 0:
            self.refresh()

    def refresh(self) -> None:
        """Recompute every running sum from the ring, oldest event first."""
        for i, b in enumerate(self.batch_sizes):
            n = min(b, self.count)
            slots = [(self.count - n + j) % self.b_max for j in range(n)]
            acc = np.zeros(self.sums.shape[1:])
            facc = np.zeros(self.feature_sums.shape[1:])
            for s in slots:
                acc += self.ring[s].astype(np.float64)
                facc += self.features[s]
            self.sums[i] = acc
            self.feature_sums[i] = facc

    def available(self, batch_index: int) -> bool:
        """Whether the batch holds its full B events."""
        return self.count >= self.batch_sizes[batch_index]

    def mean(self, batch_index: int) -> NDArray[np.float64]:
        """Batch mean of the matrices (Eq. 9 over the moving batch)."""
        return self.sums[batch_index] / self.batch_sizes[batch_index]

    def last(self, n: int) -> NDArray[np.float32]:
        """The last ``n`` matrices, oldest first, shape (n, n_frequencies, n_positions)."""
        slots = [(self.count - n + j) % self.b_max for j in range(n)]
        return self.ring[slots]


def direct_batch_mean(
    matrices: NDArray[np.float64], *, end: int, batch_size: int
) -> NDArray[np.float64]:
    """Reference: ``mean(matrices[end-B+1 : end+1])`` over float32-rounded matrices."""
    sel = np.asarray(matrices[end - batch_size + 1 : end + 1], dtype=np.float32).astype(np.float64)
    return sel.mean(axis=0)
