"""Waypoint decoder: (z, recent EEF trajectory, low-level timestep k, query time q) -> future pose + gripper.

Queried at the horizon's midpoint and endpoint (config.waypoint_query_times, steps from the horizon start).
It predicts the displacement from the current state, in the normalised state space, and adds it back:
targets near the current pose are then the easy default, which keeps early training stable.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot.policies.common.vla_utils import create_sinusoidal_pos_embedding

TIME_EMB_DIM = 32


def time_features(steps: Tensor, horizon: int) -> Tensor:
    """Sinusoidal features of integer steps measured in skill horizons. (N,) -> (N, TIME_EMB_DIM)"""
    return create_sinusoidal_pos_embedding(
        steps.float() / horizon, TIME_EMB_DIM, min_period=0.05, max_period=8.0, device=steps.device
    ).float()


class WaypointDecoder(nn.Module):
    def __init__(self, skill_dim: int, state_dim: int, history: int, hidden: int, layers: int, horizon: int):
        super().__init__()
        self.horizon = horizon
        self.history = history
        in_dim = skill_dim + history * state_dim + state_dim + 2 * TIME_EMB_DIM
        blocks: list[nn.Module] = [nn.Linear(in_dim, hidden), nn.GELU()]
        for _ in range(layers - 1):
            blocks += [nn.Linear(hidden, hidden), nn.GELU()]
        blocks.append(nn.Linear(hidden, state_dim))
        self.net = nn.Sequential(*blocks)
        nn.init.zeros_(self.net[-1].weight)  # start at "stay where you are"
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, z: Tensor, history: Tensor, k: Tensor, query_times: list[int]) -> Tensor:
        """Predict waypoints for every query time.

        Args:
            z: (B, d) skill embedding of the current horizon.
            history: (B, h, S) normalised states, oldest first; history[:, -1] is the current state.
            k: (B,) low-level timestep within the horizon, 0..horizon-1.
            query_times: Q step counts from the horizon start.
        Returns:
            (B, Q, S) predicted normalised states at horizon_start + q.
        """
        b, q = z.shape[0], len(query_times)
        current = history[:, -1]  # (B, S)
        relative = (history - current[:, None]).flatten(1)  # (B, h*S): the recent motion's shape
        base = torch.cat([z, relative, current, time_features(k, self.horizon)], dim=-1)  # (B, F0)
        qt = torch.as_tensor(query_times, device=z.device)
        q_emb = time_features(qt, self.horizon)  # (Q, E)
        x = torch.cat([base[:, None].expand(b, q, -1), q_emb[None].expand(b, q, -1)], dim=-1)  # (B, Q, F)
        return current[:, None] + self.net(x)  # (B, Q, S)
