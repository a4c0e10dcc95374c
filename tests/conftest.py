"""Shared fixtures: tiny real LeRobot datasets (written with lerobot's own writer) and CLI runners."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # tests never reach a hub
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """``CACHEKIT_SKIP_TIMING=1`` skips the ``timing`` tests (wall-clock and RSS limits), which a
    loaded machine can fail without anything being wrong; they run by default."""
    if os.environ.get("CACHEKIT_SKIP_TIMING") == "1":
        skip = pytest.mark.skip(reason="CACHEKIT_SKIP_TIMING=1: wall-clock and memory limits not checked")
        for item in items:
            if "timing" in item.keywords:
                item.add_marker(skip)


def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago (for torchrun's rendezvous and test servers)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_cli(*args: str, check: int | None = 0, timeout: float = 300, env: dict[str, str] | None = None,
            subprocess_: bool = False) -> subprocess.CompletedProcess[str]:
    """Run ``cachekit ARGS`` and assert the exit code when ``check`` is not None.

    In-process through ``cachekit.cli.main`` by default (the same code path as the console script,
    without paying torch's and lerobot's ~10 s import per call); ``subprocess_=True`` runs
    ``python -m cachekit`` in a fresh interpreter, as a user does.
    """
    if subprocess_ or env:
        full_env = {**os.environ, "HF_HUB_OFFLINE": "1", **(env or {})}
        proc = subprocess.run(
            [sys.executable, "-m", "cachekit", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            env=full_env,
            cwd=REPO,
        )
    else:
        import contextlib
        import io

        from cachekit.cli import main

        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as e:  # argparse usage errors
                code = int(e.code or 0)
        proc = subprocess.CompletedProcess(["cachekit", *args], code, out.getvalue(), err.getvalue())
    if check is not None and proc.returncode != check:
        raise AssertionError(
            f"cachekit {' '.join(args)} exited {proc.returncode}, expected "
            f"{check}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
        )
    return proc


@pytest.fixture(scope="session")
def toy_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The embedded toy dataset, 4 episodes (built once per session)."""
    from cachekit.toy import make_toy_dataset

    return make_toy_dataset(tmp_path_factory.mktemp("toy") / "toy", episodes=4, seed=0)


def write_lerobot_dataset(
    root: Path,
    *,
    image_keys: tuple[str, str] = ("observation.images.image", "observation.images.wrist_image"),
    state_key: str = "observation.state",
    action_key: str = "action",
    action_dim: int = 7,
    episodes: int = 2,
    seed: int = 3,
    task: str | None = None,
) -> Path:
    """A LeRobot v3 dataset from toy rollouts with chosen key names, written by lerobot's writer (images as PNG
    frames)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from cachekit.toy import TASKS, episode_seed, rollout_episode

    img = {"dtype": "image", "shape": (64, 64, 3), "names": ["height", "width", "channels"]}
    features = {image_keys[0]: img, image_keys[1]: dict(img),
                state_key: {"dtype": "float32", "shape": (8,), "names": None},
                action_key: {"dtype": "float32", "shape": (action_dim,), "names": None}}
    ds = LeRobotDataset.create("test/custom", fps=10, features=features, root=root, use_videos=False)
    for k in range(episodes):
        ep = rollout_episode(episode_seed(seed, k), k % len(TASKS), max_steps=12)
        for t in range(len(ep["action"])):
            ds.add_frame(
                {
                    image_keys[0]: ep["image"][t],
                    image_keys[1]: ep["wrist_image"][t],
                    state_key: ep["state"][t],
                    action_key: ep["action"][t][:action_dim].copy()
                    if action_dim <= 7
                    else np.resize(ep["action"][t], action_dim),
                    "task": task or ep["task"],
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


def copy_dataset(src: Path, dst: Path) -> Path:
    """A private copy of a dataset to damage."""
    shutil.copytree(src, dst)
    return dst


def set_info(root: Path, **changes: object) -> None:
    """Edit meta/info.json of a dataset copy."""
    p = root / "meta" / "info.json"
    info = json.loads(p.read_text())
    info.update(changes)
    p.write_text(json.dumps(info, indent=2))
