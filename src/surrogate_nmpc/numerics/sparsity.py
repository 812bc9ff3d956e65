"""Column colouring of sparse Jacobians: columns that share no row can be seeded with one tangent."""

from __future__ import annotations

import numpy as np


def shared_rows(pattern: np.ndarray) -> np.ndarray:
    """For a boolean (rows, columns) pattern, which pairs of columns have a nonzero in a common row."""
    p = np.asarray(pattern, dtype=float)
    return (p.T @ p) > 0


def greedy_colouring(conflicts: np.ndarray) -> np.ndarray:
    """The smallest colour for each column in turn that none of its conflicting columns has."""
    colours = np.full(len(conflicts), -1)
    for d in range(len(conflicts)):
        taken = set(colours[conflicts[d] & (colours >= 0)].tolist())
        colours[d] = next(c for c in range(len(conflicts)) if c not in taken)
    return colours
