"""High level: a pretrained VLM over instruction + side + wrist images, and the skill encoder -> z.

The VLM is used through its tensor path: each camera image is resized-with-padding to the VLM's own
square image size and encoded by the vision tower + connector (SmolVLM2-500M at 512 px: 64 tokens per
image), then concatenated with the instruction's token embeddings and run through the first
`num_vlm_layers` LM layers. We never call the HF processor, whose default image splitting would cut a
256 px camera image into 17 tiles (2,176 image tokens for two cameras instead of 128).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot.policies.common.vla_utils import resize_with_pad

SUPPORTED_VLM_TYPES = ("smolvlm", "idefics3")


def load_vlm(name: str, load_weights: bool) -> nn.Module:
    """The VLM's backbone (vision tower, connector, LM without head) from a hub id or local folder.

    Raises instead of falling back: a failed weight load must never become a random-weight model.
    """
    from transformers import AutoConfig, AutoModelForImageTextToText

    from .paths import local_path_or_hub_id

    name = str(local_path_or_hub_id(name, "vlm_model_name"))
    config = AutoConfig.from_pretrained(name)
    if config.model_type not in SUPPORTED_VLM_TYPES:
        raise ValueError(
            f"vlm_model_name={name!r} is a {config.model_type!r} model; HierVLA's tensor path supports the "
            f"SmolVLM / Idefics3 family ({SUPPORTED_VLM_TYPES}), e.g. HuggingFaceTB/SmolVLM2-500M-Video-Instruct."
        )
    if load_weights:
        model = AutoModelForImageTextToText.from_pretrained(name, dtype=torch.float32)
    else:
        model = AutoModelForImageTextToText.from_config(config, dtype=torch.float32)
    return model.model  # drop lm_head: the policy never decodes text


class SkillEncoder(nn.Module):
    """Attention-pool the VLM's multimodal tokens, fuse with robot state, project to a unit-norm z.

    (B, L, H_vlm) tokens + (B, L) mask + (B, S) state -> (B, skill_dim)
    """

    def __init__(self, vlm_dim: int, state_dim: int, width: int, heads: int, skill_dim: int):
        super().__init__()
        self.token_proj = nn.Sequential(nn.LayerNorm(vlm_dim), nn.Linear(vlm_dim, width))
        self.query = nn.Parameter(torch.randn(1, 1, width) * 0.02)
        self.pool = nn.MultiheadAttention(width, heads, batch_first=True)
        self.state_proj = nn.Sequential(nn.Linear(state_dim, width), nn.GELU(), nn.Linear(width, width))
        self.head = nn.Sequential(
            nn.LayerNorm(2 * width), nn.Linear(2 * width, width), nn.GELU(), nn.Linear(width, skill_dim)
        )

    def forward(self, tokens: Tensor, mask: Tensor, state: Tensor) -> Tensor:
        keys = self.token_proj(tokens)  # (B, L, W)
        query = self.query.expand(keys.shape[0], -1, -1)  # (B, 1, W)
        pooled, _ = self.pool(query, keys, keys, key_padding_mask=~mask)  # (B, 1, W)
        fused = torch.cat([pooled[:, 0], self.state_proj(state)], dim=-1)  # (B, 2W)
        return F.normalize(self.head(fused), dim=-1)  # (B, d), ||z|| = 1


class HighLevel(nn.Module):
    """VLM + skill encoder. Two cameras + instruction tokens + state -> z (B, skill_dim)."""

    def __init__(self, config, state_dim: int, load_weights: bool):
        super().__init__()
        self.config = config
        self.vlm = load_vlm(config.vlm_model_name, load_weights)
        text = self.vlm.text_model
        n_layers = len(text.layers)
        keep = config.num_vlm_layers or n_layers
        if keep > n_layers:
            raise ValueError(
                f"num_vlm_layers={keep} but {config.vlm_model_name!r} has {n_layers} LM layers; "
                f"choose 1..{n_layers} (0 = all)."
            )
        text.layers = text.layers[:keep]
        text.config.num_hidden_layers = keep
        vision_cfg = self.vlm.config.vision_config
        self.image_size = config.vlm_image_size or vision_cfg.image_size
        patch = vision_cfg.patch_size
        if self.image_size % (patch * self.vlm.config.scale_factor) != 0:
            raise ValueError(
                f"vlm_image_size={self.image_size} must be a multiple of patch_size*scale_factor="
                f"{patch * self.vlm.config.scale_factor} for {config.vlm_model_name!r}."
            )
        # A size other than the native one is fine: SmolVLM's vision embeddings bucket fractional patch
        # coordinates onto the native position grid.
        self.tokens_per_image = (self.image_size // patch) ** 2 // self.vlm.config.scale_factor**2
        self.vlm_dim = text.config.hidden_size
        self.skill_encoder = SkillEncoder(
            self.vlm_dim, state_dim, config.skill_encoder_dim, config.skill_encoder_heads, config.skill_dim
        )
        self.apply_freezing()

    # ------------------------------------------------------------------ freezing
    def frozen_modules(self) -> list[nn.Module]:
        mods = []
        if self.config.freeze_vision_encoder:
            mods += [self.vlm.vision_model, self.vlm.connector]
        if self.config.freeze_vlm_text:
            mods.append(self.vlm.text_model)
        return mods

    def apply_freezing(self) -> None:
        for m in self.frozen_modules():
            m.requires_grad_(False)
            m.eval()

    def train(self, mode: bool = True):
        super().train(mode and not getattr(self, "frozen_all", False))
        for m in self.frozen_modules():  # frozen parts stay in eval mode (no dropout / norm updates)
            m.eval()
        return self

    def freeze_all(self) -> None:
        """Stage 2: the whole high level is frozen (and stays in eval mode)."""
        self.requires_grad_(False)
        self.frozen_all = True
        self.eval()

    # ------------------------------------------------------------------ forward
    def prepare_image(self, img: Tensor) -> Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, 3, S, S) in [-1, 1], aspect kept, padded (SigLIP's range)."""
        img = resize_with_pad(img.float(), self.image_size, self.image_size, pad_value=0.0)
        return img * 2.0 - 1.0

    def embed_images(self, images: list[Tensor]) -> Tensor:
        """Each (B, 3, H, W) -> concatenated image tokens (B, n_cams * tokens_per_image, H_vlm)."""
        b = images[0].shape[0]
        pixels = torch.cat([self.prepare_image(im) for im in images], dim=0)  # (n_cams * B, 3, S, S)
        dtype = next(self.vlm.vision_model.parameters()).dtype
        hidden = self.vlm.vision_model(pixel_values=pixels.to(dtype)).last_hidden_state
        tokens = self.vlm.connector(hidden)  # (n_cams * B, T_img, H_vlm)
        tokens = tokens.view(len(images), b, *tokens.shape[1:]).transpose(0, 1)  # (B, n_cams, T_img, H)
        return tokens.reshape(b, -1, tokens.shape[-1])  # (B, n_cams * T_img, H_vlm)

    def multimodal_tokens(self, images: list[Tensor], lang_tokens: Tensor, lang_mask: Tensor) -> tuple[Tensor, Tensor]:
        """Run the (truncated) VLM. Returns last hidden states (B, L, H_vlm) and mask (B, L)."""
        img_tokens = self.embed_images(images)  # (B, L_img, H)
        text_emb = self.vlm.text_model.get_input_embeddings()(lang_tokens)  # (B, L_txt, H)
        embeds = torch.cat([img_tokens, text_emb.to(img_tokens.dtype)], dim=1)  # (B, L, H)
        img_mask = torch.ones(img_tokens.shape[:2], dtype=torch.bool, device=embeds.device)
        mask = torch.cat([img_mask, lang_mask.bool()], dim=1)  # (B, L)
        out = self.vlm.text_model(inputs_embeds=embeds, attention_mask=mask.long(), use_cache=False)
        return out.last_hidden_state, mask

    def forward(self, images: list[Tensor], lang_tokens: Tensor, lang_mask: Tensor, state: Tensor) -> Tensor:
        """images: [side, wrist] each (B, 3, H, W) in [0, 1]; lang (B, L_txt); state (B, S) normalised.

        Returns z (B, skill_dim), unit norm, float32.
        """
        hidden, mask = self.multimodal_tokens(images, lang_tokens, lang_mask)
        return self.skill_encoder(hidden.float(), mask, state.float())
