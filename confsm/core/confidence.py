"""Confidence (paper section II-B, eq. 11-12).

An error `e` (control: `e_u = |Psi(s, ds) - u|`, eq. 8; prediction: `|Phi(s, u) - ds|`) is
mapped to `c = exp(-e^2 / (2 sigma^2))` (eq. 11) and accumulated as `C := (1 - alpha) C + alpha c`
(eq. 12), with `C[0] = 0`. `GlobalConfidence` keeps one value for the whole state space;
`ConfidenceMap` one per cell of a grid over the state range, where only the visited cell is updated.
"""

from __future__ import annotations

import itertools

import numpy as np


def normalised(e: float, sigma: float) -> float:
    """Eq. 11: an error in (0, inf) onto c in (0, 1]."""
    return float(np.exp(-(e**2) / (2.0 * sigma**2)))


class GlobalConfidence:
    """One representative confidence (the iCub experiment)."""

    def __init__(self) -> None:
        self.value = 0.0  # C[0] = 0

    def update(self, c: float, alpha: float) -> float:
        """Eq. 12; returns the new C."""
        self.value = (1.0 - alpha) * self.value + alpha * c
        return self.value


class ConfidenceMap:
    """Confidence per cell of a regular grid over `[low, high]` (James: 8x8 cells over the image).

    A state is in the cell whose index is `floor(grid * (s - low) / (high - low))`; states outside
    the range count in the nearest edge cell. Cells are addressed by index tuples; `visits` counts
    the valid samples taken from each cell (for coverage), whether or not C was updated.
    """

    def __init__(self, grid: list[int] | tuple[int, ...], low: np.ndarray, high: np.ndarray):
        self.grid = tuple(int(g) for g in grid)
        self.low, self.high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
        self.values = np.zeros(self.grid)  # C[0] = 0 everywhere
        self.visits = np.zeros(self.grid, dtype=np.int64)
        self._offsets = [d for d in itertools.product((-1, 0, 1), repeat=len(self.grid)) if any(d)]

    def cell(self, s: np.ndarray) -> tuple[int, ...]:
        g = np.asarray(self.grid)
        i = np.floor(g * (np.asarray(s, dtype=float) - self.low) / (self.high - self.low)).astype(int)
        return tuple(int(v) for v in np.clip(i, 0, g - 1))

    def centre(self, cell: tuple[int, ...]) -> np.ndarray:
        """The state at the centre of `cell`."""
        return self.low + (np.asarray(cell) + 0.5) * (self.high - self.low) / np.asarray(self.grid)

    def neighbours(self, cell: tuple[int, ...]) -> list[tuple[int, ...]]:
        """The cells sharing a face, edge or corner with `cell`, inside the grid (8 in the interior of a 2-D grid)."""
        out = []
        for d in self._offsets:
            n = tuple(c + o for c, o in zip(cell, d, strict=True))
            if all(0 <= v < g for v, g in zip(n, self.grid, strict=True)):
                out.append(n)
        return out

    def __getitem__(self, cell: tuple[int, ...]) -> float:
        return float(self.values[cell])

    def update(self, cell: tuple[int, ...], c: float, alpha: float) -> float:
        """Eq. 12 on one cell; returns its new C."""
        self.values[cell] = (1.0 - alpha) * self.values[cell] + alpha * c
        return float(self.values[cell])

    def visit(self, cell: tuple[int, ...]) -> None:
        self.visits[cell] += 1

    def index(self, cell: tuple[int, ...]) -> int:
        """The flat (row-major) index of `cell`, as stored with each sample."""
        return int(np.ravel_multi_index(cell, self.grid))

    def unravel(self, index: int) -> tuple[int, ...]:
        return tuple(int(v) for v in np.unravel_index(index, self.grid))

    def mean(self) -> float:
        return float(self.values.mean())

    def coverage(self, threshold: float = 0.5) -> float:
        """Share of cells whose confidence exceeds `threshold`."""
        return float((self.values > threshold).mean())

    def visited(self) -> float:
        """Share of cells with at least one valid sample."""
        return float((self.visits > 0).mean())
