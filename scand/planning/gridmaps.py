"""A configuration map given as an array: hand-made maps for tests and figures.

:class:`GridMaps` implements :class:`~scand.planning.interface.Maps` over a grayscale map
``f`` of shape ``(n_angles, n)`` (rows: angles ``−π + i·2π/n_angles``; columns: steps); a
cell is reachable where ``f > 0``. Between rows it reads like the planners do
(:func:`scand.planning.sampling.sample_columns`): the map *is* that continuous function, so
``value_at`` is exact for it. It has no arm: ``q`` is None.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scand.planning.interface import MapValue
from scand.planning.sampling import sample_columns


class GridMaps:
    """An array-backed map; ``f`` ``(n_angles, n)`` in [0, 1], 0 = unreachable."""

    def __init__(self, f: ArrayLike) -> None:
        arr = np.array(f, dtype=float)
        if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] < 1:
            raise ValueError(f"GridMaps: expected f of shape (n_angles, n), got {arr.shape}")
        if not np.all(np.isfinite(arr)) or arr.min() < 0.0 or arr.max() > 1.0:
            raise ValueError("GridMaps: f must be finite and in [0, 1]")
        arr.setflags(write=False)
        self.f = arr
        self.valid = arr > 0.0
        self.valid.setflags(write=False)

    @property
    def n_angles(self) -> int:
        return self.f.shape[0]

    def __len__(self) -> int:
        return self.f.shape[1]

    def _range(self, j0: int, j1: int) -> slice:
        if not 0 <= j0 <= j1 <= len(self):
            raise IndexError(f"GridMaps: columns {j0}..{j1} outside 0..{len(self)}")
        return slice(j0, j1)

    def columns(self, j0: int, j1: int) -> NDArray[np.float64]:
        return self.f[:, self._range(j0, j1)]

    def valid_columns(self, j0: int, j1: int) -> NDArray[np.bool_]:
        return self.valid[:, self._range(j0, j1)]

    def value_at(self, theta: float, j: int) -> MapValue:
        sl = self._range(j, j + 1)
        f, ok = sample_columns(self.f[:, sl], self.valid[:, sl], np.array([theta]))
        return MapValue(float(f[0]), float(f[0]), None, bool(ok[0]))
