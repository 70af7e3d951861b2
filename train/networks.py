"""The MLP-SARSA Q-network (paper, Section II-B and Table 2).

One hidden layer of 256 ReLU units from the seven ranges to four Q-values.
Input scaling is a pair of buffers inside the module, so ``torch.onnx.export``
carries it into the graph and the car feeds raw metres.
"""

from __future__ import annotations

import torch
from torch import nn

from echodrive.layout import NUM_SENSORS, RANGE_MAX_M, Action


class QNetwork(nn.Module):
    """ranges [m] ``(batch, 7)`` -> Q-values ``(batch, 4)``."""

    def __init__(self, hidden: int = 256, range_max_m: float = RANGE_MAX_M) -> None:
        super().__init__()
        half = range_max_m / 2.0
        # (r - half) / half maps [0, range_max] onto [-1, 1].
        self.register_buffer("input_offset", torch.full((NUM_SENSORS,), half))
        self.register_buffer("input_scale", torch.full((NUM_SENSORS,), 1.0 / half))
        self.hidden = nn.Linear(NUM_SENSORS, hidden)
        self.out = nn.Linear(hidden, len(Action))

    def forward(self, ranges: torch.Tensor) -> torch.Tensor:
        x = (ranges - self.input_offset) * self.input_scale
        return self.out(torch.relu(self.hidden(x)))
