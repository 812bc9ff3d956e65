"""Named blocks of an NLP (x, u, parameters, auxiliary variables) laid end to end in the solver's flat vector."""

from __future__ import annotations

import math

import numpy as np


def as_block(value, shape) -> np.ndarray:
    """`value` broadcast to `shape`, as floats in the order of the flat vector."""
    return np.broadcast_to(np.asarray(value, dtype=float), shape).ravel()


class BlockLayout:
    """Where each named block of the given shapes lies in the flat vector: in the order given, end to end."""

    def __init__(self, shapes: dict[str, tuple[int, ...]]):
        self.shapes = {name: tuple(shape) for name, shape in shapes.items()}
        self.slices, offset = {}, 0
        for name, shape in self.shapes.items():
            self.slices[name] = slice(offset, offset + math.prod(shape))
            offset += math.prod(shape)
        self.size = offset

    def pack(self, values: dict[str, np.ndarray], base: np.ndarray | None = None) -> np.ndarray:
        """The flat vector of `values` by name. With a `base` (a vector that starts with these blocks), the
        blocks `values` lacks keep its entries; without one, every block must be given."""
        vector = np.zeros(self.size) if base is None else np.array(base, dtype=float)
        for name, where in self.slices.items():
            if base is None or name in values:
                vector[where] = as_block(values[name], self.shapes[name])
        return vector

    def unpack(self, vector: np.ndarray) -> dict[str, np.ndarray]:
        """Each block of `vector` (which may go on past the blocks), in its shape."""
        return {
            name: np.asarray(vector[where]).reshape(self.shapes[name]) for name, where in self.slices.items()
        }
