"""An ensemble of motion transformers that plays the mean of their Q-values.

A greedy bird flaps where Q(flap) - Q(no flap) > 0, and that gap is a fiftieth of the values,
under each network's own error on its targets: checkpoints of one run, or runs of one recipe,
disagree on a few steps in a thousand, and a flip at a pipe's exit is a crash (docs/results.md,
"What a fall is"). The mean over members that err apart moves the gap to where they agree:
runs of other seeds do (two 60-minute runs' mean passed 3x the pipes per crash of the better
one), one run's last checkpoints err together (their mean gained nothing).
Every member sees the same frame stack (one ``frames``), so the ensemble plays wherever one
model does: eval, play, analyze --compare.
"""

import torch
from torch import nn

from flappy_dist.agent.model import MotionTransformer


class Ensemble(nn.Module):
    def __init__(self, members: list[MotionTransformer]):
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"an ensemble has two members or more, not {len(members)}")
        frames = sorted({m.config.frames for m in members})
        if len(frames) > 1:
            raise ValueError(
                f"an ensemble's members see the same frames; these see T = {frames}: "
                "give models of one T"
            )
        self.members = nn.ModuleList(members)
        self.config = members[0].config  # frames: what a player stacks for it

    def forward(self, frames: torch.Tensor, attention: list | None = None) -> torch.Tensor:
        if attention is not None:
            raise ValueError("an ensemble has no one attention map: give one of its members")
        return torch.stack([member(frames) for member in self.members]).mean(0)
