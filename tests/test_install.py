"""Installing like a LeRobot user: a fresh virtual environment with only LeRobot, then `pip install` of this
package (a regular, non-editable install), then `lerobot-train --policy.type=hiervla` from that environment.

pip resolves from the package index (its cache makes a rerun fast); nothing here reaches a model hub.
"""

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# What a source distribution of the project holds; the rest of the checkout (.venv, outputs) stays out.
SOURCE = ("pyproject.toml", "README.md", "LICENSE", "lerobot_hiervla", "lerobot_policy_hiervla", "configs")


def run(cmd, timeout, cwd=None, env=None):
    out = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env,
                         stdin=subprocess.DEVNULL)
    assert out.returncode == 0, f"{' '.join(map(str, cmd))} failed ({out.returncode}):\n{out.stdout[-3000:]}\n{out.stderr[-5000:]}"
    return out.stdout + out.stderr


@pytest.mark.slow
def test_pip_install_next_to_lerobot_then_lerobot_train(tiny_vlm, tiny_dataset, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name in SOURCE:
        p = REPO / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(p, src / name)
    venv = tmp_path / "fresh"
    run([sys._base_executable, "-m", "venv", venv], 120)
    py, bin_dir = venv / "bin" / "python", venv / "bin"
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    env.update(PATH=f"{bin_dir}:{env.get('PATH', '')}", HF_HUB_OFFLINE="1", PIP_DISABLE_PIP_VERSION_CHECK="1")

    lerobot = importlib.metadata.version("lerobot")
    run([py, "-m", "pip", "install", "-q", f"lerobot=={lerobot}"], 900, env=env)
    missing = subprocess.run([py, "-c", "import lerobot_hiervla"], capture_output=True, env=env, cwd=tmp_path)
    assert missing.returncode != 0  # the new environment really starts without the plugin

    run([py, "-m", "pip", "install", "-q", str(src)], 900, env=env)
    run([py, "-m", "pip", "check"], 120, env=env)  # nobody's pins fight
    where = run([py, "-c", "import lerobot_hiervla, json; print(json.dumps([lerobot_hiervla.__file__, "
                 "sorted(p.name for p in lerobot_hiervla.CONFIGS_DIR.glob('*.json'))]))"], 120, cwd=tmp_path, env=env)
    module_file, configs = json.loads(where.strip().splitlines()[-1])
    assert module_file.startswith(str(venv))  # imported from the installed copy, not this checkout
    assert configs == sorted(p.name for p in (REPO / "configs").glob("*.json"))

    out = tmp_path / "train"
    run([bin_dir / "lerobot-train", "--policy.type=hiervla", "--policy.stage=skill",
               f"--policy.vlm_model_name={tiny_vlm}", "--policy.load_vlm_weights=true", "--policy.num_vlm_layers=2",
               "--policy.skill_dim=16", "--policy.skill_encoder_dim=32", "--policy.skill_encoder_heads=4",
               "--policy.waypoint_hidden_dim=32", "--policy.low_level_dim=32", "--policy.low_level_layers=1",
               "--policy.low_level_heads=2", "--policy.wrist_image_size=32", "--policy.tokenizer_max_length=16",
               "--policy.skill_horizon=4", "--policy.chunk_size=4", "--policy.eef_history_length=3",
               "--policy.device=cpu", "--policy.push_to_hub=false", f"--dataset.repo_id={tiny_dataset.repo_id}",
               f"--dataset.root={tiny_dataset.root}", "--batch_size=4", "--steps=2", "--save_freq=2",
               "--num_workers=0", "--wandb.enable=false", f"--output_dir={out}"], 600, cwd=tmp_path, env=env)
    model = out / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((model / "config.json").read_text())["type"] == "hiervla"
    assert (model / "model.safetensors").stat().st_size > 0
