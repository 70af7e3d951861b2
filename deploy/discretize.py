"""Seven ranges -> one tabular state index, shared by training, export and the car.

Each sensor's range is put into a bin by ``bin_edges`` (metres, ascending):
bin ``k`` holds ranges ``edges[k-1] <= r < edges[k]``, so ``len(edges) + 1``
bins per sensor. The state index is the bins read as a base-``B`` number with
sensor 0 (the rightmost, -75 deg) as the least significant digit:

    index = sum(bin[i] * B**i for i in range(7)),  B = len(edges) + 1

so a table has ``B**7`` rows (4 bins -> 16,384 states). The C header written by
the exporter implements the same rule on millimetres.

Greedy ties are broken towards the lowest action id (``np.argmax`` order:
FORWARD, STOP, LEFT, RIGHT), everywhere: Python, npz and C.
"""

from __future__ import annotations

import numpy as np

from echodrive.errors import ConfigError
from echodrive.layout import NUM_SENSORS

#: Default bin edges [m]: danger / near / mid / far.
DEFAULT_BIN_EDGES_M: tuple[float, ...] = (0.5, 1.0, 2.0)


def validate_edges(edges) -> np.ndarray:
    """Return edges as float32, or raise ConfigError naming what is wrong."""
    arr = np.asarray(edges, dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0:
        raise ConfigError(
            f"bin_edges must be a non-empty 1-D list of metres, got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)) or np.any(np.diff(arr) <= 0) or arr[0] <= 0:
        raise ConfigError(
            f"bin_edges must be positive, finite and strictly ascending, got {arr.tolist()}"
        )
    return arr.astype(np.float32)


def num_states(edges) -> int:
    """Number of table rows for these edges: (len(edges) + 1) ** 7."""
    return (len(edges) + 1) ** NUM_SENSORS


def state_index(ranges, edges) -> np.ndarray:
    """State index of each row of ``ranges`` (``(..., 7)`` metres) -> int64 ``(...)``."""
    r = np.asarray(ranges, dtype=np.float32)
    if r.shape[-1] != NUM_SENSORS:
        raise ConfigError(f"expected {NUM_SENSORS} ranges per state, got shape {r.shape}")
    e = np.asarray(edges, dtype=np.float32)
    bins = np.searchsorted(e, r, side="right").astype(np.int64)
    weights = (len(e) + 1) ** np.arange(NUM_SENSORS, dtype=np.int64)
    return bins @ weights
