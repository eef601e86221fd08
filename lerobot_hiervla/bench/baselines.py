"""LeRobot's own policies at their published size, random-initialised offline, and the shared timed loops.

Baselines:
  * SmolVLA (`lerobot.policies.smolvla`): SmolVLM2-500M backbone built from a config-only folder
    (`load_vlm_weights=False`, first `num_vlm_layers=16` LM layers, like the published SmolVLA), its own
    pre/post-processor pipelines (tokeniser, normalisation).
  * Diffusion Policy (`lerobot.policies.diffusion`): `DiffusionConfig` defaults (ResNet-18 per camera,
    1-D conv UNet, horizon 64), `pretrained_backbone_weights=None` so torchvision downloads nothing;
    DDPM with 100 denoising steps and DDIM with 10.

Inputs mimic LIBERO: cameras `observation.images.image` / `observation.images.image2` as float (B,3,256,256)
in [0,1], `observation.state` (B,8), `action` (B,T,7), `task` list[str] of length B.

Every number comes through the policies' real APIs: `preprocessor -> policy.select_action -> postprocessor`
per control step under `torch.inference_mode()` (as `lerobot-eval` does), and
`preprocessor -> policy.forward -> backward -> clip_grad_norm_ -> optimizer.step` per training batch
(as `lerobot-train` does, the optimizer from the policy's own preset).
"""

from __future__ import annotations

import contextlib
import gc
import math
import time
from collections.abc import Callable
from pathlib import Path

import torch

from lerobot_hiervla.bench.timing import PeakRSS, bench_device, param_count, summarize, time_calls

CAMERA_KEYS = ("observation.images.image", "observation.images.image2")
STATE_KEY = "observation.state"
ACTION_KEY = "action"
TASK = "put the black bowl on the plate"


# ----------------------------------------------------------------------------------------------- inputs
def lerobot_features(image_size: int = 256, n_cams: int = 2, state_dim: int = 8, action_dim: int = 7):
    """LIBERO-like `(input_features, output_features)` as LeRobot `PolicyFeature` dicts."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size))
              for k in CAMERA_KEYS[:n_cams]}
    inputs[STATE_KEY] = PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))
    outputs = {ACTION_KEY: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}
    return inputs, outputs


def dummy_stats(input_features: dict, output_features: dict) -> dict:
    """Dataset statistics (mean/std/min/max/quantiles) that make every normaliser well defined.

    Images: per-channel stats shaped (3,1,1); vectors: shaped (D,).
    """
    stats = {}
    for key, feat in {**input_features, **output_features}.items():
        shape = (feat.shape[0], 1, 1) if len(feat.shape) == 3 else tuple(feat.shape)
        base = 0.5 if len(feat.shape) == 3 else 0.0
        stats[key] = {"mean": torch.full(shape, base), "std": torch.full(shape, 0.25),
                      "min": torch.full(shape, base - 1.0), "max": torch.full(shape, base + 1.0),
                      "q01": torch.full(shape, base - 1.0), "q99": torch.full(shape, base + 1.0)}
    return stats


def make_observations(n: int, input_features: dict, batch_size: int = 1, seed: int = 0) -> list[dict]:
    """`n` distinct raw observations: images (B,3,H,W) in [0,1], state (B,D), `task` list[str]."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        obs = {k: torch.rand((batch_size, *f.shape), generator=g) for k, f in input_features.items()}
        obs["task"] = [TASK] * batch_size
        out.append(obs)
    return out


def make_train_batches(n: int, input_features: dict, output_features: dict, batch_size: int,
                       n_obs_steps: int, horizon: int, seed: int = 0) -> list[dict]:
    """`n` raw training batches held in memory.

    Shapes: images (B,3,H,W) when `n_obs_steps == 1` else (B,n_obs_steps,3,H,W); state likewise;
    `action` (B,horizon,A); `action_is_pad` (B,horizon) all False; `task` list[str]; `index` (B,) int64.
    """
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n):
        obs_t = () if n_obs_steps == 1 else (n_obs_steps,)
        b = {k: torch.rand((batch_size, *obs_t, *f.shape), generator=g) for k, f in input_features.items()}
        a_dim = output_features[ACTION_KEY].shape[0]
        b[ACTION_KEY] = torch.randn((batch_size, horizon, a_dim), generator=g) * 0.25
        b["action_is_pad"] = torch.zeros((batch_size, horizon), dtype=torch.bool)
        b["task"] = [TASK] * batch_size
        b["index"] = torch.arange(i * batch_size, (i + 1) * batch_size)
        out.append(b)
    return out


