"""Sparsity patterns fixed at setup, with index maps for value-only updates.

scipy.sparse drops explicit zeros in most operations, which would change the pattern when
a Jacobian entry happens to be zero (at rest, say). Terms therefore register their
structural entries here once; ``build`` returns a CSC matrix whose ``data`` array holds
every registered entry (zeros included) and, per term, the positions of its entries in
that array, shaped like the term's block. Each control step then writes values only:
``matrix.data[index] = values``.
"""

import numpy as np
import scipy.sparse as sp


class PatternBuilder:
    """Collect structural entries of an (n_rows, n_cols) matrix.

    Parameters
    ----------
    n_rows, n_cols : int
        Shape of the matrix.
    upper_triangular : bool
        Mirror entries below the diagonal to the upper triangle (OSQP's layout for P).
    """

    def __init__(self, n_rows: int, n_cols: int, upper_triangular: bool = False):
        self.shape = (int(n_rows), int(n_cols))
        self.upper = upper_triangular
        self._rows: list[np.ndarray] = []
        self._cols: list[np.ndarray] = []
        self._shapes: list[tuple[int, ...]] = []

    def add(self, rows, cols) -> int:
        """Register a block of entries; ``rows`` and ``cols`` broadcast to one shape.

        Returns a token; ``build()[1][token]`` is the index array of that shape.
        """
        r, c = np.broadcast_arrays(np.asarray(rows, dtype=np.int64), np.asarray(cols, np.int64))
        if r.size and (r.min() < 0 or r.max() >= self.shape[0] or c.min() < 0):
            raise IndexError(f"entry outside a {self.shape} matrix")
        if c.size and c.max() >= self.shape[1]:
            raise IndexError(f"entry outside a {self.shape} matrix")
        if self.upper:
            r, c = np.minimum(r, c), np.maximum(r, c)
        self._rows.append(r.ravel())
        self._cols.append(c.ravel())
        self._shapes.append(r.shape)
        return len(self._shapes) - 1

    def build(self) -> tuple[sp.csc_matrix, list[np.ndarray]]:
        """The CSC matrix with zero values and the index array of every registered block."""
        n_rows, n_cols = self.shape
        rows = np.concatenate(self._rows) if self._rows else np.zeros(0, np.int64)
        cols = np.concatenate(self._cols) if self._cols else np.zeros(0, np.int64)
        keys = cols * n_rows + rows  # column-major order is CSC order
        unique, inverse = np.unique(keys, return_inverse=True)
        u_rows, u_cols = unique % n_rows, unique // n_rows
        indptr = np.zeros(n_cols + 1, dtype=np.int64)
        np.add.at(indptr, u_cols + 1, 1)
        indptr = np.cumsum(indptr)
        matrix = sp.csc_matrix(
            (np.zeros(unique.size), u_rows.astype(np.int32), indptr.astype(np.int32)),
            shape=self.shape,
        )
        indices, start = [], 0
        for shape in self._shapes:
            size = int(np.prod(shape))
            indices.append(inverse[start : start + size].reshape(shape))
            start += size
        return matrix, indices
