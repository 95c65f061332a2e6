"""Shared test settings: small thread counts (2-core machines), deterministic seeds."""

import importlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import pytest
import torch

torch.set_num_threads(1)

ASSETS = os.path.join(os.path.dirname(__file__), "assets")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


PLUGIN = Path(__file__).resolve().parents[1] / "examples" / "reward_plugin"


@pytest.fixture(scope="session")
def _plugin_site(tmp_path_factory):
    """examples/reward_plugin pip-installed (once per session) into a directory of its own."""
    root = tmp_path_factory.mktemp("reward_plugin")
    src = root / "src_copy"
    shutil.copytree(PLUGIN, src)  # builds write into the source tree: build from a copy
    target = root / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--no-index", "--target", str(target), str(src)], check=True, capture_output=True)
    return target


@pytest.fixture
def installed_plugin(_plugin_site, monkeypatch):
    """The reward plug-in of examples/reward_plugin (entry point ``lane_centering``) on sys.path."""
    monkeypatch.syspath_prepend(str(_plugin_site))
    importlib.invalidate_caches()
    yield _plugin_site
    sys.modules.pop("lane_centering_reward", None)


@pytest.fixture
def small_tmpfs(tmp_path):
    """A 2 MiB tmpfs (root only; skipped elsewhere): a disk that fills up."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mount = tmp_path / "fs"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=False)
