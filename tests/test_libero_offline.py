"""LIBERO made non-interactive: the config is written when missing, refreshed when stale, never clobbered."""

import subprocess
import sys

import yaml

from lerobot_hiervla.libero import offline


def test_config_written_checked_and_libero_imports_without_prompt(tmp_path, monkeypatch):
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path))
    path = offline.ensure_libero_config()
    cfg = yaml.safe_load(path.read_text())
    assert set(offline.CONFIG_KEYS) <= set(cfg) and cfg[offline.MANAGED_KEY] is True
    offline.check_libero_config(path)
    # `import libero` in a fresh interpreter with no stdin: it would block on input() without the config.
    code = "from libero.libero import benchmark; print(len(benchmark.get_benchmark_dict()['libero_spatial']().tasks))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         stdin=subprocess.DEVNULL, env={**__import__("os").environ, "LIBERO_CONFIG_PATH": str(tmp_path)})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "10"


def test_user_config_is_kept_and_stale_managed_config_refreshed(tmp_path, monkeypatch):
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path))
    user = {k: f"/somewhere/{k}" for k in offline.CONFIG_KEYS}
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(user))
    offline.ensure_libero_config()
    assert yaml.safe_load((tmp_path / "config.yaml").read_text()) == user  # the user's file, untouched
    try:
        offline.check_libero_config(tmp_path / "config.yaml")
        raise AssertionError("a config pointing at missing folders must be reported")
    except RuntimeError as err:
        assert "bddl_files" in str(err) and "make setup" in str(err)
    (tmp_path / "config.yaml").write_text(yaml.safe_dump({**user, offline.MANAGED_KEY: True}))
    offline.ensure_libero_config()
    fresh = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert {k: fresh[k] for k in offline.CONFIG_KEYS} == offline.expected_config()
