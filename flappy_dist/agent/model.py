"""The motion transformer with a dueling head (SPEC section 2), in PyTorch.

Frames (B, T, 180) -> Dense to embed_dim plus a trainable position embedding -> num_layers
pre-norm encoder blocks (LayerNorm eps 1e-6 -> multi-head attention with head_dim dims per head,
no mask -> residual; LayerNorm -> Dense ff_mult * embed_dim, exact GELU -> Dense -> residual)
-> no final LayerNorm -> reduce over time (avg, max or the last frame) -> V (1) and A (2) ->
Q = V + A - mean(A). Initialised as the reference: TruncatedNormal(0.02) kernels and position,
zero biases, orthogonal(0.01) heads.

``forward(frames, attention=[])`` also appends each layer's attention weights (B, heads, T, T)
to the list: softmax(QK^T / sqrt(head_dim)), what the paper's Figs 10-12 show.
"""

import math

import torch
from torch import nn
from torch.nn import functional as F

from flappy_dist.config import ModelConfig

OBSERVATION_SIZE = 180
ACTIONS = 2
LAYER_NORM_EPS = 1e-6


def _head(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """``layer(x)`` for the 1- and 2-output heads as a product and a sum: a row's Q-values are
    then the same bits in any batch (the matrix product's kernel for so few outputs depends
    on the batch size), so that eval gives the same episodes in one process or many."""
    return (x.unsqueeze(-2) * layer.weight).sum(-1) + layer.bias


class EncoderBlock(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        d, width = config.embed_dim, config.num_heads * config.head_dim
        self.heads, self.head_dim, self.dropout = config.num_heads, config.head_dim, config.dropout
        self.attention_norm = nn.LayerNorm(d, eps=LAYER_NORM_EPS)
        self.query, self.key, self.value = (
            nn.Linear(d, width),
            nn.Linear(d, width),
            nn.Linear(d, width),
        )
        self.attention_output = nn.Linear(width, d)
        self.mlp_norm = nn.LayerNorm(d, eps=LAYER_NORM_EPS)
        self.mlp_in = nn.Linear(d, config.ff_mult * d)
        self.mlp_out = nn.Linear(config.ff_mult * d, d)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, H*h) -> (B, H, T, h)
        return x.unflatten(-1, (self.heads, self.head_dim)).transpose(1, 2)

    def forward(self, x: torch.Tensor, attention: list | None = None) -> torch.Tensor:
        h = self.attention_norm(x)
        p = self.dropout if self.training else 0.0
        q, k, v = self._heads(self.query(h)), self._heads(self.key(h)), self._heads(self.value(h))
        if attention is not None:  # the weights the fused kernel below applies, spelled out
            attention.append(torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(self.head_dim), -1))
        attended = F.scaled_dot_product_attention(q, k, v, dropout_p=p)
        x = x + F.dropout(
            self.attention_output(attended.transpose(1, 2).flatten(2)), p, self.training
        )
        h = self.mlp_out(F.gelu(self.mlp_in(self.mlp_norm(x))))
        return x + F.dropout(h, p, self.training)


class MotionTransformer(nn.Module):
    """Q-values (B, 2) of frame stacks (B, T, 180)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.embed = nn.Linear(OBSERVATION_SIZE, config.embed_dim)
        self.position = nn.Parameter(torch.zeros(1, config.frames, config.embed_dim))
        self.blocks = nn.ModuleList(EncoderBlock(config) for _ in range(config.num_layers))
        self.value = nn.Linear(config.embed_dim, 1)
        self.advantage = nn.Linear(config.embed_dim, ACTIONS)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02, a=-0.04, b=0.04)
                nn.init.zeros_(module.bias)
        nn.init.trunc_normal_(self.position, std=0.02, a=-0.04, b=0.04)
        for head in (self.value, self.advantage):
            nn.init.orthogonal_(head.weight, gain=0.01)

    def forward(self, frames: torch.Tensor, attention: list | None = None) -> torch.Tensor:
        x = self.embed(frames) + self.position
        x = F.dropout(x, self.config.dropout, self.training)
        for block in self.blocks:
            x = block(x, attention)
        reduction = self.config.reduction
        if reduction == "avg":
            x = x.mean(dim=1)
        elif reduction == "max":
            x = x.amax(dim=1)
        else:
            x = x[:, -1]
        advantage = _head(self.advantage, x)
        return _head(self.value, x) + advantage - advantage.mean(dim=1, keepdim=True)

    def decay_groups(self) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
        """(decayed, not decayed): no weight decay on biases, LayerNorm and the position."""
        decayed, kept = [], []
        for name, parameter in self.named_parameters():
            is_norm = "norm" in name.split(".")[-2] if "." in name else False
            (kept if name.endswith("bias") or is_norm or name == "position" else decayed).append(
                parameter
            )
        return decayed, kept
