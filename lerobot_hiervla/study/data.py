"""The `demos` step (scripted-expert demonstrations through `hiervla-demos`) and the study's VLM folder."""

from __future__ import annotations

import json
import signal

from lerobot_hiervla.study.ledger import Ledger, run_logged, tail
from lerobot_hiervla.study.protocol import (
    REPO_ID, SMALL_VLM, Layout, Settings, bin_path, subprocess_env, training_episodes,
)


def demos_command(s: Settings, layout: Layout) -> list[str]:
    return [bin_path("hiervla-demos"), "--suite", s.suite, "--task-ids", *map(str, s.task_ids),
            "--episodes-per-task", str(s.demos_per_task), "--init-state-offset", str(s.init_state_offset),
            "--image-size", str(s.image_size), "--repo-id", REPO_ID, "--out", str(layout.data),
            "--seed", str(s.seed), "--workers", str(s.demo_workers), "--no-progress"]


def recorded_episodes(layout: Layout) -> list[dict]:
    meta = layout.data / "meta" / "hiervla_demos.json"
    return json.loads(meta.read_text())["episodes"] if meta.is_file() else []


def training_records(layout: Layout, settings: Settings) -> list[dict]:
    """The recorded episodes (`hiervla_demos.json` entries) that `lerobot-train` sees: the validation split held out."""
    eps = recorded_episodes(layout)
    keep = training_episodes(layout, settings) if eps else None  # None: every episode trains
    return [e for e in eps if keep is None or e["episode_index"] in keep]


def make_demos(s: Settings, layout: Layout, ledger: Ledger, say=print) -> dict:
    """Record what is missing (hiervla-demos resumes); skipped when every task has its episodes."""
    counts = {t: 0 for t in s.task_ids}
    for e in recorded_episodes(layout):
        if e["task_id"] in counts:
            counts[e["task_id"]] += 1
    marker = layout.root / "demos_done.json"
    if all(c >= s.demos_per_task for c in counts.values()) or marker.exists():
        say(f"[demos] {layout.data}: {sum(counts.values())} episodes recorded earlier, skipped")
        return counts
    ledger.close_open_segment(layout.root / ".demos.segment.json")
    log = layout.logs / "demos.log"
    say(f"[demos] recording {s.demos_per_task} episodes x tasks {s.task_ids} of {s.suite} at {s.image_size} px")
    rec = run_logged(demos_command(s, layout), log, subprocess_env(), ledger, {"run": "demos", "kind": "demos"},
                     layout.root / ".demos.segment.json", death_signal=signal.SIGINT)
    if rec["returncode"] != 0:
        raise RuntimeError(f"hiervla-demos failed (exit {rec['returncode']}); log {log}:\n{tail(log)}")
    counts = {t: sum(1 for e in recorded_episodes(layout) if e["task_id"] == t) for t in s.task_ids}
    # hiervla-demos finished: tasks short of episodes ran out of init states the expert could solve.
    marker.write_text(json.dumps({"episodes_per_task": counts, "wall_s": rec["wall_s"]}, indent=1))
    say(f"[demos] episodes per task: {counts} ({rec['wall_s']:.0f}s)")
    return counts


def small_smolvlm_config(vocab_size: int, image_token_id: int):
    from transformers import SmolVLMConfig

    v, t = SMALL_VLM["vision"], SMALL_VLM["text"]
    return SmolVLMConfig(
        image_token_id=image_token_id, scale_factor=SMALL_VLM["scale_factor"], pad_token_id=0,
        vision_config=dict(v),
        text_config=dict(model_type="llama", vocab_size=vocab_size, max_position_embeddings=1024,
                         rms_norm_eps=1e-5, pad_token_id=0, tie_word_embeddings=False, **t),
    )


def make_vlm(s: Settings, layout: Layout, say=print) -> None:
    """The random-init VLM folder (weights, tokenizer, image processor): HierVLA loads its weights, SmolVLA
    builds the same architecture from its config (LeRobot would load the weights in bf16 only)."""
    from lerobot_hiervla import vlm_factory
    from lerobot_hiervla.bench.baselines import ensure_vlm_folder

    if not (layout.vlm / "model.safetensors").is_file():
        if s.vlm_size == "tiny":
            vlm_factory.build_tiny_vlm(layout.vlm, seed=s.seed)
        else:
            tok = vlm_factory.byte_level_tokenizer()
            cfg = small_smolvlm_config(len(tok), tok.convert_tokens_to_ids("<image>"))
            vlm_factory.write_vlm_folder(layout.vlm, cfg, tok, with_weights=True, seed=s.seed)
        say(f"[train] VLM ({s.vlm_size}) written to {layout.vlm}")
    ensure_vlm_folder(layout.vlm)  # adds the image processor SmolVLA's AutoProcessor needs
