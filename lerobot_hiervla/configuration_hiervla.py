"""HierVLA configuration: every field documented, validated in `__post_init__`.

Defaults follow the paper (arXiv "Toward Hierarchical VLA Models with Continuous Skill Abstraction") and
LIBERO's conventions: 20 Hz control, 256² side (`agentview`) + wrist cameras, an 8-d state
(EEF position, axis-angle, 2 gripper joints), 7-d delta-EEF actions in [-1, 1].
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig, LRSchedulerConfig

from .state_features import ROTATION_MODES

STAGES = ("skill", "control", "joint")
SMOLVLM2_500M = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"
STAGE2_EMA_DECAY = 0.999  # ema_decay's default in stage 2 (see the field)


@PreTrainedConfig.register_subclass("hiervla")
@dataclass
class HierVLAConfig(PreTrainedConfig):
    # ---------------------------------------------------------------- inputs / outputs
    n_obs_steps: int = 1  # one observation frame; the recent EEF trajectory comes from the state history
    # Action chunk predicted by the low level: 10 steps = 0.5 s at LIBERO's 20 Hz (paper: chunk of 10).
    chunk_size: int = 10
    # Actions executed per low-level call, 1..chunk_size. Paper's Table II: 1 is its headline setting.
    n_action_steps: int = 1
    side_camera_key: str = "observation.images.image"  # LIBERO agentview (the VLM's side view)
    wrist_camera_key: str = "observation.images.image2"  # LIBERO eye-in-hand (VLM + low level)
    # First `eef_pose_dims` entries of `observation.state` are the EEF pose (LIBERO: xyz + axis-angle);
    # the rest are the gripper state (LIBERO: 2 finger joints). Waypoints are (pose, gripper).
    eef_pose_dims: int = 6
    # How the pose's orientation is stored: "axis_angle" (LIBERO; pose dims 3:6) is mapped to a continuous
    # 6-D rotation before anything compares or regresses states (see state_features.py); "none" treats
    # every pose dim as Euclidean.
    state_rotation: str = "axis_angle"
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # images stay in [0, 1]; each encoder rescales itself
            # The policy maps the raw state to continuous features and normalises those itself, with
            # statistics fitted on the training data and saved in the checkpoint (state_features.py);
            # a normalised axis-angle cannot be turned back into a rotation, so STATE must stay raw.
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    # ---------------------------------------------------------------- high level (VLM + skill encoder)
    vlm_model_name: str = SMOLVLM2_500M  # hub id or local folder loadable by AutoModelForImageTextToText
    # True: pretrained VLM weights are loaded (the paper's setting). False: the architecture is read from
    # `vlm_model_name`'s config and initialised at random (benchmarks, architecture tests). When a HierVLA
    # checkpoint is loaded the VLM is always built from config: its weights are in the checkpoint.
    load_vlm_weights: bool = True
    # LM layers kept: SmolVLA shows the first half of SmolVLM2's 32 layers carries the features a policy
    # needs, at half the cost. 0 keeps all layers.
    num_vlm_layers: int = 16
    # Freezing fits *pretrained* VLM weights only: SigLIP is 80 % of the VLM's cost and is frozen as in
    # SmolVLA, and the paper's VLM is a feature extractor for a light skill encoder. A VLM whose weights are
    # random (built from a config, `load_vlm_weights=false`, or a local folder of untrained weights) learns
    # nothing while frozen: train it in stage 1 with --policy.freeze_vision_encoder=false
    # --policy.freeze_vlm_text=false (the learning-study configs do).
    freeze_vision_encoder: bool = True
    freeze_vlm_text: bool = True
    # Square image size fed to the VLM; None = the VLM's own (512 for SmolVLM2). Resize-with-pad, no tiling.
    vlm_image_size: int | None = None
    tokenizer_max_length: int = 48  # LIBERO instructions are < 20 words
    skill_dim: int = 128  # dimension d of the continuous skill embedding z
    skill_encoder_dim: int = 512  # width of the skill encoder's attention pooling / MLP
    skill_encoder_heads: int = 8
    # Control steps per VLM query (the skill horizon). 10 = 0.5 s at 20 Hz: one VLM call per action chunk,
    # which is the rate a monolithic VLA with chunk 10 pays, and the floor `hiervla-bench` measures against.
    skill_horizon: int = 10
    # Query times (control steps from the horizon start) of the waypoints; None = [midpoint, endpoint].
    waypoint_query_times: list[int] | None = None
    eef_history_length: int = 5  # recent EEF trajectory fed to the waypoint decoder: 0.25 s at 20 Hz
    waypoint_hidden_dim: int = 256
    waypoint_layers: int = 3

    # ---------------------------------------------------------------- skill-space objective
    snn_temperature: float = 0.1  # T in exp(-||z_i - z_j||² / T); z is L2-normalised so ||.||² in [0, 4]
    # sigma in w_ij = exp(-D_traj(i, j) / sigma), D_traj the mean squared gap of normalised futures.
    traj_similarity_bandwidth: float = 0.5
    snn_loss_weight: float = 1.0
    waypoint_pose_loss_weight: float = 1.0
    waypoint_gripper_loss_weight: float = 0.5
    flow_loss_weight: float = 1.0

    # ---------------------------------------------------------------- low level (flow matching)
    wrist_image_size: int = 128  # the low level's wrist view: ResNet-18 at 128² costs ~10 ms on a CPU core
    # torchvision ResNet-18 state dict (.pth/.safetensors) to start the wrist encoder from; None = scratch
    # (the paper trains from scratch on LIBERO).
    wrist_encoder_weights: str | None = None
    low_level_dim: int = 256
    low_level_layers: int = 4
    low_level_heads: int = 4
    low_level_dropout: float = 0.0
    # "full": every denoiser token attends to every token. "prefix": the conditioning tokens (wrist,
    # state, k, waypoints) attend only among themselves, so their keys/values are computed once per
    # low-level call instead of once per Euler step (the action tokens still see everything).
    low_level_attention: str = "full"
    # What the low level is told about the current skill. "waypoints" (the method): the decoder's waypoints
    # relative to the current state, with their time-to-go. "skill": the skill embedding z itself, one token,
    # and no waypoints; an ablation of the waypoint interface (the decoder is still trained, so both levels
    # see the same losses, but its output no longer reaches the low level).
    low_level_conditioning: str = "waypoints"
    num_denoise_steps: int = 10  # Euler steps at inference (paper: 10)
    # Beta(1.5, 1.0) timestep sampling over [0.001, 1], the openpi/SmolVLA convention.
    time_sampling_beta_alpha: float = 1.5
    time_sampling_beta_beta: float = 1.0

    # ---------------------------------------------------------------- training stages
    # "skill" (stage 1), "control" (stage 2, high level frozen) or "joint" (both levels at once; needs
    # skill_horizon=1, because a training sample carries the images of one frame only, and a low level
    # trained at k = 0 alone would run untrained at k = 1..H-1 at inference).
    stage: str = "skill"
    # Stage-1 `pretrained_model` folder (or hub id) whose high level + waypoint decoder stage 2 starts from.
    skill_checkpoint: str | None = None
    # Stage 2 with a frozen high level: compute z once per dataset frame and reuse it every epoch, so the
    # VLM never runs while training the low level, and the low level trains at every step k of a horizon
    # from z of the horizon's first frame t - k. Stage 2 requires it (the frame t - k is not in the batch).
    use_skill_cache: bool = True
    skill_cache_dir: str | None = None  # None = ~/.cache/lerobot_hiervla/skill_cache
    skill_cache_batch_size: int = 16
    # Stage 2: > 0 keeps an exponential moving average of the waypoint decoder and low level (decay per
    # optimizer step: 0.999 averages over the last ~1000 steps), acts with it and saves it with every
    # checkpoint. 0 = off: act with the last weights. None = STAGE2_EMA_DECAY in stage 2 ("control") and 0
    # otherwise. On by default because a checkpoint taken while the learning rate is still high acts with
    # the noise of its last updates: in the learning study, checkpoints in the middle of stage 2 scored 20-56
    # points higher with the average, and at no checkpoint more than one episode of 50 lower.
    ema_decay: float | None = None
    # With ema_decay > 0, act with the average (True) or with the live weights (False): one checkpoint holds
    # both, so `lerobot-eval --policy.act_with_ema=false` evaluates the live weights of the same run.
    act_with_ema: bool = True

    # ---------------------------------------------------------------- inference fast paths
    inference_dtype: str = "float32"  # "bfloat16" runs the VLM in bf16 at inference (CPU AMX / GPU)
    compile_low_level: bool = False  # torch.compile the low level's denoiser (GPU; CUDA graphs via mode)
    compile_mode: str = "reduce-overhead"
    # Asynchronous skills: K > 0 starts the next horizon's VLM query in a background thread K steps before
    # the horizon ends, on that step's observation, so the control loop does not stall on the VLM at the
    # boundary (it waits only if the query has not finished). 0 = the paper's schedule (query at the
    # boundary, on the boundary's observation). Acting on a skill computed K steps early is a trade-off.
    skill_prefetch_steps: int = 0

    # ---------------------------------------------------------------- optimisation presets per stage
    optimizer_lr: float | None = None  # None = the stage's preset below
    skill_stage_lr: float = 1e-4
    control_stage_lr: float = 1e-4
    joint_stage_lr: float = 5e-5
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 10.0
    scheduler_warmup_steps: int = 500  # capped at a tenth of the run when the decay follows --steps
    # Cosine decay length; None = the run's own --steps, so the schedule ends where training ends.
    scheduler_decay_steps: int | None = None
    scheduler_decay_lr: float = 2.5e-6

    # LeRobot's base defaults to True, which makes a plain `lerobot-train` die asking for a repo_id.
    push_to_hub: bool = False

    @property
    def skill_from_cache(self) -> bool:
        """Stage 2 training takes z from the skill cache, so its batches need no side camera."""
        return self.stage == "control" and self.use_skill_cache

    def __post_init__(self):
        super().__post_init__()

        def need(cond: bool, msg: str):
            if not cond:
                # Logged as well as raised: a CLI parser (draccus) replaces the exception's text with
                # "Couldn't instantiate class", and the user must still read which field is wrong.
                logging.getLogger(__name__).error("HierVLAConfig: %s", msg)
                raise ValueError(f"HierVLAConfig: {msg}")

        need(self.stage in STAGES, f"stage={self.stage!r}; choose one of {STAGES} (--policy.stage=...).")
        need(
            self.stage != "control" or bool(self.skill_checkpoint),
            "stage='control' trains the low level on a frozen stage-1 high level and needs "
            "--policy.skill_checkpoint=<stage-1 output>/checkpoints/last/pretrained_model (or a hub id).",
        )
        need(self.chunk_size >= 1, f"chunk_size={self.chunk_size} must be >= 1.")
        need(
            1 <= self.n_action_steps <= self.chunk_size,
            f"n_action_steps={self.n_action_steps} must be in 1..chunk_size={self.chunk_size}.",
        )
        need(self.n_obs_steps == 1, f"n_obs_steps={self.n_obs_steps}: HierVLA uses one frame; set 1.")
        need(self.skill_horizon >= 1, f"skill_horizon={self.skill_horizon} must be >= 1.")
        need(
            self.stage != "joint" or self.skill_horizon == 1,
            f"stage='joint' with skill_horizon={self.skill_horizon}: a joint training sample holds one frame, so "
            "the low level would only learn k = 0 while inference runs it at k = 0..H-1. Train in two stages "
            "(--policy.stage=skill, then --policy.stage=control with the skill cache), or use skill_horizon=1.",
        )
        need(
            self.stage != "control" or self.use_skill_cache,
            "stage='control' with use_skill_cache=false: stage 2 trains the low level at every step k of a "
            "horizon from z of the horizon's first frame t - k, which only the skill cache provides (that "
            "frame's images are not in the batch). Keep --policy.use_skill_cache=true.",
        )
        need(
            self.state_rotation in ROTATION_MODES,
            f"state_rotation={self.state_rotation!r}; choose one of {ROTATION_MODES}.",
        )
        need(
            self.state_rotation != "axis_angle" or self.eef_pose_dims == 6,
            f"state_rotation='axis_angle' needs eef_pose_dims=6 (xyz + axis-angle), got {self.eef_pose_dims}; "
            "set --policy.state_rotation=none for a state without an axis-angle orientation.",
        )
        state_mode = self.normalization_mapping.get("STATE", NormalizationMode.IDENTITY)
        need(
            state_mode == NormalizationMode.IDENTITY,
            f"normalization_mapping['STATE']={getattr(state_mode, 'value', state_mode)!r}: HierVLA normalises "
            "the state itself (continuous rotation features, statistics fitted on the training data and saved "
            "with the policy); a normalised axis-angle cannot be turned back into a rotation. Keep STATE at "
            "IDENTITY.",
        )
        need(
            self.scheduler_decay_steps is None or self.scheduler_decay_steps >= 1,
            f"scheduler_decay_steps={self.scheduler_decay_steps} must be >= 1, or None to follow --steps.",
        )
        if (self.stage in ("skill", "joint") and not self.load_vlm_weights and self.freeze_vision_encoder
                and self.freeze_vlm_text):
            logging.warning(
                "HierVLA: the VLM is built with random weights (load_vlm_weights=false) and frozen, so it "
                "cannot learn; train it with --policy.freeze_vision_encoder=false --policy.freeze_vlm_text=false."
            )
        if self.waypoint_query_times is None:
            self.waypoint_query_times = [max(1, self.skill_horizon // 2), self.skill_horizon]
        self.waypoint_query_times = [int(q) for q in self.waypoint_query_times]
        need(
            len(self.waypoint_query_times) >= 1
            and all(1 <= q <= self.skill_horizon for q in self.waypoint_query_times),
            f"waypoint_query_times={self.waypoint_query_times} must be steps in 1..skill_horizon="
            f"{self.skill_horizon} (default: midpoint and endpoint).",
        )
        need(self.eef_history_length >= 1, f"eef_history_length={self.eef_history_length} must be >= 1.")
        need(self.num_vlm_layers >= 0, f"num_vlm_layers={self.num_vlm_layers} must be >= 0 (0 = all).")
        need(self.skill_dim >= 2, f"skill_dim={self.skill_dim} must be >= 2.")
        need(
            self.skill_encoder_dim % self.skill_encoder_heads == 0,
            f"skill_encoder_dim={self.skill_encoder_dim} must be divisible by skill_encoder_heads="
            f"{self.skill_encoder_heads}.",
        )
        need(
            self.low_level_dim % self.low_level_heads == 0 and self.low_level_dim % 2 == 0,
            f"low_level_dim={self.low_level_dim} must be even and divisible by low_level_heads="
            f"{self.low_level_heads}.",
        )
        need(self.low_level_attention in ("full", "prefix"),
             f"low_level_attention={self.low_level_attention!r}; expected 'full' or 'prefix'.")
        need(self.low_level_conditioning in ("waypoints", "skill"),
             f"low_level_conditioning={self.low_level_conditioning!r}; expected 'waypoints' (the method) or "
             f"'skill' (z instead of waypoints, an ablation).")
        need(self.snn_temperature > 0, f"snn_temperature={self.snn_temperature} must be > 0.")
        need(
            self.traj_similarity_bandwidth > 0,
            f"traj_similarity_bandwidth={self.traj_similarity_bandwidth} must be > 0.",
        )
        for name in ("snn_loss_weight", "waypoint_pose_loss_weight", "waypoint_gripper_loss_weight",
                     "flow_loss_weight"):
            need(getattr(self, name) >= 0, f"{name}={getattr(self, name)} must be >= 0.")
        need(self.num_denoise_steps >= 1, f"num_denoise_steps={self.num_denoise_steps} must be >= 1.")
        need(self.wrist_image_size >= 32, f"wrist_image_size={self.wrist_image_size} must be >= 32.")
        need(
            self.vlm_image_size is None or self.vlm_image_size >= 16,
            f"vlm_image_size={self.vlm_image_size} must be None (the VLM's own) or >= 16.",
        )
        need(self.tokenizer_max_length >= 4, f"tokenizer_max_length={self.tokenizer_max_length} is too short.")
        need(
            self.inference_dtype in ("float32", "bfloat16"),
            f"inference_dtype={self.inference_dtype!r}; choose 'float32' or 'bfloat16'.",
        )
        need(
            self.side_camera_key != self.wrist_camera_key,
            f"side_camera_key and wrist_camera_key are both {self.side_camera_key!r}; they must differ.",
        )
        need(self.eef_pose_dims >= 1, f"eef_pose_dims={self.eef_pose_dims} must be >= 1.")
        need(self.skill_cache_batch_size >= 1, "skill_cache_batch_size must be >= 1.")
        if self.ema_decay is None:
            self.ema_decay = STAGE2_EMA_DECAY if self.stage == "control" else 0.0
        need(0.0 <= self.ema_decay < 1.0, f"ema_decay={self.ema_decay} must be in [0, 1) (0 = no weight average).")
        need(
            self.ema_decay == 0.0 or self.stage == "control",
            f"ema_decay={self.ema_decay} averages the weights stage 2 trains; with stage={self.stage!r} pass "
            "--policy.ema_decay=0 (or train the low level with --policy.stage=control).",
        )
        need(
            0 <= self.skill_prefetch_steps < self.skill_horizon,
            f"skill_prefetch_steps={self.skill_prefetch_steps} must be in 0..skill_horizon-1="
            f"{self.skill_horizon - 1} (0 = query the VLM at the horizon boundary).",
        )

    # ---------------------------------------------------------------- LeRobot hooks
    def validate_features(self) -> None:
        """Fail early, naming the key and the fix, when the dataset/env features don't fit HierVLA."""
        images = self.image_features
        for role, key in (("side_camera_key", self.side_camera_key), ("wrist_camera_key", self.wrist_camera_key)):
            if key not in images:
                raise ValueError(
                    f"HierVLA needs camera {key!r} ({role}) but the input features have cameras "
                    f"{sorted(images)}; pass --policy.{role}=<one of them> or --rename_map."
                )
            shape = images[key].shape
            if len(shape) != 3 or shape[0] != 3:
                raise ValueError(f"camera {key!r} has shape {tuple(shape)}; expected (3, H, W).")
        state = self.robot_state_feature
        if state is None:
            raise ValueError(
                "HierVLA needs 'observation.state' (EEF pose + gripper, LIBERO: 8-d) in the input features."
            )
        if state.shape[0] <= self.eef_pose_dims:
            raise ValueError(
                f"observation.state has {state.shape[0]} dims but eef_pose_dims={self.eef_pose_dims}: the "
                "state must hold the EEF pose followed by the gripper state (LIBERO: 8 = 3 pos + 3 "
                "axis-angle + 2 gripper); set --policy.eef_pose_dims."
            )
        if self.action_feature is None:
            raise ValueError("HierVLA needs an 'action' output feature (LIBERO: 7-d).")
        if self.action_feature.type is not FeatureType.ACTION:
            raise ValueError("the 'action' feature must have type ACTION.")

    @property
    def state_dim(self) -> int:
        return self.robot_state_feature.shape[0]

    @property
    def action_dim(self) -> int:
        return self.action_feature.shape[0]

    @property
    def stage_lr(self) -> float:
        if self.optimizer_lr is not None:
            return self.optimizer_lr
        return {"skill": self.skill_stage_lr, "control": self.control_stage_lr, "joint": self.joint_stage_lr}[
            self.stage
        ]

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.stage_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> "CosineScheduleFollowingSteps":
        return CosineScheduleFollowingSteps(
            peak_lr=self.stage_lr,
            decay_lr=self.scheduler_decay_lr,
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
        )

    @property
    def observation_delta_indices(self) -> None:
        # Future states come from an index lookup (see future_states.py), never from extra video frames.
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None


