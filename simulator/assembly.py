"""Finite-element bookkeeping: degrees of freedom with a position, triplet assembly, banded storage.

Every degree of freedom (DOF) gets a position along the line ``x`` [m]; sorting the DOFs by
position gives a narrow band for a one-dimensional structure (beam, track, piers), so the fixed
effective stiffness of the time integrator can be factorised and solved in ``O(n b)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass
class Assembler:
    """Collects DOFs (with positions) and element matrices as triplets.

    A thin mutable holder used while building a structure; the result is frozen by
    :func:`finish`.
    """

    positions_m: list[float] = field(default_factory=list)
    kinds: list[str] = field(default_factory=list)
    _rows: list[IntArray] = field(default_factory=list)
    _cols: list[IntArray] = field(default_factory=list)
    _k: list[FloatArray] = field(default_factory=list)
    _m: list[FloatArray] = field(default_factory=list)
    _c: list[FloatArray] = field(default_factory=list)

    def add_dof(self, *, position_m: float, kind: str) -> int:
        """Create a DOF at ``position_m`` [m] and return its index."""
        self.positions_m.append(float(position_m))
        self.kinds.append(kind)
        return len(self.positions_m) - 1

    def add_block(
        self,
        dofs: list[int] | IntArray,
        *,
        stiffness: FloatArray | None = None,
        mass: FloatArray | None = None,
        damping: FloatArray | None = None,
    ) -> None:
        """Add an element block on ``dofs``; an index of -1 is a fixed (removed) DOF."""
        d = np.asarray(dofs, dtype=np.int64)
        keep = d >= 0
        if not keep.any():
            return
        dk = d[keep]
        rows = np.repeat(dk, dk.size)
        cols = np.tile(dk, dk.size)
        zero = np.zeros((d.size, d.size))
        for store, mat in ((self._k, stiffness), (self._m, mass), (self._c, damping)):
            block = zero if mat is None else np.asarray(mat, dtype=np.float64)
            store.append(block[np.ix_(keep, keep)].ravel())
        self._rows.append(rows)
        self._cols.append(cols)


@dataclass(frozen=True)
class AssembledMatrices:
    """Dense-free result of an assembly, DOFs renumbered by position.

    Attributes
    ----------
    positions_m : ndarray, shape (n,)
        Position of each DOF along the line (sorted). [m]
    kinds : tuple of str, length n
    stiffness, mass, damping : ndarray, shape (bandwidth + 1, n)
        Symmetric matrices in lower banded storage: ``band[k, j] = A[j + k, j]``.
        [N/m], [kg], [N s/m] (rotational DOFs in the consistent SI combinations)
    bandwidth : int
    old_to_new : ndarray of int, shape (n,)
        New index of each DOF in creation order.
    """

    positions_m: FloatArray
    kinds: tuple[str, ...]
    stiffness: FloatArray
    mass: FloatArray
    damping: FloatArray
    bandwidth: int
    old_to_new: IntArray

    @property
    def n_dofs(self) -> int:
        return int(self.positions_m.size)


def finish(asm: Assembler) -> AssembledMatrices:
    """Renumber the DOFs by position and convert the triplets to banded storage."""
    n = len(asm.positions_m)
    pos = np.asarray(asm.positions_m)
    order = np.argsort(pos, kind="stable")
    old_to_new = np.empty(n, dtype=np.int64)
    old_to_new[order] = np.arange(n)
    rows = old_to_new[np.concatenate(asm._rows)]
    cols = old_to_new[np.concatenate(asm._cols)]
    lower = rows >= cols
    bw = int(np.max(rows[lower] - cols[lower])) if lower.any() else 0
    bands = []
    for store in (asm._k, asm._m, asm._c):
        vals = np.concatenate(store)
        band = np.zeros((bw + 1, n))
        np.add.at(band, (rows[lower] - cols[lower], cols[lower]), vals[lower])
        bands.append(band)
    return AssembledMatrices(
        positions_m=pos[order],
        kinds=tuple(asm.kinds[i] for i in order),
        stiffness=bands[0],
        mass=bands[1],
        damping=bands[2],
        bandwidth=bw,
        old_to_new=old_to_new,
    )


def band_to_dense(band: FloatArray) -> FloatArray:
    """Expand a symmetric lower-banded matrix, shape (b + 1, n), to dense (n, n)."""
    b1, n = band.shape
    out = np.zeros((n, n))
    for k in range(b1):
        idx = np.arange(n - k)
        out[idx + k, idx] = band[k, : n - k]
        out[idx, idx + k] = band[k, : n - k]
    return out
