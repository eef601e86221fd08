"""Low level: waypoint-conditioned conditional flow matching over an action chunk (transformer denoiser).

Inputs per control step: wrist image, proprioception, low-level timestep k, and the predicted waypoints
relative to the current state with their time-to-go. Convention (openpi / LeRobot's flow_matching):
x_t = t * noise + (1 - t) * actions, target velocity u = noise - actions, sampling integrates from t = 1
to t = 0 with `euler_integrate`.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torchvision
from torch import Tensor, nn

from lerobot.policies.common.flow_matching import euler_integrate, sample_noise, sample_time_beta
from lerobot.policies.common.vla_utils import create_sinusoidal_pos_embedding

from .waypoint_decoder import TIME_EMB_DIM, time_features

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def load_resnet18_weights(model: nn.Module, path: str) -> None:
    """Load a torchvision ResNet-18 state dict strictly (bar the classifier); raise on any mismatch."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"wrist_encoder_weights={path!r} does not exist.")
    if p.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(p))
    else:
        state = torch.load(str(p), map_location="cpu", weights_only=True)
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("fc.")]
    if missing or unexpected:
        raise ValueError(
            f"wrist_encoder_weights={path!r} is not a torchvision ResNet-18 state dict: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}."
        )


class WristEncoder(nn.Module):
    """ResNet-18 over the wrist view. (B, 3, H, W) in [0, 1] -> (B, n_tokens, D) spatial tokens."""

    def __init__(self, dim: int, image_size: int, weights: str | None):
        super().__init__()
        net = torchvision.models.resnet18(weights=None)
        if weights:
            load_resnet18_weights(net, weights)
        self.backbone = nn.Sequential(*list(net.children())[:-2])  # drop avgpool + fc: keep the 2-D map
        self.image_size = image_size
        grid = -(-image_size // 32)  # ResNet downsamples by 32
        self.proj = nn.Linear(512, dim)
        self.pos = nn.Parameter(torch.randn(1, grid * grid, dim) * 0.02)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, img: Tensor) -> Tensor:
        if img.shape[-2:] != (self.image_size, self.image_size):
            img = nn.functional.interpolate(
                img, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False, antialias=True
            )
        feat = self.backbone((img - self.mean) / self.std)  # (B, 512, g, g)
        tokens = feat.flatten(2).transpose(1, 2)  # (B, g*g, 512)
        return self.proj(tokens) + self.pos


class FlowDenoiser(nn.Module):
    """Transformer over [conditioning tokens | noisy action tokens] -> velocity of each action."""

    def __init__(self, action_dim: int, chunk: int, dim: int, layers: int, heads: int, dropout: float):
        super().__init__()
        self.action_in = nn.Linear(action_dim, dim)
        self.action_pos = nn.Parameter(torch.randn(1, chunk, dim) * 0.02)
        self.flow_time = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        layer = nn.TransformerEncoderLayer(dim, heads, 4 * dim, dropout, batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)
        self.action_out = nn.Linear(dim, action_dim)
        self.dim = dim

    def forward(self, cond: Tensor, x_t: Tensor, t: Tensor, action_is_pad: Tensor | None = None) -> Tensor:
        """cond (B, C, D), x_t (B, T, A), t (B,) -> velocity (B, T, A).

        action_is_pad (B, T): steps past an episode's end are hidden from attention, so what the dataset
        put there cannot leak into the real steps' predictions.
        """
        t_emb = create_sinusoidal_pos_embedding(t, self.dim, min_period=4e-3, max_period=4.0, device=t.device)
        t_tok = self.flow_time(t_emb.to(cond.dtype))[:, None]  # (B, 1, D)
        act = self.action_in(x_t) + self.action_pos  # (B, T, D)
        mask = None
        if action_is_pad is not None:
            visible = torch.zeros(cond.shape[0], cond.shape[1] + 1, dtype=torch.bool, device=cond.device)
            mask = torch.cat([visible, action_is_pad.bool()], dim=1)  # (B, C + 1 + T), True = hidden
        h = self.blocks(torch.cat([cond, t_tok, act], dim=1), src_key_padding_mask=mask)  # (B, C + 1 + T, D)
        return self.action_out(self.norm(h[:, -x_t.shape[1]:]))


class LowLevelPolicy(nn.Module):
    def __init__(self, config, state_dim: int, action_dim: int):
        super().__init__()
        d = config.low_level_dim
        self.config = config
        self.horizon = config.skill_horizon
        self.n_queries = len(config.waypoint_query_times)
        self.wrist = WristEncoder(d, config.wrist_image_size, config.wrist_encoder_weights)
        self.state_in = nn.Linear(state_dim, d)
        self.k_in = nn.Linear(TIME_EMB_DIM, d)
        # A waypoint token: (relative waypoint, time-to-go features) + which query it is.
        self.waypoint_in = nn.Linear(state_dim + TIME_EMB_DIM, d)
        self.query_id = nn.Parameter(torch.randn(1, self.n_queries, d) * 0.02)
        self.denoiser = FlowDenoiser(
            action_dim, config.chunk_size, d, config.low_level_layers, config.low_level_heads, config.low_level_dropout
        )
        self.chunk = config.chunk_size
        self.action_dim = action_dim

    def condition(self, wrist: Tensor, state: Tensor, k: Tensor, waypoints: Tensor) -> Tensor:
        """Conditioning tokens (B, C, D). waypoints (B, Q, S) absolute (normalised); k (B,)."""
        relative = waypoints - state[:, None]  # (B, Q, S): where to go, seen from here
        qt = torch.as_tensor(self.config.waypoint_query_times, device=state.device)
        to_go = qt[None] - k[:, None]  # (B, Q) steps until each waypoint (may be <= 0 near the end)
        tg = time_features(to_go.flatten(), self.horizon).view(*to_go.shape, -1)  # (B, Q, E)
        wp_tok = self.waypoint_in(torch.cat([relative, tg], dim=-1)) + self.query_id  # (B, Q, D)
        return torch.cat(
            [
                self.wrist(wrist),  # (B, g*g, D)
                self.state_in(state)[:, None],  # (B, 1, D)
                self.k_in(time_features(k, self.horizon))[:, None],  # (B, 1, D)
                wp_tok,
            ],
            dim=1,
        )

    def loss_terms(self, cond: Tensor, actions: Tensor, action_is_pad: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Predicted and target velocities for a random flow time. actions (B, T, A) normalised."""
        b = actions.shape[0]
        noise = sample_noise(actions.shape, actions.device)
        t = sample_time_beta(
            b, actions.device, alpha=self.config.time_sampling_beta_alpha,
            beta=self.config.time_sampling_beta_beta, scale=0.999, offset=0.001,
        )
        x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * actions
        return self.denoiser(cond, x_t, t, action_is_pad), noise - actions

    def sample(self, cond: Tensor, noise: Tensor | None = None, denoiser: nn.Module | None = None) -> Tensor:
        """Euler-integrate from noise to an action chunk (B, T, A). `denoiser`: e.g. a compiled copy."""
        if noise is None:
            noise = sample_noise((cond.shape[0], self.chunk, self.action_dim), cond.device)
        net = denoiser or self.denoiser
        return euler_integrate(lambda x, t: net(cond, x, t), noise.to(cond.dtype), self.config.num_denoise_steps)
