"""Two training processes (gloo, CPU) under torchrun, as `lerobot-train` runs with accelerate: both stages,
the skill cache built once by the two processes together, and the same objective as one process with the
same global batch."""

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
sys.path.insert(0, str(Path(__file__).parent))
from test_cli import TINY_FLAGS  # noqa: E402


def _run_group(cmd, env, timeout: int) -> subprocess.CompletedProcess:
    """Run a launcher; on a timeout kill it and every process below it, then fail. torchrun starts each
    worker in a session of its own, so killing the launcher's process group alone would leave hung workers
    holding our pipes, and reading the output would then block forever instead of failing the test."""
    import psutil

    proc = subprocess.Popen([str(c) for c in cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL, env=env, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        tree = [proc.pid, *(c.pid for c in psutil.Process(proc.pid).children(recursive=True))]
        for pid in tree:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=60)
        pytest.fail(f"{cmd[0]} ran past {timeout} s and was killed with its {len(tree) - 1} child process(es); "
                    f"its output:\n{(out + err)[-4000:]}")
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _launch_env(**extra: str) -> dict[str, str]:
    """The environment of a launched run: offline, one thread per process, and the processes' gloo group
    on the loopback device (torchrun's rendezvous is on 127.0.0.1 too, `--master_addr`), so the test never
    depends on how the machine's host name resolves."""
    return {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "GLOO_SOCKET_IFNAME": "lo", **extra}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train(stage, nproc, batch, tiny_vlm, tiny_dataset, out, extra=()):
    launcher = [BIN / "torchrun", f"--nproc_per_node={nproc}", "--master_addr=127.0.0.1",
                f"--master_port={_free_port()}",
                BIN / "lerobot-train"] if nproc > 1 else [BIN / "lerobot-train"]
    cmd = [*launcher, "--policy.type=hiervla", f"--policy.stage={stage}", f"--policy.vlm_model_name={tiny_vlm}",
           *TINY_FLAGS, *extra, f"--dataset.repo_id={tiny_dataset.repo_id}", f"--dataset.root={tiny_dataset.root}",
           "--steps=12", f"--batch_size={batch}", "--log_freq=1", "--save_freq=12", "--num_workers=0",
           "--wandb.enable=false", f"--output_dir={out}", "--seed=3"]
    env = _launch_env(ACCELERATE_USE_CPU="1")
    res = _run_group(cmd, env, timeout=600)
    log = res.stdout + res.stderr
    assert res.returncode == 0, log[-4000:]
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file()
    return ckpt, log


def _losses(log: str, key: str) -> list[float]:
    return [float(m) for m in re.findall(rf"{key}:([0-9.]+)", log)]


@pytest.mark.slow
def test_two_processes_train_both_stages_like_one(tiny_vlm, tiny_dataset, tmp_path):
    s1, log = _train("skill", 2, 4, tiny_vlm, tiny_dataset, tmp_path / "s1_two")
    assert "4 x 2 = 8" in log.replace(" ", " "), log[-3000:]  # LeRobot's "Effective batch size" line
    _, log_one = _train("skill", 1, 8, tiny_vlm, tiny_dataset, tmp_path / "s1_one")
    two, one = _losses(log, "snn_loss"), _losses(log_one, "snn_loss")
    assert len(two) >= 10 and len(one) >= 10
    # The SNN of each process sees the global batch: the same objective as one process at batch 8 (a
    # per-process SNN over 4 samples would sit far lower: fewer, closer neighbours).
    assert abs(sum(two) / len(two) - sum(one) / len(one)) < 0.25 * sum(one) / len(one), (two, one)

    cache = tmp_path / "cache"
    _, log2 = _train("control", 2, 4, tiny_vlm, tiny_dataset, tmp_path / "s2_two",
                     [f"--policy.skill_checkpoint={s1}", f"--policy.skill_cache_dir={cache}"])
    files = sorted(p.name for p in cache.iterdir())
    assert len(files) == 2 and files[1].endswith(".safetensors") and "shard" not in files[1], files
    assert files[0] == files[1].replace(".safetensors", ".build.json"), files  # the cache and its build record
    assert "2 process(es)" in log2 and "flow_loss:" in log2
    _, log3 = _train("control", 1, 8, tiny_vlm, tiny_dataset, tmp_path / "s2_one",
                     [f"--policy.skill_checkpoint={s1}", f"--policy.skill_cache_dir={cache}"])
    assert "skill cache: reusing" in log3  # the cache the two processes wrote, read by a later run
    flow_two, flow_one = _losses(log2, "flow_loss"), _losses(log3, "flow_loss")
    assert abs(sum(flow_two) / len(flow_two) - sum(flow_one) / len(flow_one)) < 0.25 * sum(flow_one) / len(flow_one)
    assert json.loads((s1 / "config.json").read_text())["stage"] == "skill"
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    print(f"mean logged losses, 2 processes x batch 4 vs 1 process x batch 8: snn {mean(two):.3f} vs {mean(one):.3f}, "
          f"flow {mean(flow_two):.3f} vs {mean(flow_one):.3f}")  # shown with pytest -s


@pytest.mark.slow
def test_skill_cache_command_builds_in_two_processes_and_training_reuses_it(tiny_vlm, tiny_dataset,
                                                                            stage1_checkpoint, tmp_path):
    from lerobot_hiervla.skill_cache import build_record_path

    cache = tmp_path / "cache"
    cmd = [BIN / "torchrun", "--nproc_per_node=2", "--master_addr=127.0.0.1", f"--master_port={_free_port()}",
           BIN / "hiervla-skill-cache",
           f"--policy.skill_checkpoint={stage1_checkpoint}", f"--dataset.repo_id={tiny_dataset.repo_id}",
           f"--dataset.root={tiny_dataset.root}", f"--policy.skill_cache_dir={cache}", "--num_workers=0"]
    env = _launch_env()
    res = _run_group(cmd, env, timeout=600)
    assert res.returncode == 0, (res.stdout + res.stderr)[-4000:]
    info = json.loads(res.stdout.strip().splitlines()[-1])
    assert info["frames"] == tiny_dataset.num_frames and not info["reused"] and info["frames_per_s"] > 0
    built = Path(info["path"])
    assert sorted(p.name for p in cache.iterdir()) == sorted([built.name, build_record_path(built).name])  # no shard
    record = json.loads(build_record_path(built).read_text())
    assert record["frames"] == tiny_dataset.num_frames and record["processes"] == 2 and record["build_s"] > 0
    assert (info["build_s"], info["processes"]) == (record["build_s"], 2)  # the command reports the cache's record
    assert "frames/s" in res.stderr and "2 process(es)" in res.stderr
    same_as_fixture = ["--policy.eef_history_length=3", "--policy.waypoint_hidden_dim=32", "--policy.waypoint_layers=2"]
    _, log = _train("control", 1, 8, tiny_vlm, tiny_dataset, tmp_path / "s2",
                    [f"--policy.skill_checkpoint={stage1_checkpoint}", f"--policy.skill_cache_dir={cache}",
                     *same_as_fixture])
    assert f"skill cache: reusing {info['path']}" in log
    bad = subprocess.run([str(BIN / "hiervla-skill-cache"), "--policy.skill_checkpoint=/nonexistent/ckpt",
                          f"--dataset.repo_id={tiny_dataset.repo_id}", f"--dataset.root={tiny_dataset.root}"],
                         capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL, env=env)
    assert bad.returncode == 2 and "no such file" in bad.stderr