# --------------------------------------------------------------------------------------------- VLM folder
def ensure_vlm_folder(path: str | Path, tiny: bool = False) -> Path:
    """A SmolVLM folder SmolVLA can build from offline: config (+ weights if tiny), tokenizer, image processor.

    `tiny=False`: the published SmolVLM2-500M architecture, config only (random init at build time).
    `tiny=True`: the toy SmolVLM of `vlm_factory` (for the harness smoke test).
    SmolVLA calls `AutoProcessor.from_pretrained(name)`, which needs `preprocessor_config.json`; the
    factory folder has none, so a default `SmolVLMImageProcessor` is saved next to it.
    """
    from transformers.models.smolvlm import SmolVLMImageProcessor

    from lerobot_hiervla import vlm_factory

    path = Path(path)
    if not (path / "config.json").exists():
        (vlm_factory.build_tiny_vlm if tiny else vlm_factory.build_smolvlm2_500m_config_folder)(path)
    if not (path / "preprocessor_config.json").exists():
        SmolVLMImageProcessor().save_pretrained(path)
    return path


# ------------------------------------------------------------------------------------------------ builders
def build_smolvla(vlm_folder: str | Path, features, n_action_steps: int = 1, chunk_size: int = 50,
                  num_vlm_layers: int = 16, image_size: int = 512):
    """SmolVLA at published size (random init). Returns `(policy, preprocessor, postprocessor)`.

    `image_size` is SmolVLA's `resize_imgs_with_padding` (512 for the real SigLIP @512); the smoke test
    passes the tiny VLM's size.
    """
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    inputs, outputs = features
    cfg = SmolVLAConfig(vlm_model_name=str(vlm_folder), load_vlm_weights=False, num_vlm_layers=num_vlm_layers,
                        n_action_steps=n_action_steps, chunk_size=chunk_size, device=str(bench_device()),
                        resize_imgs_with_padding=(image_size, image_size),
                        input_features=dict(inputs), output_features=dict(outputs))
    with contextlib.redirect_stdout(None):  # SmolVLA prints "Reducing the number of VLM layers..."
        policy = SmolVLAPolicy(cfg)
    pre, post = make_smolvla_pre_post_processors(cfg, dataset_stats=dummy_stats(inputs, outputs))
    return policy, pre, post


def build_diffusion(features, n_action_steps: int = 1, scheduler: str = "DDPM",
                    num_inference_steps: int | None = None, tiny: bool = False):
    """Diffusion Policy with `DiffusionConfig` defaults (or a toy UNet when `tiny`). Returns (policy, pre, post).

    `scheduler="DDPM"` with `num_inference_steps=None` denoises 100 steps; "DDIM" with 10 is the fast one.
    """
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

    inputs, outputs = features
    extra = dict(down_dims=(16, 32), horizon=16, diffusion_step_embed_dim=16, n_groups=4,
                 spatial_softmax_num_keypoints=4) if tiny else {}
    cfg = DiffusionConfig(pretrained_backbone_weights=None, noise_scheduler_type=scheduler,
                          num_inference_steps=num_inference_steps, n_action_steps=n_action_steps,
                          device=str(bench_device()), input_features=dict(inputs), output_features=dict(outputs),
                          **extra)
    policy = DiffusionPolicy(cfg)
    pre, post = make_diffusion_pre_post_processors(cfg, dataset_stats=dummy_stats(inputs, outputs))
    return policy, pre, post


