"""Faults and bad input (issue 14): leftovers of crashed builds, disk full, index validation, exit codes.

Caches here are written with the real writer (tests/_factories.py); builds and disk-full cases go
through the CLI as a user runs it, on real file systems (a loop-free tmpfs mounted for the test).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch

from cachekit.dataset import CacheDataset
from cachekit.errors import EXIT_INTERNAL, EXIT_IO, EXIT_PIPE, ConfigError, StorageError
from cachekit.reader import CacheReader
from cachekit.sampler import CacheSampler
from cachekit.server import ServerConfig
from cachekit.verify import verify
from cachekit.writer import CacheWriter

from ._factories import create_writer, live_server, random_arrays, shard_data, source_digest, write_cache
from .conftest import REPO, run_cli

ROWS, SHARD = 40, 16


@pytest.fixture(scope="module")
def data() -> dict[str, np.ndarray]:
    return random_arrays(np.random.default_rng(14), ROWS)


@pytest.fixture(scope="module")
def cache(data: dict[str, np.ndarray], tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("faults") / "c.zarr"
    write_cache(path, data, shard_rows=SHARD, chunk_rows=8)
    return path


def torn_copy(obj: Path) -> Path:
    """What zarr's LocalStore leaves when killed mid-write: ``path.with_suffix('.<hex>.partial')``,
    holding the first half of the bytes."""
    tmp = obj.with_suffix(f".{uuid.uuid4().hex}.partial")
    raw = obj.read_bytes()
    tmp.write_bytes(raw[: len(raw) // 2])
    return tmp


# -- 6. leftovers of crashed builds -------------------------------------------------------------------


def test_resume_removes_torn_writes_and_stale_shards(data: dict[str, np.ndarray], tmp_path: Path) -> None:
    path = tmp_path / "b.zarr"
    with create_writer(path, data, shard_rows=SHARD, chunk_rows=8) as w:
        a, b = w.shard_range(0)
        w.write_shard(0, shard_data(data, a, b), source_digest=source_digest(0))
        a, b = w.shard_range(1)  # shard 1 was in flight: its objects are stored, its record is not
        w._store_shard(1, w._check(1, shard_data(data, a, b)), source_digest(1))
    (path / "_journal" / "shard-000001.json").unlink()
    hidden = path / "teacher" / "hidden" / "c" / "1" / "0" / "0"
    torn = [torn_copy(hidden), torn_copy(path / "zarr.json")]
    w = CacheWriter.open(str(path), repair=True)
    with w:
        assert not any(t.exists() for t in torn)
        assert not hidden.exists(), "the uncommitted shard's stale object was kept"
        assert w.pending_shards() == [1, 2]
        for s in w.pending_shards():
            a, b = w.shard_range(s)
            w.write_shard(s, shard_data(data, a, b), source_digest=source_digest(s))
        torn.append(torn_copy(hidden))  # a torn write of a shard that was then rewritten: finish removes it
        w.finish()
    assert not any(t.exists() for t in torn)
    assert not (path / "_journal").exists()
    rep = verify(str(path))
    assert rep.ok and rep.strays == []


def test_stray_objects_are_a_warning_in_verify(cache: Path, tmp_path: Path) -> None:
    copy = tmp_path / "c.zarr"
    shutil.copytree(cache, copy)
    torn = torn_copy(copy / "teacher" / "hidden" / "c" / "0" / "0" / "0")
    (copy / "_journal").mkdir()
    (copy / "_journal" / "shard-000000.json").write_text("{}")
    rep = json.loads(run_cli("verify", str(copy), "--json", check=0).stdout)
    assert rep["ok"] is True
    assert sorted(rep["strays"]) == sorted(["_journal/shard-000000.json", str(torn.relative_to(copy))])
    text = run_cli("verify", str(copy), check=0).stdout
    assert "warning: 2 stray object(s)" in text and "verify OK" in text
    assert verify(str(cache)).strays == []


def test_server_never_serves_journal_or_temporary_files(cache: Path, tmp_path: Path) -> None:
    root = tmp_path / "root"
    shutil.copytree(cache, root / "c.zarr")
    c = root / "c.zarr"
    torn = torn_copy(c / "teacher" / "hidden" / "c" / "0" / "0" / "0")
    (c / "_journal").mkdir()
    (c / "_journal" / "shard-000000.json").write_text("{}")
    os.symlink("../_journal/shard-000000.json", c / "teacher" / "journal_link")  # a link inside the cache leading there
    with live_server(ServerConfig(root=root, port=0)) as base, httpx.Client(base_url=base, timeout=30) as client:
        ok = client.get("/v1/caches/c.zarr/objects/teacher/hidden/c/0/0/0")
        assert ok.status_code == 200
        for key in (str(torn.relative_to(c)), "_journal/shard-000000.json", "teacher/journal_link"):
            r = client.get(f"/v1/caches/c.zarr/objects/{key}")
            assert r.status_code == 404, (key, r.status_code)


def _cli_build(toy: Path, out: Path, *extra: str, check: int | None = 0) -> subprocess.CompletedProcess[str]:
    return run_cli(
        "build",
        "--dataset",
        str(toy),
        "--teacher",
        "synthetic-cogact",
        "--out",
        str(out),
        "--num-workers",
        "0",
        "--quiet",
        "--shard-rows",
        "16",
        "--batch-size",
        "4",
        *extra,
        check=check,
    )


def test_resume_of_a_sealed_cache_removes_the_journal(toy_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "sealed.zarr"
    _cli_build(toy_root, out)
    fp = CacheReader(str(out)).fingerprint
    # the state a kill between sealing the manifest and deleting the journal leaves, plus a torn write
    (out / "_journal").mkdir()
    (out / "_journal" / "shard-000000.json").write_text("{}")
    torn = torn_copy(out / "teacher" / "actions" / "c" / "0" / "0" / "0")
    res = _cli_build(toy_root, out, "--resume")
    assert "already complete" in res.stderr and "removed 2 leftover object(s)" in res.stderr, res.stderr
    assert not (out / "_journal").exists() and not torn.exists()
    assert CacheReader(str(out)).fingerprint == fp and verify(str(out)).strays == []


# -- 8. disk full, and other I/O failures ------------------------------------------------------------------


@contextlib.contextmanager
def small_fs(path: Path, size: str) -> Iterator[Path]:
    """A real tmpfs of ``size`` mounted at ``path`` (needs root; the test is skipped otherwise)."""
    path.mkdir(parents=True)
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True
    )
    if res.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_build_checks_free_space_before_starting(toy_root: Path, tmp_path: Path) -> None:
    with small_fs(tmp_path / "small", "1m") as fs:
        out = fs / "c.zarr"
        res = _cli_build(toy_root, out, check=EXIT_IO)
        line = res.stderr.strip()
        from cachekit.build import resolve_arrays
        from cachekit.teachers import load_teacher
        from cachekit.writer import row_bytes

        rows = json.loads((toy_root / "meta" / "info.json").read_text())["total_frames"]
        # logical size, digests included
        need = rows * row_bytes(resolve_arrays(load_teacher("synthetic-cogact"), 16, 16))
        assert need > 1 << 20
        assert "\n" not in line and line.startswith(f"cachekit build: error: not enough space for {out}: "), line
        assert line.endswith(f"free there, the build needs up to {need / 1e6:.2f} MB ({need:,} bytes) "
                             "(its logical size; compression only lowers it)"), line
        assert not out.exists(), "the output was created before the space check"


def test_disk_full_while_writing_names_path_and_sizes(data: dict[str, np.ndarray], tmp_path: Path) -> None:
    with small_fs(tmp_path / "small", "2m") as fs:
        path = fs / "c.zarr"
        w = create_writer(path, data, shard_rows=SHARD, chunk_rows=8)
        filler = fs / "filler"
        with open(filler, "wb") as f:  # fill the disk (as another process would) up to the last bytes
            with contextlib.suppress(OSError):
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
        with w, pytest.raises(StorageError) as info:
            a, b = w.shard_range(0)
            w.write_shard(0, shard_data(data, a, b), source_digest=source_digest(0))
        msg = str(info.value)
        assert info.value.errno == errno.ENOSPC and info.value.exit_code == EXIT_IO
        n = w.pending_bytes()
        assert n == ROWS * (sum(int(np.prod(v.shape[1:])) * v.dtype.itemsize for v in data.values()) + 8 * len(data))
        assert msg == (f"disk full writing {path} (shard 0): up to {n / 1e3:.2f} kB ({n:,} bytes) still to write, "
                       "0 bytes free there (free some, or write elsewhere)"), msg
        assert not [p for p in path.rglob("*.partial")], "a torn temporary file was left"


def test_disk_filled_during_a_build_is_one_line_and_exit_74(toy_root: Path, tmp_path: Path) -> None:
    import threading
    import time

    with small_fs(tmp_path / "small", "64m") as fs:  # room for the build: the space check passes
        out = fs / "c.zarr"
        stop = threading.Event()

        def fill() -> None:  # another process filling the disk once the build has created its output
            while not (out / "zarr.json").exists() and not stop.is_set():
                time.sleep(0.001)
            # a torn temporary file as a zarr write in flight leaves it: the failed build must remove it
            with contextlib.suppress(OSError):
                (out / f"zarr.{uuid.uuid4().hex}.partial").write_bytes(b"{")
            with open(fs / "filler", "wb") as f, contextlib.suppress(OSError):
                while True:
                    f.write(b"\0" * (1 << 20))
                    f.flush()

        t = threading.Thread(target=fill, daemon=True)
        t.start()
        try:
            res = _cli_build(toy_root, out, check=EXIT_IO)
        finally:
            stop.set()
            t.join(10)
        line = res.stderr.strip()
        assert "\n" not in line and line.startswith(f"cachekit build: error: disk full writing {out}"), line
        # full while creating the arrays' metadata or while writing a shard, whichever the filler won
        assert re.search(r" \((creating the cache|shard \d+)\): up to [\d.]+ MB \([\d,]+ bytes\) still to write, "
                         r"([\d.]+ \w*B \()?[\d,]+ bytes\)? free there", line), line
        assert not list(out.rglob("*.partial")), "a torn temporary file was left"


def test_read_only_output_is_an_io_error(toy_root: Path, tmp_path: Path) -> None:
    with small_fs(tmp_path / "ro", "64m") as fs:
        subprocess.run(["mount", "-o", "remount,ro", str(fs)], check=True)
        res = _cli_build(toy_root, fs / "c.zarr", check=EXIT_IO)
        line = res.stderr.strip()
        assert "\n" not in line and line.startswith(f"cachekit build: error: read-only file system: {fs / 'c.zarr'}"), (
            line
        )


# -- smaller ones: indices, states, flags, pipes, internal errors --------------------------------------------


def test_indices_must_be_integers(cache: Path, data: dict[str, np.ndarray]) -> None:
    reader = CacheReader(str(cache))
    for bad in ([1.7], [True], [None], ["1"]):
        with pytest.raises(TypeError, match="indices must be integers"):
            reader.read_indices(bad)
    ds = CacheDataset(cache)
    for bad in (True, np.bool_(True), 1.0, None):
        with pytest.raises(TypeError):
            ds[bad]  # type: ignore[index]
    with pytest.raises(TypeError, match="integers"):
        ds.fetch([0.5])  # type: ignore[list-item]
    with pytest.raises(ConfigError, match=r"strings\), got None"):
        CacheDataset(cache, [None])  # type: ignore[list-item]


def test_out_of_range_and_negative_indices(cache: Path, data: dict[str, np.ndarray]) -> None:
    reader = CacheReader(str(cache))
    ds = CacheDataset(cache, ["teacher/hidden"])
    for big in (10**20, 2**63, ROWS, -ROWS - 1, -(10**20)):
        with pytest.raises(IndexError, match=f"index {big} "):
            ds[big]
        with pytest.raises(IndexError, match=f"index {big} "):
            reader.read_indices([big])
    with pytest.raises(IndexError, match=f"index {2**64 - 1} outside"):
        reader.read_indices(np.array([2**64 - 1], dtype=np.uint64))
    with pytest.raises(IndexError, match="index -1 is negative: indices here count from 0"):
        reader.read_indices([3, -1])
    want = data["teacher/hidden"].view(np.uint16)
    # the Dataset is a Python sequence: negative positions count from the end
    for pos, row in ((-1, ROWS - 1), (-ROWS, 0)):
        got = ds[pos]["teacher/hidden"].view(torch.int16).numpy().view(np.uint16)
        np.testing.assert_array_equal(got, want[row])
    got = ds.fetch([-1, 2])["teacher/hidden"].view(torch.int16).numpy().view(np.uint16)
    np.testing.assert_array_equal(got, want[[ROWS - 1, 2]])


def test_sampler_state_rejects_bools(cache: Path) -> None:
    s = CacheSampler(CacheDataset(cache), 4, seed=0)
    with pytest.raises(ConfigError, match="not an integer"):
        s.state_dict(batches_consumed=True)
    state = s.state_dict(batches_consumed=1)
    for field, value in (("batches_consumed", True), ("epoch", False), ("batches_consumed", 1.0)):
        with pytest.raises(ConfigError, match="sampler state has epoch"):
            s.load_state_dict({**state, field: value})
    s.load_state_dict(state)
    assert s.resume_offset == 1


def test_reversed_episode_range_is_named(toy_root: Path, tmp_path: Path) -> None:
    res = _cli_build(toy_root, tmp_path / "x.zarr", "--episodes", "0,3-1", check=2)
    assert res.stderr.strip() == "cachekit build: error: --episodes: range '3-1' is reversed (did you mean 1-3?)"
    assert not (tmp_path / "x.zarr").exists()


def test_closed_output_pipe_is_quiet(cache: Path) -> None:
    read, write = os.pipe()
    os.close(read)  # the reader is gone before cachekit writes a byte: every write gets EPIPE
    proc = subprocess.run([sys.executable, "-m", "cachekit", "info", str(cache)], stdout=write, stderr=subprocess.PIPE,
                          text=True, cwd=REPO, timeout=120)
    os.close(write)
    assert proc.returncode == EXIT_PIPE and proc.stderr == "", proc.stderr


def test_uncaught_exception_is_an_internal_error(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import cachekit.info

    def broken(location: str, **options: object) -> None:
        raise KeyError("arrays")  # what a bug looks like: an exception no cachekit code raises on purpose

    monkeypatch.setattr(cachekit.info, "cache_info", broken)
    res = run_cli("info", str(cache), check=EXIT_INTERNAL)
    assert res.stderr == ("cachekit info: internal error: KeyError: 'arrays' (a bug in cachekit; rerun with "
                          "'cachekit --debug info ...' for the traceback)\n")
    with pytest.raises(KeyError):
        run_cli("--debug", "info", str(cache), check=None)


def test_remote_failures_are_io_errors_and_refusals_usage(cache: Path, tmp_path: Path) -> None:
    import socket

    with socket.socket() as s:  # a port nobody listens on: connection refused on every try
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    res = run_cli("info", f"http://127.0.0.1:{port}/v1/caches/c.zarr/objects/", check=EXIT_IO)
    assert res.stderr.count("\n") == 1 and "attempts failed" in res.stderr, res.stderr
    root = tmp_path / "root"
    shutil.copytree(cache, root / "c.zarr")
    token = tmp_path / "token"
    token.write_text("s3cret-token-0123456789abcdef\n")
    token.chmod(0o600)
    with live_server(ServerConfig(root=root, port=0, token_file=token)) as base:
        env = {k: v for k, v in os.environ.items() if not k.startswith("CACHEKIT_TOKEN")}
        with pytest.MonkeyPatch.context() as mp:
            for k in set(os.environ) - set(env):
                mp.delenv(k)
            res = run_cli("info", f"{base}/v1/caches/c.zarr/objects/", check=2)  # no token: the caller's to fix
    assert "HTTP 401" in res.stderr and res.stderr.count("\n") == 1, res.stderr
