"""Low level: waypoint-conditioned conditional flow matching over an action chunk (transformer denoiser).

Inputs per control step: wrist image, proprioception, low-level timestep k, and the predicted waypoints
relative to the current state with their time-to-go (or, with `low_level_conditioning="skill"`, the skill
embedding z in their place: the waypoint-interface ablation). Convention (openpi / LeRobot's flow_matching):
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
    """Transformer over [conditioning tokens | flow-time token | noisy action tokens] -> velocity of each action.

    attention "full": every token attends to every token, so the conditioning tokens' hidden states change
    with the noisy actions and the whole sequence is recomputed in each Euler step.
    attention "prefix": the conditioning tokens attend only among themselves (the flow-time and action tokens
    still see everything). Their hidden states, hence their keys and values in every layer, no longer depend
    on the actions: `prefix_cache` computes them once per low-level call and `forward_cached` runs each Euler
    step over the 1 + T suffix tokens alone, giving the same velocities as `forward` (within float rounding).
    """

    def __init__(self, action_dim: int, chunk: int, dim: int, layers: int, heads: int, dropout: float,
                 attention: str = "full"):
        super().__init__()
        if attention not in ("full", "prefix"):
            raise ValueError(f"attention={attention!r}; expected 'full' or 'prefix'.")
        self.action_in = nn.Linear(action_dim, dim)
        self.action_pos = nn.Parameter(torch.randn(1, chunk, dim) * 0.02)
        self.flow_time = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        layer = nn.TransformerEncoderLayer(dim, heads, 4 * dim, dropout, batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)
        self.action_out = nn.Linear(dim, action_dim)
        self.dim, self.heads, self.attention = dim, heads, attention

    def _suffix(self, x_t: Tensor, t: Tensor, dtype: torch.dtype) -> Tensor:
        """[flow-time token | action tokens] (B, 1 + T, D)."""
        t_emb = create_sinusoidal_pos_embedding(t, self.dim, min_period=4e-3, max_period=4.0, device=t.device)
        t_tok = self.flow_time(t_emb.to(dtype))[:, None]  # (B, 1, D)
        return torch.cat([t_tok, self.action_in(x_t) + self.action_pos], dim=1)  # (B, 1 + T, D)

    def forward(self, cond: Tensor, x_t: Tensor, t: Tensor, action_is_pad: Tensor | None = None) -> Tensor:
        """cond (B, C, D), x_t (B, T, A), t (B,) -> velocity (B, T, A).

        action_is_pad (B, T): steps past an episode's end are hidden from attention, so what the dataset
        put there cannot leak into the real steps' predictions.
        """
        n_cond = cond.shape[1]
        tokens = torch.cat([cond, self._suffix(x_t, t, cond.dtype)], dim=1)  # (B, C + 1 + T, D)
        mask = None
        if action_is_pad is not None:
            visible = torch.zeros(cond.shape[0], n_cond + 1, dtype=torch.bool, device=cond.device)
            mask = torch.cat([visible, action_is_pad.bool()], dim=1)  # (B, C + 1 + T), True = hidden
        causal = None
        if self.attention == "prefix":  # (L, L), True = hidden: conditioning rows never see the suffix
            causal = torch.zeros(tokens.shape[1], tokens.shape[1], dtype=torch.bool, device=cond.device)
            causal[:n_cond, n_cond:] = True
        h = self.blocks(tokens, mask=causal, src_key_padding_mask=mask)  # (B, C + 1 + T, D)
        return self.action_out(self.norm(h[:, -x_t.shape[1]:]))

    def _heads(self, x: Tensor) -> Tensor:
        """(B, L, D) -> (B, heads, L, D / heads)."""
        return x.unflatten(-1, (self.heads, -1)).transpose(1, 2)

    def prefix_cache(self, cond: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Keys and values of the conditioning tokens in every layer, each (B, heads, C, D / heads)."""
        if self.attention != "prefix":
            raise RuntimeError("prefix_cache needs attention='prefix': with full attention the conditioning "
                               "tokens' hidden states depend on the noisy actions.")
        cache, h = [], cond
        layers = self.blocks.layers
        for i, layer in enumerate(layers):
            attn = layer.self_attn
            _, k, v = nn.functional.linear(layer.norm1(h), attn.in_proj_weight, attn.in_proj_bias).chunk(3, dim=-1)
            cache.append((self._heads(k), self._heads(v)))
            if i + 1 < len(layers):  # the conditioning tokens see only themselves: the stock layer on them alone
                h = layer(h)  # (B, C, D)
        return cache

    def forward_cached(self, cache: list[tuple[Tensor, Tensor]], x_t: Tensor, t: Tensor) -> Tensor:
        """One Euler step over the suffix tokens, attending to the cached conditioning. -> (B, T, A)."""
        s = self._suffix(x_t, t, cache[0][0].dtype)  # (B, 1 + T, D)
        for layer, (k_cond, v_cond) in zip(self.blocks.layers, cache):
            attn = layer.self_attn
            q, k, v = nn.functional.linear(layer.norm1(s), attn.in_proj_weight, attn.in_proj_bias).chunk(3, dim=-1)
            k = torch.cat([k_cond, self._heads(k)], dim=2)  # (B, heads, C + 1 + T, D / heads)
            v = torch.cat([v_cond, self._heads(v)], dim=2)
            a = nn.functional.scaled_dot_product_attention(self._heads(q), k, v)  # (B, heads, 1 + T, D / heads)
            s = s + layer.dropout1(attn.out_proj(a.transpose(1, 2).flatten(2)))  # (B, 1 + T, D)
            x = layer.norm2(s)
            s = s + layer.dropout2(layer.linear2(layer.dropout(layer.activation(layer.linear1(x)))))
        return self.action_out(self.norm(s[:, 1:]))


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
        self.uses_waypoints = config.low_level_conditioning == "waypoints"
        if self.uses_waypoints:  # a waypoint token: (relative waypoint, time-to-go features) + which query it is
            self.waypoint_in = nn.Linear(state_dim + TIME_EMB_DIM, d)
            self.query_id = nn.Parameter(torch.randn(1, self.n_queries, d) * 0.02)
        else:  # only what is used exists: an unused parameter breaks multi-process (DDP) training
            self.skill_in = nn.Linear(config.skill_dim, d)
        self.denoiser = FlowDenoiser(
            action_dim, config.chunk_size, d, config.low_level_layers, config.low_level_heads, config.low_level_dropout,
            config.low_level_attention,
        )
        self.chunk = config.chunk_size
        self.action_dim = action_dim

    def condition(self, wrist: Tensor, state: Tensor, k: Tensor, waypoints: Tensor | None,
                  z: Tensor | None = None) -> Tensor:
        """Conditioning tokens (B, C, D). waypoints (B, Q, S) absolute (normalised); k (B,); z (B, d), read only
        with `low_level_conditioning="skill"`, where waypoints are not read."""
        if self.uses_waypoints:
            relative = waypoints - state[:, None]  # (B, Q, S): where to go, seen from here
            qt = torch.as_tensor(self.config.waypoint_query_times, device=state.device)
            to_go = qt[None] - k[:, None]  # (B, Q) steps until each waypoint (may be <= 0 near the end)
            tg = time_features(to_go.flatten(), self.horizon).view(*to_go.shape, -1)  # (B, Q, E)
            skill_tokens = self.waypoint_in(torch.cat([relative, tg], dim=-1)) + self.query_id  # (B, Q, D)
        else:
            if z is None:
                raise ValueError("low_level_conditioning='skill' conditions on z: pass condition(..., z=z) (B, d).")
            skill_tokens = self.skill_in(z)[:, None]  # (B, 1, D)
        return torch.cat(
            [
                self.wrist(wrist),  # (B, g*g, D)
                self.state_in(state)[:, None],  # (B, 1, D)
                self.k_in(time_features(k, self.horizon))[:, None],  # (B, 1, D)
                skill_tokens,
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

    def sample(self, cond: Tensor, noise: Tensor | None = None, denoiser=None) -> Tensor:
        """Euler-integrate from noise to an action chunk (B, T, A). `denoiser`: a compiled copy of the denoiser
        (full attention) or of its `forward_cached` (prefix attention)."""
        if noise is None:
            noise = sample_noise((cond.shape[0], self.chunk, self.action_dim), cond.device)
        if self.denoiser.attention == "prefix":
            cache = self.denoiser.prefix_cache(cond)  # once per call, shared by every Euler step
            step = denoiser or self.denoiser.forward_cached
            velocity = lambda x, t: step(cache, x, t)  # noqa: E731
        else:
            net = denoiser or self.denoiser
            velocity = lambda x, t: net(cond, x, t)  # noqa: E731
        return euler_integrate(velocity, noise.to(cond.dtype), self.config.num_denoise_steps)