# ------------------------------------------------------------------------------------------- timed loops
def autocast_ctx(dtype: str):
    """`torch.autocast` on the bench device for bf16 (weights stay fp32, matmuls run in bf16); a no-op for fp32."""
    if dtype == "bf16":
        return torch.autocast(device_type=bench_device().type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


class CallCounter:
    """Wraps `obj.<name>` on the instance so every call increments `.count`; `restore()` undoes it."""

    def __init__(self, obj, name: str):
        self.obj, self.name, self.count = obj, name, 0
        self._orig = getattr(obj, name)

        def wrapped(*a, **k):
            self.count += 1
            return self._orig(*a, **k)

        setattr(obj, name, wrapped)

    def restore(self):
        setattr(self.obj, self.name, self._orig)


def control_step(policy, pre: Callable | None, post: Callable | None, obs: dict, dtype: str = "fp32"):
    """One control step as `lerobot-eval` runs it: `post(policy.select_action(pre(obs)))` under inference_mode."""
    with torch.inference_mode(), autocast_ctx(dtype):
        batch = pre(obs) if pre is not None else obs
        action = policy.select_action(batch)
        return post(action) if post is not None else action


def _loop_stats(times: list[float], n_warmup: int, period: int, calls_timed: int, episode_len: int) -> dict:
    """The per-loop statistics `closed_loop` and `interleaved_closed_loops` report (seconds per step)."""
    s = summarize(times)
    return {"median_s": s.median, "p90_s": s.p90, "p99_s": s.p99, "mean_s": s.mean, "min_s": s.min, "max_s": s.max,
            "n_steps": len(times), "n_warmup": n_warmup, "period": period, "backbone_calls_timed": calls_timed,
            "backbone_calls_per_episode": math.ceil(episode_len / period), "episode_len": episode_len}


def closed_loop(policy, pre: Callable | None, post: Callable | None, observations: list[dict], n_steps: int,
                n_warmup: int, dtype: str = "fp32", counter: Callable[[], int] | None = None,
                period: int = 1, episode_len: int = 300) -> dict:
    """One closed-loop episode from `policy.reset()`: `n_warmup` untimed steps then `n_steps` timed ones.

    A step is `post(policy.select_action(pre(obs)))` (pre/post skipped when None) under inference_mode;
    observation `i` is `observations[i % len]`. `counter()` returns the backbone calls made so far
    (VLM calls for SmolVLA/HierVLA, UNet rollouts for DP). `period` is the number of steps between
    backbone calls (n_action_steps or skill_horizon); callers make warm-up and timed steps multiples of
    it so the timed mean is an exact amortised cost.

    Returns: {"median_s","p90_s","p99_s","mean_s","min_s","max_s","n_steps","n_warmup","period",
              "backbone_calls_timed", "backbone_calls_per_episode" (at `episode_len` steps), rss fields}.
    """
    policy.reset()
    start = counter() if counter else 0
    n_obs = len(observations)

    def step(i: int):
        return control_step(policy, pre, post, observations[(i + n_warmup) % n_obs], dtype)

    with PeakRSS() as mem:
        for i in range(-n_warmup, 0):
            step(i)
        mid = counter() if counter else 0
        times = time_calls(step, n_steps, n_warmup=0)
    end = counter() if counter else 0
    out = {**_loop_stats(times, n_warmup, period, end - mid, episode_len), "backbone_calls_warmup": mid - start}
    out.update(mem.to_dict())
    return out


def interleaved_closed_loops(runners: dict[str, dict], observations: list[dict], n_rounds: int,
                             probes: dict[str, tuple[Callable[[], object], int]] | None = None,
                             episode_len: int = 300) -> dict:
    """Several closed loops advanced in turn, so the two sides of a ratio between them (or between a loop and a
    call timed alone) see the same machine load: the machine's speed drifts by 10 % and more over minutes.

    runner: {"policy", "pre", "post", "warmup_steps", "steps_per_round", "period", "counter" (backbone calls
    so far, optional), "dtype"}. After every runner's `warmup_steps` untimed steps from `reset()`, each round
    runs `steps_per_round` timed steps of every runner (the order rotates each round, so none always runs
    first, right after another's work), then each probe `(fn, every)` once, timed alone, in rounds where
    `round % every == 0`. A runner that starts background work (skill prefetch) must end its rounds where none
    is pending, so it never overlaps another runner's steps: warm-up and round lengths are chosen for that.

    Returns {"runners": {name: closed_loop's keys, without rss}, "probes": {name: summarize dict}, "rounds"}.
    """
    names, probes = list(runners), probes or {}
    times: dict[str, list[float]] = {n: [] for n in names}
    probe_times: dict[str, list[float]] = {n: [] for n in probes}
    steps, calls = dict.fromkeys(names, 0), {}
    for name in names:
        r = runners[name]
        r["policy"].reset()
        for _ in range(r["warmup_steps"]):
            control_step(r["policy"], r["pre"], r["post"], observations[steps[name] % len(observations)], r["dtype"])
            steps[name] += 1
        calls[name] = r["counter"]() if r.get("counter") else 0
    for rnd in range(n_rounds):
        for name in names[rnd % len(names):] + names[: rnd % len(names)]:
            r = runners[name]
            for _ in range(r["steps_per_round"]):
                obs = observations[steps[name] % len(observations)]
                times[name] += time_calls(lambda _: control_step(r["policy"], r["pre"], r["post"], obs, r["dtype"]),
                                          1, n_warmup=0)
                steps[name] += 1
        for name, (fn, every) in probes.items():
            if rnd % every == 0:
                probe_times[name] += time_calls(lambda _: fn(), 1, n_warmup=0)
    out = {"runners": {}, "probes": {n: summarize(xs).to_dict() for n, xs in probe_times.items() if xs},
           "rounds": n_rounds}
    for name in names:
        r = runners[name]
        end = r["counter"]() if r.get("counter") else 0
        out["runners"][name] = {
            **_loop_stats(times[name], r["warmup_steps"], r["period"], end - calls[name], episode_len),
            "timing": f"interleaved with {len(names) - 1} other loops, {r['steps_per_round']} steps per round"}
    return out


def train_loop(policy, pre: Callable | None, batches: list[dict], n_iters: int, n_warmup: int = 1,
               dtype: str = "fp32", params=None, optimizer=None, grad_clip_norm: float | None = None) -> dict:
    """Training throughput: per batch `pre -> forward -> backward -> clip -> optimizer.step -> zero_grad`.

    The optimizer defaults to the policy config's preset over `policy.get_optim_params()` (what
    lerobot-train builds). `batches[i % len]` is used on step i; data is in memory.

    Returns: {"samples_per_s" (batch/mean step), "step_median_s", "step_p90_s", "step_mean_s",
              "batch_size", "n_iters", rss fields, param counts}.
    """
    policy.train()
    if optimizer is None:
        preset = policy.config.get_optimizer_preset()
        params = [p for p in (params if params is not None else policy.get_optim_params()) if p.requires_grad]
        optimizer = preset.build(params)
        grad_clip_norm = preset.grad_clip_norm if grad_clip_norm is None else grad_clip_norm
    trainable = [p for g in optimizer.param_groups for p in g["params"]]
    bsz = len(batches[0]["task"]) if "task" in batches[0] else next(iter(batches[0].values())).shape[0]

    def step(i: int):
        raw = batches[i % len(batches)]
        batch = pre(dict(raw)) if pre is not None else dict(raw)
        with autocast_ctx(dtype):
            loss, _ = policy.forward(batch)
        loss.backward()
        if grad_clip_norm:
            torch.nn.utils.clip_grad_norm_(trainable, grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if not torch.isfinite(loss.detach()):
            raise FloatingPointError(f"non-finite training loss {loss.item()}")

    with PeakRSS() as mem:
        times = time_calls(step, n_iters, n_warmup=n_warmup)
    s = summarize(times)
    policy.eval()
    out = {"samples_per_s": bsz / s.mean, "step_median_s": s.median, "step_p90_s": s.p90, "step_mean_s": s.mean,
           "batch_size": bsz, "n_iters": n_iters, "n_warmup": n_warmup,
           "trainable_params_m": round(sum(p.numel() for p in trainable) / 1e6, 2)}
    out.update(mem.to_dict())
    return out


# -------------------------------------------------------------------------------------------- benchmarks
def bench_smolvla(vlm_folder, features, plan: dict, dtype: str = "fp32", tiny: bool = False,
                  log: Callable[[str], None] = print) -> dict:
    """SmolVLA: a closed-loop episode per n_action_steps in `plan["chunks"]`, training after the first.

    `plan` keys: chunks ({n_action_steps: timed VLM calls}), warmup_chunks, train_iters, train_warmup,
    train_batch, episode_len. Steps timed per setting = n_action_steps * chunks.
    """
    n_layers = 4 if tiny else 16
    res: dict = {"name": "SmolVLA", "chunk_size": 50, "num_vlm_layers": n_layers, "inference": {}}
    obs = make_observations(4, features[0], batch_size=1, seed=1)
    for j, (n_act, chunks) in enumerate(plan["chunks"].items()):
        t0 = time.perf_counter()
        policy, pre, post = build_smolvla(vlm_folder, features, n_action_steps=n_act, num_vlm_layers=n_layers,
                                          image_size=64 if tiny else 512)
        build_s = time.perf_counter() - t0
        res.setdefault("build", {"build_s": round(build_s, 2), **param_count(policy)})
        counter = CallCounter(policy.model, "sample_actions")
        r = closed_loop(policy, pre, post, obs, n_steps=n_act * chunks, n_warmup=n_act * plan["warmup_chunks"],
                        dtype=dtype, counter=lambda: counter.count, period=n_act, episode_len=plan["episode_len"])
        r["vlm_calls_per_episode"] = r["backbone_calls_per_episode"]
        res["inference"][f"n_action_steps={n_act}"] = r
        log(f"  smolvla n_action_steps={n_act}: median {r['median_s']*1e3:.1f} ms  p90 {r['p90_s']*1e3:.1f}"
            f"  mean {r['mean_s']*1e3:.1f} ms/step  (build {build_s:.1f}s)")
        if j == 0 and plan.get("train_iters", 0) > 0:
            batches = make_train_batches(2, features[0], features[1], plan["train_batch"], n_obs_steps=1,
                                         horizon=policy.config.chunk_size, seed=2)
            t = train_loop(policy, pre, batches, plan["train_iters"], plan["train_warmup"], dtype=dtype)
            res["training"] = t
            log(f"  smolvla training: {t['samples_per_s']:.3f} samples/s (batch {t['batch_size']},"
                f" step median {t['step_median_s']:.2f}s)")
        counter.restore()
        del policy, pre, post, counter
        gc.collect()
    return res


def smolvla_runner(vlm_folder, features, tiny: bool = False, dtype: str = "fp32") -> dict:
    """SmolVLA at n_action_steps=1 (a VLM call every step) as an `interleaved_closed_loops` runner: one warm-up
    step, then one timed step per round."""
    policy, pre, post = build_smolvla(vlm_folder, features, n_action_steps=1, num_vlm_layers=4 if tiny else 16,
                                      image_size=64 if tiny else 512)
    counter = CallCounter(policy.model, "sample_actions")
    return {"name": "smolvla,n_action_steps=1", "policy": policy, "pre": pre, "post": post, "warmup_steps": 1,
            "steps_per_round": 1, "period": 1, "counter": lambda: counter.count, "dtype": dtype}


def bench_diffusion(features, plan: dict, scheduler: str = "DDPM", num_inference_steps: int | None = None,
                    dtype: str = "fp32", tiny: bool = False, log: Callable[[str], None] = print) -> dict:
    """Diffusion Policy with one scheduler (DDPM-100 or DDIM-10): closed loop per n_action_steps in
    `plan["chunks"]` (timed UNet rollouts), training after the first when `plan["train_iters"]` > 0
    (training does not depend on the inference scheduler, so one of the two runs it)."""
    steps = num_inference_steps or 100
    res: dict = {"name": f"Diffusion Policy ({scheduler}, {steps} steps)", "inference": {}}
    obs = make_observations(4, features[0], batch_size=1, seed=1)
    for j, (n_act, chunks) in enumerate(plan["chunks"].items()):
        t0 = time.perf_counter()
        policy, pre, post = build_diffusion(features, n_action_steps=n_act, scheduler=scheduler,
                                            num_inference_steps=num_inference_steps, tiny=tiny)
        build_s = time.perf_counter() - t0
        res.setdefault("build", {"build_s": round(build_s, 2), **param_count(policy)})
        counter = CallCounter(policy.diffusion, "generate_actions")
        r = closed_loop(policy, pre, post, obs, n_steps=n_act * chunks, n_warmup=n_act * plan["warmup_chunks"],
                        dtype=dtype, counter=lambda: counter.count, period=n_act, episode_len=plan["episode_len"])
        res["inference"][f"n_action_steps={n_act}"] = r
        log(f"  diffusion {scheduler}-{steps} n_action_steps={n_act}: median {r['median_s']*1e3:.1f} ms"
            f"  p90 {r['p90_s']*1e3:.1f}  mean {r['mean_s']*1e3:.1f} ms/step")
        if j == 0 and plan.get("train_iters", 0) > 0:
            cfg = policy.config
            batches = make_train_batches(2, features[0], features[1], plan["train_batch"],
                                         n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon, seed=2)
            t = train_loop(policy, pre, batches, plan["train_iters"], plan["train_warmup"], dtype=dtype)
            res["training"] = t
            log(f"  diffusion training: {t['samples_per_s']:.3f} samples/s (batch {t['batch_size']})")
        counter.restore()
        del policy, pre, post, counter
        gc.collect()
    return res


PI05_SKIP_REASON = (
    "not run: pi0.5 (PaliGemma-3B + 300M expert) peaks near 18 GiB in fp32 on this 24 GiB machine shared with "
    "other jobs, and its tokenizer (google/paligemma-3b-pt-224) is a gated hub model that cannot be loaded "
    "offline; a config-only offline build is not possible without it.")
