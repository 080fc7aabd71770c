"""The baseline of the head benchmark: one TCP trajectory branch built from plain torch modules.

This is what a single-decoder planner runs (``nn.GRUCell`` + ``nn.Linear`` heads, no routing, no stacked
weights), so "MoE head / one GRU decoder" prices everything routing adds: the router, the dispatch, the bank.
In the paper layout (``model/join=per_expert``) each expert owns TCP's join MLP (F -> 512 -> 512 -> 256): the
single planner it is compared with then has that join too (``join``), as TCP itself does; with a shared join the
join runs before the head in both and the decoder takes the 256-d feature directly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moedrive.types import NUM_WAYPOINTS, TEACHER_FEATURE_DIM, ExpertOutput


class TCPDecoder(nn.Module):
    """TCP's GRU waypoint decoder with its value and feature heads (the same layer sizes as one bank expert)."""

    def __init__(
        self,
        hidden: int = 256,
        value_hidden: int = 256,
        feature_dim: int = TEACHER_FEATURE_DIM,
        num_waypoints: int = NUM_WAYPOINTS,
        dropout: float = 0.5,
        input_dim: int | None = None,
        join: tuple[int, ...] = (),
    ) -> None:
        super().__init__()
        widths = [int(input_dim if input_dim is not None else hidden), *join]
        if widths[-1] != hidden:
            raise ValueError(f"the join must end at the GRU hidden size {hidden}, got widths {widths}")
        self.join = nn.Sequential(
            *(m for a, b in zip(widths[:-1], widths[1:]) for m in (nn.Linear(a, b), nn.ReLU(inplace=True)))
        )
        self.num_waypoints = num_waypoints
        self.dropout = dropout
        self.cell = nn.GRUCell(4, hidden)
        self.output = nn.Linear(hidden, 2)
        self.value_1 = nn.Linear(hidden, value_hidden)
        self.value_2 = nn.Linear(value_hidden, value_hidden)
        self.value_3 = nn.Linear(value_hidden, 1)
        self.feature_out = nn.Linear(hidden, feature_dim)

    def forward(self, feature: Tensor, target_point: Tensor) -> ExpertOutput:
        feature = self.join(feature)
        h = feature
        x = feature.new_zeros(feature.shape[0], 2)
        waypoints = []
        for _ in range(self.num_waypoints):
            h = self.cell(torch.cat([x, target_point], dim=1), h)
            x = x + self.output(h)
            waypoints.append(x)
        v = F.relu(self.value_1(feature))
        v = F.relu(F.dropout(self.value_2(v), self.dropout, self.training))
        return ExpertOutput(
            waypoints=torch.stack(waypoints, dim=1),
            value=self.value_3(v),
            feature=F.relu(self.feature_out(feature)),
        )
