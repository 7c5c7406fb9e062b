"""Action normalisation shared by every policy of the project (the world action model and the BC reference).

Actions enter a model normalised to [-1, 1] by per-dimension bounds of the training actions, held as buffers so
that every checkpoint carries them (LingBot-VA normalises by the 1%/99% quantiles; we use min/max,
pipeline/dataset.py `action_bounds`). Models take and return raw actions; only their insides see [-1, 1].
"""

import torch
import torch.nn as nn


class ActionBounds(nn.Module):
    """Mixin: `action_low` / `action_high` buffers (A,) and the maps between raw and normalised actions."""

    def _init_action_bounds(self, action_dim: int) -> None:
        self.register_buffer("action_low", -torch.ones(action_dim))
        self.register_buffer("action_high", torch.ones(action_dim))

    @torch.no_grad()
    def set_action_stats(self, low, high):
        """Per-dimension bounds (A,) mapped to -1 and +1, e.g. the 1% and 99% quantiles of the training actions."""
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if low.shape != self.action_low.shape or high.shape != self.action_high.shape:
            raise ValueError(f"action bounds must be ({self.action_low.shape[0]},), got {tuple(low.shape)}, {tuple(high.shape)}")
        # a constant dimension (e.g. a gripper never used) would divide by zero: give it a unit range
        same = (high - low).abs() < 1e-6
        self.action_low.copy_(torch.where(same, low - 1, low))
        self.action_high.copy_(torch.where(same, high + 1, high))

    def normalize_actions(self, a):
        return 2 * (a - self.action_low) / (self.action_high - self.action_low) - 1

    def denormalize_actions(self, a):
        return (a + 1) / 2 * (self.action_high - self.action_low) + self.action_low
