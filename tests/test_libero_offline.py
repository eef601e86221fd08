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


def test_importing_the_plugin_writes_nothing_and_names_the_setup_command(tmp_path):
    import os

    config_dir, cwd = tmp_path / "libero_cfg", tmp_path / "cwd"
    config_dir.mkdir()
    cwd.mkdir()
    code = "from lerobot.utils.import_utils import register_third_party_plugins; register_third_party_plugins()"
    for value in (str(config_dir), ""):  # a folder without a config; set but empty (LIBERO: the cwd)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=cwd,
                             stdin=subprocess.DEVNULL, env={**os.environ, "LIBERO_CONFIG_PATH": value})
        assert out.returncode == 0, out.stderr[-2000:]
        assert list(config_dir.iterdir()) == [] and list(cwd.iterdir()) == []
        assert "hiervla-libero-setup" in out.stderr or "LIBERO_CONFIG_PATH is set but empty" in out.stderr


def test_require_libero_config_names_the_command(tmp_path, monkeypatch):
    import pytest

    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path))
    with pytest.raises(RuntimeError, match="hiervla-libero-setup"):
        offline.require_libero_config()
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setenv("LIBERO_CONFIG_PATH", "")
    with pytest.raises(RuntimeError, match="set but empty"):
        offline.require_libero_config()
