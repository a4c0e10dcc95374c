"""SIGKILLed parents leave no worker processes behind: build, CacheLoader and the server's workers.

Each test starts the real thing in a subprocess, waits until its worker processes exist, kills the
parent with SIGKILL (nothing runs in it afterwards) and checks that every child it had is gone
within a few seconds. Before cachekit.workers, DataLoader workers and the resource tracker were seen
alive 90 s later.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np

from ._factories import random_arrays, write_cache
from .conftest import REPO

GONE_WITHIN_S = 5.0


def children(pid: int) -> dict[int, str]:
    """Live (non-zombie) descendants of ``pid`` (children, and theirs: a build's decode workers are
    forked by multiprocessing's fork server, its child): pid -> command line."""
    procs: dict[int, tuple[int, str]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        state, ppid = stat.rsplit(")", 1)[1].split()[:2]
        if state != "Z":
            procs[int(entry)] = (int(ppid), cmd)
    out: dict[int, str] = {}
    parents = {pid}
    while True:
        new = {p: c for p, (pp, c) in procs.items() if pp in parents and p not in out}
        if not new:
            return out
        out.update(new)
        parents |= set(new)


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited; only its parent (now init) has not reaped it yet


def kill_and_check(proc: subprocess.Popen[bytes], ready: Callable[[], bool], want: int, timeout: float = 240) -> None:
    """Wait until ``ready()`` says the workers are at work and ``proc`` has ``want`` children,
    SIGKILL ``proc``, assert every child it had exits within GONE_WITHIN_S."""
    deadline = time.monotonic() + timeout
    kids: dict[int, str] = {}
    while time.monotonic() < deadline and proc.poll() is None:
        kids = children(proc.pid)
        if len(kids) >= want and ready():
            break
        time.sleep(0.1)
    assert proc.poll() is None, "the parent finished before its workers were seen at work"
    assert len(kids) >= want, kids
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    end = time.monotonic() + GONE_WITHIN_S
    while time.monotonic() < end and any(alive(p) for p in kids):
        time.sleep(0.1)
    left = {p: c for p, c in kids.items() if alive(p)}
    for p in left:  # do not leak them into the rest of the run
        os.kill(p, signal.SIGKILL)
    assert not left, f"still alive {GONE_WITHIN_S} s after the parent was killed: {left}"


def test_sigkilled_build_leaves_no_workers(toy_root: Path, tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "cachekit", "build", "--dataset", str(toy_root), "--teacher", "synthetic-oft",
           "--out", str(tmp_path / "c.zarr"), "--num-workers", "2", "--quiet", "--shard-rows", "8", "--chunk-rows", "8",
           "--batch-size", "1"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "HF_HUB_OFFLINE": "1"})
    journal = tmp_path / "c.zarr" / "_journal"
    # a committed shard of 8 one-row batches: both workers have delivered rows (round robin)
    # 2 workers + the fork server that forked them + resource tracker
    kill_and_check(proc, lambda: journal.is_dir() and any(journal.glob("*.json")), want=4)


LOADER = """
import sys, time
from cachekit.dataset import CacheDataset
from cachekit.loader import CacheLoader
loader = CacheLoader(CacheDataset(sys.argv[1]), 4, num_workers=2, multiprocessing_context=sys.argv[2])
for i, batch in enumerate(loader):
    if i == 1:  # batches alternate between the workers: both are at work
        open(sys.argv[3], "w").close()
    time.sleep(0.5)  # a slow training step: workers wait with full queues
"""


def test_sigkilled_loader_leaves_no_workers(tmp_path: Path) -> None:
    path = tmp_path / "c.zarr"
    write_cache(path, random_arrays(np.random.default_rng(7), 400), shard_rows=32, chunk_rows=8)
    flag = tmp_path / "ready"
    proc = subprocess.Popen(
        [sys.executable, "-c", LOADER, str(path), "spawn", str(flag)],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    kill_and_check(proc, flag.exists, want=2)


def test_sigkilled_server_supervisor_leaves_no_workers(tmp_path: Path) -> None:
    root = tmp_path / "root"
    write_cache(root / "c.zarr", random_arrays(np.random.default_rng(7), 40), shard_rows=16, chunk_rows=8)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "cachekit", "serve", str(root), "--port", str(port), "--workers", "2"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    served_at: list[float] = []

    def both_serving() -> bool:  # one worker answers; the other starts alongside: give it 3 s more
        if not served_at:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200:
                    served_at.append(time.monotonic())
            except httpx.HTTPError:
                pass
        return bool(served_at) and time.monotonic() - served_at[0] > 3.0

    kill_and_check(proc, both_serving, want=2)
