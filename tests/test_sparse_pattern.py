import numpy as np

from sqp_formation.sparse_pattern import PatternBuilder


def test_explicit_zeros_stay_in_the_pattern():
    b = PatternBuilder(3, 3)
    t = b.add(np.array([[0, 1], [2, 2]]), np.array([[0, 2], [1, 2]]))
    M, idx = b.build()
    assert M.nnz == 4  # all zeros, none dropped
    M.data[idx[t]] = [[1.0, 0.0], [0.0, 4.0]]
    assert M.nnz == 4
    dense = M.toarray()
    assert dense[0, 0] == 1.0 and dense[2, 2] == 4.0


def test_index_maps_address_the_right_entries():
    rng = np.random.default_rng(3)
    b = PatternBuilder(6, 5)
    blocks = []
    for _ in range(4):
        rows = rng.integers(0, 6, size=(2, 3))
        cols = rng.integers(0, 5, size=(2, 3))
        blocks.append((rows, cols, b.add(rows, cols)))
    M, idx = b.build()
    for rows, cols, tok in blocks:
        M.data[:] = 0.0
        vals = rng.normal(size=rows.shape)
        # duplicates inside a block would overwrite each other; keep unique entries
        keys = rows * 5 + cols
        _, first = np.unique(keys.ravel(), return_index=True)
        M.data[idx[tok].ravel()[first]] = vals.ravel()[first]
        dense = M.toarray()
        for k in first:
            assert dense[rows.ravel()[k], cols.ravel()[k]] == vals.ravel()[k]


def test_upper_triangular_mirrors_lower_entries():
    b = PatternBuilder(3, 3, upper_triangular=True)
    t = b.add([2, 0], [0, 2])
    M, idx = b.build()
    assert M.nnz == 1
    assert np.all(idx[t] == idx[t][0])