@LRSchedulerConfig.register_subclass("hiervla_cosine")
@dataclass
class CosineScheduleFollowingSteps(LRSchedulerConfig):
    """LeRobot's cosine decay with warm-up whose decay, unless set, lasts exactly the run's `--steps`.

    LeRobot's own `cosine_decay_with_warmup` shrinks a schedule longer than the run but never stretches
    a shorter one: with 30k decay steps a 60k-step run would spend its second half at the floor.
    """

    num_warmup_steps: int = 500
    num_decay_steps: int | None = None
    peak_lr: float = 1e-4
    decay_lr: float = 2.5e-6

    def resolved(self, num_training_steps: int) -> tuple[int, int]:
        """(warm-up, decay) steps for a run of `num_training_steps`."""
        if self.num_decay_steps is not None:
            return self.num_warmup_steps, self.num_decay_steps
        return min(self.num_warmup_steps, max(num_training_steps // 10, 1)), max(num_training_steps, 1)

    def build(self, optimizer, num_training_steps: int):
        warmup, decay = self.resolved(num_training_steps)
        logging.info("HierVLA LR schedule: %d warm-up steps, cosine decay over %d steps (run: %d steps)",
                     warmup, decay, num_training_steps)
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=warmup, num_decay_steps=decay, peak_lr=self.peak_lr, decay_lr=self.decay_lr
        ).build(optimizer, num_training_steps)
