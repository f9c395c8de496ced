"""The interaction predictor: a spatial-temporal graph network over reference systems.

Nodes N = 1 + 67: the ground (the window's canonical frame) and each body marker. For each
node the past object motion, expressed in that node's reference system and padded to H + F
frames by repeating the last past frame, is moved to the DCT domain (K of H + F
coefficients), together with the node's own trajectory; graph-convolution blocks with a
learned adjacency mix the nodes (the temporal structure lives in the DCT coefficients, as in
Mao et al.'s trajectory GCN); each node's output is a residual on its DCT coefficients,
moved back to time: a future object trajectory per reference system.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from model.body import NUM_MARKERS
from model.nets.dct import dct, idct

OBJ_CHANNELS = 9  # 6D rotation + translation


@dataclass(frozen=True)
class CorrectorConfig:
    nodes: int = 1 + NUM_MARKERS
    frames: int = 35
    coefficients: int = 10
    hidden: int = 128
    blocks: int = 3
    dropout: float = 0.1

    def to_dict(self) -> dict:
        return asdict(self)


class GraphConv(nn.Module):
    """X (B, N, C) -> A X W with a learned dense adjacency A (N, N)."""

    def __init__(self, nodes: int, c_in: int, c_out: int) -> None:
        super().__init__()
        self.adj = nn.Parameter(torch.eye(nodes) + 0.01 * torch.randn(nodes, nodes))
        self.lin = nn.Linear(c_in, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.adj @ self.lin(x)


class GraphBlock(nn.Module):
    def __init__(self, nodes: int, width: int, dropout: float) -> None:
        super().__init__()
        self.gc1, self.gc2 = GraphConv(nodes, width, width), GraphConv(nodes, width, width)
        self.n1, self.n2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.drop(torch.tanh(self.n1(self.gc1(x))))
        y = self.drop(torch.tanh(self.n2(self.gc2(y))))
        return x + y


class InteractionPredictor(nn.Module):
    def __init__(self, config: CorrectorConfig) -> None:
        super().__init__()
        self.config = c = config
        c_in = c.coefficients * (OBJ_CHANNELS + 3)
        self.inp = GraphConv(c.nodes, c_in, c.hidden)
        self.blocks = nn.ModuleList(GraphBlock(c.nodes, c.hidden, c.dropout)
                                    for _ in range(c.blocks))
        self.out = GraphConv(c.nodes, c.hidden, c.coefficients * OBJ_CHANNELS)
        nn.init.zeros_(self.out.lin.weight)
        nn.init.zeros_(self.out.lin.bias)

    def forward(self, obj_rel: torch.Tensor, node_traj: torch.Tensor) -> torch.Tensor:
        """Predict each node's object trajectory in its own reference system.

        Args:
            obj_rel: (B, N, T, 9) padded object motion per reference (6D rotation, translation).
            node_traj: (B, N, T, 3) each node's origin over the window, canonical frame.
        Returns:
            (B, N, T, 9) the corrected object motion per reference (past and future).
        """
        b, n, t, _ = obj_rel.shape
        k = self.config.coefficients
        assert n == self.config.nodes and t == self.config.frames, obj_rel.shape
        c_obj = dct(obj_rel, k)  # (B, N, K, 9)
        c_node = dct(node_traj - node_traj[:, :, -1:], k)  # (B, N, K, 3)
        x = torch.cat([c_obj, c_node], -1).reshape(b, n, -1)
        h = self.inp(x)
        for blk in self.blocks:
            h = blk(h)
        residual = self.out(h).reshape(b, n, k, OBJ_CHANNELS)
        return idct(c_obj + residual, t)
