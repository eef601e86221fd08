"""The study's protocol: settings and their defaults, the workdir layout, each policy's flags and why.

Everything a reader needs to reproduce or judge the study is fixed here, before any evaluation is
looked at: the policies' hyper-parameters are LeRobot's defaults or HierVLA's configuration defaults,
narrowed only where this machine's compute or the offline setting requires it (`CHANGES` lists each
change with its reason; the report prints that list).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

REPO_ID = "local/hiervla_study"
POLICIES = ("hiervla", "smolvla", "act", "diffusion")
# Ablations of HierVLA: name -> extra flags for both stages. Selectable with --policies.
ABLATIONS = {
    "hiervla_snn0": ["--policy.snn_loss_weight=0"],
    "hiervla_h5": ["--policy.skill_horizon=5"],
    "hiervla_h20": ["--policy.skill_horizon=20"],
    # The waypoint interface: the low level conditioned on z itself instead of the decoder's waypoints.
    "hiervla_nowp": ["--policy.low_level_conditioning=skill"],
    # The low level whose conditioning is computed once per call: does the faster design cost success?
    "hiervla_prefix": ["--policy.low_level_attention=prefix"],
}
# Ablations that change only the low level: they start stage 2 from HierVLA's own stage-1 checkpoint, so
# the one thing that differs from HierVLA is the change itself, and their stage 2 trains exactly as many steps as
# HierVLA's finished stage 2 (not a wall-clock budget, which buys other step counts wherever the pace differs).
SHARED_STAGE1 = ("hiervla_nowp", "hiervla_prefix")
KNOWN_POLICIES = POLICIES + tuple(ABLATIONS)
# Every HierVLA stage 2 keeps an average of its weights beside the trained ones (`WeightAverage`): the average
# never feeds back into training, so one run gives both models, and evaluating each from the same checkpoint
# compares them on the same weight trajectory (a second run would only repeat the first). Its checkpoints act
# with the trained weights, as the study's HierVLA always has; the `hiervla@ema` variants act with the average.
EMA_DECAY = 0.999
NAS_SWEEP = (1, 2, 3, 5, 10)  # Table II: executed low-level steps per chunk (chunk size 10)
STEPS = ("demos", "probe", "train", "eval", "report")  # the order they run in
DEFAULT_STEPS = ("demos", "train", "eval", "report")  # `probe` (learning rates on the training data) on request
HIERVLA_STAGE1_SHARE = 1 / 3  # of a HierVLA run's wall-clock budget; stage 2 gets what is left

# Settings that define data or trained models: a rerun in the same workdir must not change them.
FROZEN_FOR_DATA = ("suite", "task_ids", "demos_per_task", "init_state_offset", "image_size", "val_episodes")
FROZEN_FOR_MODELS = ("train_minutes", "batch_size", "vlm_size", "fixed_steps", "n_checkpoints", "seed")
FROZEN_FOR_EVAL = ("eval_episodes", "episode_length")


@dataclass
class Settings:
    suite: str = "libero_object"
    task_ids: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4])
    policies: list[str] = field(default_factory=lambda: list(POLICIES))
    train_minutes: float = 40.0
    eval_episodes: int = 10
    image_size: int = 128
    demos_per_task: int = 40
    init_state_offset: int = 10  # init states 0..offset-1 are never recorded: they are the eval states
    val_episodes: int = 0  # recorded episodes per task held out of training (a validation split)
    batch_size: int = 16
    vlm_size: str = "small"  # "small" (the study's VLM) or "tiny" (vlm_factory's toy, for tests)
    n_checkpoints: int = 5  # checkpoints per training run (the learning curve)
    fixed_steps: int | None = None  # skip calibration and train exactly this many steps per run
    episode_length: int | None = None  # lerobot-eval --env.episode_length (None = LeRobot's per-suite max)
    nas_sweep: bool = True
    # More lerobot-eval seeds for the n_action_steps sweep: each evaluates the same init states again with other
    # sampling noise, so the sweep's rows rest on more than one draw per init state (50 episodes at ~90 %
    # success give a row a standard error of ~4 points, the size of the differences Table II looks for).
    sweep_seeds: list[int] = field(default_factory=list)
    curve: bool = True  # evaluate intermediate checkpoints of HierVLA and the best peer
    ema_eval: bool = True  # also evaluate HierVLA's checkpoints acting with its stage 2's weight average
    prefetch_eval: int = 0  # K > 0: also evaluate the final HierVLA with --policy.skill_prefetch_steps=K
    eval_workers: int = 1  # lerobot-eval processes at once (one (policy, task) each; results do not depend on it)
    demo_workers: int = 1  # hiervla-demos simulator processes (each episode is seeded by its init state, not its worker)
    seed: int = 0
    # Extra lerobot-train flags per policy, e.g. {"smolvla": ["--policy.optimizer_lr=1e-3"]}, appended after the
    # study's own (so they win); flags given for "hiervla" apply to its ablations too. For settings chosen on the
    # training data (a learning-rate probe); the report lists them.
    policy_flags: dict[str, list[str]] = field(default_factory=dict)
    # `--steps probe`: learning rates tried per policy (its LeRobot default is always added), steps per try.
    probe_lrs: list[float] = field(default_factory=lambda: [1e-4, 3e-4, 1e-3])
    probe_steps: int = 400
    quick: bool = False

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def quick_settings(s: Settings, explicit: set[str]) -> Settings:
    """`--quick`: 1 task, 3 demos, 3 min training per policy, 2 eval episodes of <= 100 steps, no sweep or curve.

    Flags given on the command line win over these.
    """
    # Episodes are cut at 100 steps: a quick run checks the plumbing (its policies train for minutes and do
    # not succeed), and 280-step libero_object episodes cost ~10 min each on a busy 2-core CPU.
    quick = dict(task_ids=s.task_ids[:1], demos_per_task=3, train_minutes=3.0, eval_episodes=2,
                 n_checkpoints=2, curve=False, nas_sweep=False, ema_eval=False, episode_length=100, probe_steps=40)
    for k, v in quick.items():
        if k not in explicit:
            setattr(s, k, v)
    s.quick = True
    return s


class Layout:
    """Where everything lives under the workdir."""

    def __init__(self, workdir: str | Path):
        self.root = Path(workdir).resolve()
        self.settings = self.root / "study.json"
        self.data = self.root / "data"
        self.vlm = self.root / "vlm"
        self.runs = self.root / "runs"
        self.evals = self.root / "eval"
        self.logs = self.root / "logs"
        self.ledger = self.root / "ledger.jsonl"
        self.skill_cache = self.root / "skill_cache"

    def run(self, name: str) -> Path:
        return self.runs / name

    def eval_dir(self, variant: str, task_id: int) -> Path:
        return self.evals / variant / f"task{task_id}"


# ----------------------------------------------------------------------------------------- environment
def subprocess_env(extra: dict | None = None) -> dict:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "egl"), "TOKENIZERS_PARALLELISM": "false"}
    env.update(extra or {})
    return env


def bin_path(name: str) -> str:
    candidate = Path(sys.executable).with_name(name)
    return str(candidate) if candidate.exists() else name


# ----------------------------------------------------------------------------------------- the VLM
# The study's VLM: the SmolVLM classes at a size a 2-core CPU trains in minutes (~6 M parameters), larger
# than the demo's toy (32-d vision, 64-d text at 64 px). Images at 128 px = the recorded image size, patch 16
# -> 64 patches, pixel-shuffle 2 -> 16 tokens per image.
SMALL_VLM = dict(
    vision=dict(hidden_size=192, intermediate_size=768, num_hidden_layers=4, num_attention_heads=3,
                image_size=128, patch_size=16),
    text=dict(hidden_size=256, intermediate_size=768, num_hidden_layers=4, num_attention_heads=4,
              num_key_value_heads=2, head_dim=64),
    scale_factor=2,
)


def vlm_layers_and_size(vlm_size: str) -> tuple[int, int]:
    if vlm_size == "tiny":
        return 4, 64
    return SMALL_VLM["text"]["num_hidden_layers"], SMALL_VLM["vision"]["image_size"]


# ----------------------------------------------------------------------------------------- policy flags
# Byte-level tokenizer: one token per character; LIBERO instructions are < 64 characters.
TOKENS = 64

HIERVLA_SIZE_FLAGS = [
    "--policy.skill_dim=64", "--policy.skill_encoder_dim=128", "--policy.skill_encoder_heads=4",
    "--policy.waypoint_hidden_dim=128", "--policy.low_level_dim=128", "--policy.low_level_layers=3",
    "--policy.low_level_heads=4", "--policy.wrist_image_size=96", f"--policy.tokenizer_max_length={TOKENS}",
]
TINY_HIERVLA_SIZE_FLAGS = [
    "--policy.skill_dim=16", "--policy.skill_encoder_dim=32", "--policy.skill_encoder_heads=4",
    "--policy.waypoint_hidden_dim=32", "--policy.low_level_dim=32", "--policy.low_level_layers=1",
    "--policy.low_level_heads=2", "--policy.wrist_image_size=32", f"--policy.tokenizer_max_length={TOKENS}",
]

# Test-only toy sizes of the peers (`--vlm-size tiny`, the plumbing test); never used by a real study.
TINY_PEER_FLAGS = {
    "act": ["--policy.dim_model=64", "--policy.dim_feedforward=128", "--policy.n_encoder_layers=1",
            "--policy.chunk_size=10", "--policy.n_action_steps=10"],
    "diffusion": ["--policy.down_dims=[16,32]", "--policy.horizon=16", "--policy.diffusion_step_embed_dim=16",
                  "--policy.n_groups=4", "--policy.spatial_softmax_num_keypoints=4"],
    "smolvla": ["--policy.chunk_size=10", "--policy.n_action_steps=10"],
}

# Diffusion Policy's LR warmup: about a tenth of the ~500 steps 120 CPU-minutes buy it on a 2-core CPU (the cap
# HierVLA's schedule puts on its own warmup).
DIFFUSION_WARMUP_STEPS = 50

# Every change to a policy's defaults, with its reason (printed in the report).
CHANGES = {
    "all": [
        ("--policy.device=cpu", "the study machine has no GPU"),
        ("--policy.push_to_hub=false", "offline; LeRobot's default push needs a hub repo id"),
        ("--batch_size=16 (default) for every policy", "one batch size for all, the size that learned in a HierVLA trial here"),
        ("--steps from a timed calibration", "equal wall-clock per policy; the LR schedules fit the step count"),
    ],
    "hiervla": [
        ("stage 1 --policy.freeze_vlm_text=false --policy.freeze_vision_encoder=false",
         "no pretrained VLM weights exist offline: a frozen random VLM learns nothing"),
        ("small widths (skill 64, low level 128 x 3 layers, wrist 96 px, ...)",
         "CPU budget; these sizes learned in a trial here"),
        (f"--policy.tokenizer_max_length={TOKENS}", "the byte-level tokenizer spends one token per character"),
        ("stage 2 --policy.skill_cache_dir=<workdir>/skill_cache", "cache inside the workdir; its build counts in the budget"),
        (f"stage 2 --policy.ema_decay={EMA_DECAY} --policy.act_with_ema=false",
         "stage 2 keeps an average of the trained weights beside them by default and acts with it; the hiervla "
         "rows act with the trained weights, as the peers (which keep no average) do, and the hiervla@ema rows "
         "with the average (training unchanged; its update costs ~14 ms of a ~0.5 s step here)"),
    ],
    "smolvla": [
        ("--policy.vlm_model_name=<workdir>/vlm --policy.load_vlm_weights=false (LeRobot's default)",
         "the same small VLM as HierVLA, built from the folder's config in float32 with its own random draw: "
         "LeRobot loads saved VLM weights only in bf16, which makes a training step ~12x slower on a CPU "
         "without bf16 arithmetic (Zen 3), and every other policy trains in float32"),
        ("--policy.train_expert_only=false --policy.freeze_vision_encoder=false",
         "SmolVLA freezes the whole VLM by default (pretrained features); a random VLM must be trained "
         "(LeRobot still freezes the LM head, the final norm and the last LM layer, which the expert never reads)"),
        ("--policy.num_vlm_layers=<all layers of the small VLM>", "the small VLM has fewer than the default 16"),
        ("--policy.resize_imgs_with_padding=[S,S] (S = the VLM's image size)", "the default 512 is SigLIP-500M's size"),
        (f"--policy.tokenizer_max_length={TOKENS}", "the byte-level tokenizer spends one token per character"),
    ],
    "act": [
        ("--policy.pretrained_backbone_weights=null", "offline: the ImageNet ResNet-18 weights cannot be downloaded"),
    ],
    "diffusion": [
        ("--policy.pretrained_backbone_weights=null", "offline: the ImageNet ResNet-18 weights cannot be downloaded"),
        ("--policy.crop_shape only when the image is smaller than 84 px (0.875 x size)", "the crop must fit the image"),
        (f"--policy.scheduler_warmup_steps={DIFFUSION_WARMUP_STEPS} (default 500)",
         "the budget: 120 CPU-minutes buy ~500-1500 steps; under the default warmup the rate would still be "
         "climbing at the end of a ~500-step run, with none of its cosine decay. Diffusers' cosine schedule does "
         "not shrink its warmup to the run as LeRobot's own schedule does for SmolVLA"),
        ("evaluation with DDIM, 10 denoising steps (training unchanged)",
         "DDPM-100 costs ~29 s per chunk on this CPU, ~15 h for the study's evaluation; DDIM-10 ~2.8 s"),
    ],
}

EVAL_OVERRIDES = {
    "diffusion": ["--policy.noise_scheduler_type=DDIM", "--policy.num_inference_steps=10"],
}


def base_policy(name: str) -> str:
    return "hiervla" if name.startswith("hiervla") else name


def user_policy_flags(policy: str, policy_flags: dict[str, list[str]]) -> list[str]:
    """The `--policy-flag` flags that apply to `policy` (an ablation gets HierVLA's, then its own)."""
    names = ["hiervla", policy] if base_policy(policy) == "hiervla" and policy != "hiervla" else [policy]
    return [f for n in names for f in policy_flags.get(n, [])]


def parse_policy_flags(items: list[str]) -> dict[str, list[str]]:
    """`POLICY=FLAG` strings (FLAG a lerobot-train flag, e.g. `smolvla=--policy.optimizer_lr=1e-3`) -> a dict."""
    out: dict[str, list[str]] = {}
    for item in items:
        policy, sep, flag = item.partition("=")
        if not sep or policy not in KNOWN_POLICIES or not flag.startswith("--") or "=" not in flag:
            raise ValueError(f"--policy-flag {item!r}: expected POLICY=--key=value with POLICY one of "
                             f"{', '.join(KNOWN_POLICIES)}, e.g. smolvla=--policy.optimizer_lr=1e-3")
        out.setdefault(policy, []).append(flag)
    return out


def train_flags(policy: str, settings: Settings, layout: Layout) -> list[str]:
    """lerobot-train flags for `policy` (HierVLA: the flags shared by both stages), `--policy-flag`s last."""
    return [*_study_flags(policy, settings, layout), *user_policy_flags(policy, settings.policy_flags)]


def _study_flags(policy: str, settings: Settings, layout: Layout) -> list[str]:
    common = ["--policy.device=cpu", "--policy.push_to_hub=false"]
    n_layers, vlm_px = vlm_layers_and_size(settings.vlm_size)
    kind = base_policy(policy)
    if settings.vlm_size == "tiny":
        common += TINY_PEER_FLAGS.get(kind, [])
    if kind == "hiervla":
        size = TINY_HIERVLA_SIZE_FLAGS if settings.vlm_size == "tiny" else HIERVLA_SIZE_FLAGS
        return ["--policy.type=hiervla", f"--policy.vlm_model_name={layout.vlm}", "--policy.load_vlm_weights=true",
                f"--policy.num_vlm_layers={n_layers}", *size, *ABLATIONS.get(policy, []), *common]
    if kind == "smolvla":
        return ["--policy.type=smolvla", f"--policy.vlm_model_name={layout.vlm}", "--policy.load_vlm_weights=false",
                "--policy.train_expert_only=false", "--policy.freeze_vision_encoder=false",
                f"--policy.num_vlm_layers={n_layers}", f"--policy.resize_imgs_with_padding=[{vlm_px},{vlm_px}]",
                f"--policy.tokenizer_max_length={TOKENS}", *common]
    if kind == "act":
        return ["--policy.type=act", "--policy.pretrained_backbone_weights=null", *common]
    if kind == "diffusion":
        flags = ["--policy.type=diffusion", "--policy.pretrained_backbone_weights=null",
                 f"--policy.scheduler_warmup_steps={DIFFUSION_WARMUP_STEPS}", *common]
        if settings.image_size < 84:
            c = int(0.875 * settings.image_size) // 4 * 4
            flags.append(f"--policy.crop_shape=[{c},{c}]")
        return flags
    raise ValueError(f"unknown policy '{policy}'; known: {', '.join(KNOWN_POLICIES)}")


def hiervla_stage_flags(stage: str, skill_checkpoint: Path | None, layout: Layout) -> list[str]:
    if stage == "skill":
        return ["--policy.stage=skill", "--policy.freeze_vlm_text=false", "--policy.freeze_vision_encoder=false"]
    return ["--policy.stage=control", f"--policy.skill_checkpoint={skill_checkpoint}",
            "--policy.use_skill_cache=true", f"--policy.skill_cache_dir={layout.skill_cache}",
            "--policy.freeze_vlm_text=false", "--policy.freeze_vision_encoder=false",
            f"--policy.ema_decay={EMA_DECAY}", "--policy.act_with_ema=false"]


def training_episodes(layout: Layout, settings: Settings) -> list[int] | None:
    """Episode indices used for training: all but the last `val_episodes` of each task (None = all)."""
    if settings.val_episodes <= 0:
        return None
    meta = json.loads((layout.data / "meta" / "hiervla_demos.json").read_text())["episodes"]
    by_task: dict[int, list[int]] = {}
    for e in meta:
        by_task.setdefault(e["task_id"], []).append(e["episode_index"])
    keep = []
    for eps in by_task.values():
        keep += sorted(eps)[: max(0, len(eps) - settings.val_episodes)]
    return sorted(keep)
