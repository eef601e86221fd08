"""An exponential moving average (EMA) of the weights a training stage updates, to act with.

A checkpoint taken while the learning rate is still high carries the noise of its last few hundred updates, and a
closed-loop policy can turn that noise into a different behaviour (a missed grasp). The average over the last
~1 / (1 - decay) updates is the usual remedy for diffusion and flow policies; it costs one copy of the averaged
modules and one in-place lerp per optimizer step.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import torch
from torch import nn

# Early updates follow the live weights (decay_n = (1 + n) / (WARMUP + n), n = updates so far) instead of
# remembering the random initialisation for ~1 / (1 - decay) steps.
WARMUP = 10


class WeightAverage(nn.Module):
    """Shadow copies of `modules` (name -> module), updated after every optimizer step:

        shadow <- decay_n * shadow + (1 - decay_n) * live,   decay_n = min(decay, (1 + n) / (WARMUP + n))

    Buffers (BatchNorm running statistics) are copied, not averaged: they describe the inputs, which the live
    weights see. The shadows never train (no gradients, so never in the optimizer), stay in eval mode, and are
    part of the owner's state_dict (`<attr>.shadow.<name>.*`, plus the update count `<attr>.updates`): a
    checkpoint carries both weights, and a resumed run continues the same average.
    """

    def __init__(self, modules: dict[str, nn.Module], decay: float):
        super().__init__()
        if not 0.0 < decay < 1.0:
            raise ValueError(f"WeightAverage: decay={decay} must be in (0, 1).")
        self.decay = decay
        self.shadow = nn.ModuleDict({name: copy.deepcopy(m) for name, m in modules.items()})
        self.shadow.requires_grad_(False)
        self.shadow.eval()
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        # A plain dict, so the live modules stay the owner's submodules only (not saved twice).
        self._live = dict(modules)

    def train(self, mode: bool = True):
        super().train(mode)
        self.shadow.eval()  # acting with the average must never move its BatchNorm statistics
        return self

    def current_decay(self) -> float:
        n = int(self.updates)
        return min(self.decay, (1 + n) / (WARMUP + n))

    @torch.no_grad()
    def update(self) -> None:
        weight = 1.0 - self.current_decay()
        for name, live in self._live.items():
            shadow = self.shadow[name]
            for s, p in zip(shadow.parameters(), live.parameters(), strict=True):
                s.lerp_(p.detach().to(s.dtype), weight)
            for s, b in zip(shadow.buffers(), live.buffers(), strict=True):
                s.copy_(b)
        self.updates += 1

    def __getitem__(self, name: str) -> nn.Module:
        return self.shadow[name]


def saved_without_ema_field(pretrained_name_or_path, **hub_kwargs) -> bool:
    """Whether a checkpoint's config.json lacks `ema_decay`: it was saved before the field existed, when stage 2
    kept no weight average, so its weights hold none (while the field's default now gives stage 2 one)."""
    folder = Path(pretrained_name_or_path)
    if folder.is_dir():
        config_file = folder / "config.json"
    else:  # a hub id: the config LeRobot has just fetched, from the local cache
        from huggingface_hub import hf_hub_download

        keep = ("revision", "cache_dir", "token", "local_files_only")  # what hf_hub_download accepts
        config_file = Path(hf_hub_download(str(pretrained_name_or_path), "config.json",
                                           **{k: v for k, v in hub_kwargs.items() if k in keep}))
    return config_file.is_file() and "ema_decay" not in json.loads(config_file.read_text())
