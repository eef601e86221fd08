"""HierVLA pre/post-processors: LeRobot's default steps + an input check + instruction tokenisation.

Pre:  rename -> add batch dim -> input check -> tokenise task -> device -> normalise
Post: unnormalise -> cpu
The rename and device steps are LeRobot's own, registered as `rename_observations_processor` and
`device_processor`, which is what `lerobot-eval` overrides when it reloads a saved preprocessor.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    TokenizerProcessorStep,
    TransitionKey,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from .configuration_hiervla import HierVLAConfig


@ProcessorStepRegistry.register(name="hiervla_input_check")
@dataclass
class HierVLAInputCheckStep(ProcessorStep):
    """Fail early, naming the key and the fix, before anything is tokenised or normalised."""

    camera_keys: list[str] = field(default_factory=list)
    state_key: str = "observation.state"
    state_dim: int = 0
    # Cameras that training batches (transitions with actions) may lack: in stage 2 the side camera's
    # information comes from the skill cache, and the dataset does not decode it. Inference needs them.
    cached_in_training: list[str] = field(default_factory=list)

    def __call__(self, transition):
        obs = transition.get(TransitionKey.OBSERVATION) or {}
        training = transition.get(TransitionKey.ACTION) is not None
        for key in self.camera_keys:
            if key not in obs and not (training and key in self.cached_in_training):
                cams = sorted(k for k in obs if k.startswith("observation.images."))
                raise KeyError(
                    f"HierVLA input is missing camera {key!r} (cameras present: {cams}). Map your camera "
                    f"names with --rename_map='{{\"<yours>\": \"{key}\"}}' or set --policy.side_camera_key / "
                    "--policy.wrist_camera_key."
                )
        if self.state_key not in obs:
            raise KeyError(f"HierVLA input is missing {self.state_key!r} (EEF pose + gripper state).")
        state = obs[self.state_key]
        if self.state_dim and state.shape[-1] != self.state_dim:
            raise ValueError(
                f"{self.state_key!r} has last dim {state.shape[-1]}, the policy was trained with "
                f"{self.state_dim} (LIBERO: 3 pos + 3 axis-angle + 2 gripper)."
            )
        comp = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        task = comp.get("task")
        if task is None or (isinstance(task, (list, tuple)) and not all(isinstance(t, str) for t in task)):
            raise KeyError(
                "HierVLA needs the language instruction under 'task' (a str or list[str], one per batch "
                "element); LeRobot datasets and lerobot-eval's envs provide it."
            )
        return transition

    def get_config(self) -> dict[str, Any]:
        return {"camera_keys": list(self.camera_keys), "state_key": self.state_key, "state_dim": self.state_dim,
                "cached_in_training": list(self.cached_in_training)}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="hiervla_tokenizer")
@dataclass
class CachedTokenizerStep(TokenizerProcessorStep):
    """LeRobot's tokenizer step, memoised per instruction batch.

    In an episode the instruction never changes, yet the preprocessor runs every control step; the cache
    turns each repeat into a dict lookup. Entries are tensors nobody mutates downstream (the device step
    copies when it moves them). Bounded, since training batches mix instructions.
    """

    cache_size: int = 256

    def __post_init__(self):
        super().__post_init__()
        self._cache: dict[tuple[str, ...], dict[str, torch.Tensor]] = {}

    def _tokenize_text(self, text):
        key = (text,) if isinstance(text, str) else tuple(text)
        hit = self._cache.get(key)
        if hit is None:
            hit = super()._tokenize_text(text)
            if len(self._cache) >= self.cache_size:
                self._cache.pop(next(iter(self._cache)))
            self._cache[key] = hit
        return hit

    def get_config(self) -> dict[str, Any]:
        return {**super().get_config(), "cache_size": self.cache_size}


def make_hiervla_pre_post_processors(
    config: HierVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    steps = make_default_policy_processor_steps(config, dataset_stats)
    state = config.robot_state_feature
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        HierVLAInputCheckStep(
            camera_keys=[config.side_camera_key, config.wrist_camera_key],
            state_dim=state.shape[0] if state is not None else 0,
            cached_in_training=[config.side_camera_key] if config.skill_from_cache else [],
        ),
        # A tokenizer *name*, never a live object: the step must serialise to JSON for the hub.
        CachedTokenizerStep(
            tokenizer_name=config.vlm_model_name,
            max_length=config.tokenizer_max_length,
            padding="max_length",
            padding_side="right",
            truncation=True,
        ),
        steps.to_device,
        steps.normalize,
    ]
    output_steps = [steps.unnormalize, steps.to_cpu]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
