"""The LIBERO config the simulator writes for itself: each LIBERO install gets its own, so two
checkouts on one machine (an experiment beside a clean clone's test suite) never read the other's
data paths, which vanish when that clone and its venv are deleted."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from libero_sim import simulator


def _config_for(install: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Write the config as a process whose LIBERO lives under `install` would; return its file."""
    origin = install / "site-packages/libero/libero/__init__.py"
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: SimpleNamespace(origin=str(origin)))
    simulator._write_libero_config()
    return Path(os.environ["LIBERO_CONFIG_PATH"]) / "config.yaml"


def test_two_installs_on_one_machine_keep_their_own_libero_paths(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("LIBERO_CONFIG_PATH", raising=False)
    mine = _config_for(tmp_path / "main/.venv", monkeypatch)
    theirs = _config_for(tmp_path / "fresh-check/.venv", monkeypatch)  # written after mine, as a clone's tests would
    root = tmp_path / "main/.venv/site-packages/libero/libero"
    assert mine != theirs and mine.is_relative_to(tmp_path / "cache")
    assert yaml.safe_load(mine.read_text()) == {
        "benchmark_root": str(root),
        "bddl_files": str(root / "bddl_files"),
        "init_states": str(root / "init_files"),
        "datasets": str(root.parent / "datasets"),
    }
    assert yaml.safe_load(theirs.read_text())["init_states"] == str(tmp_path / "fresh-check/.venv/site-packages/libero/libero/init_files")
    assert _config_for(tmp_path / "main/.venv", monkeypatch) == mine  # the same install, the same file
