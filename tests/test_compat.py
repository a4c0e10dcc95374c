"""Guard tests for cachekit/compat.py: each private behaviour of another package that cachekit relies
on, exercised against the installed package, with exact expected values.

One test (or two) per entry of the module's table; each fails when the private behaviour changes
(the module docstring says what would break). A second kind of test shows that the first-use checks
raise :class:`~cachekit.errors.CompatibilityError`, naming the package, instead of falling back.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np
import pytest
import torch
import zarr
from torch.utils.data import DataLoader, Dataset

from cachekit import compat
from cachekit.errors import CompatibilityError

REPO = Path(__file__).resolve().parents[1]


# -- torch: storages ----------------------------------------------------------------------------------


def test_storage_use_count_follows_views() -> None:
    """Each tensor or view of a storage adds exactly one; a numpy array of a view keeps the view's;
    all gone, the count is back where it was (what CacheLoader's slot reuse needs)."""
    storage = compat.new_shared_storage(64)
    t = torch.empty(0, dtype=torch.uint8).set_(storage, 0, (64,))
    base = compat.storage_use_count(storage)
    view = t[8:16]
    assert compat.storage_use_count(storage) == base + 1
    view2 = view[1:].view(torch.int8)
    assert compat.storage_use_count(storage) == base + 2
    array = view.numpy()
    del view, view2
    assert compat.storage_use_count(storage) == base + 1  # the array holds its tensor
    del array
    assert compat.storage_use_count(storage) == base
    del t
    assert compat.storage_use_count(storage) == base - 1


def test_storage_use_count_fails_loudly_when_gone(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delattr(torch._C, "_storage_Use_Count")
    compat._use_count.cache_clear()
    try:
        with pytest.raises(CompatibilityError, match=r"torch .*_storage_Use_Count is gone.*verified with torch 2\.11"):
            compat.storage_use_count(torch.UntypedStorage(4))
    finally:
        monkeypatch.undo()
        compat._use_count.cache_clear()
    assert compat.storage_use_count(torch.UntypedStorage(4)) == 1


def test_new_shared_storage_is_shared_with_a_child() -> None:
    """The block is shared memory of the size asked: what a forked child writes, the parent reads."""
    storage = compat.new_shared_storage(4096)
    assert storage.is_shared() and storage.nbytes() == 4096
    t = torch.empty(0, dtype=torch.int32).set_(storage, 0, (1024,))
    t.zero_()
    pid = os.fork()
    if pid == 0:  # the child: write and leave at once (no atexit, no pytest teardown)
        t.copy_(torch.arange(1024, dtype=torch.int32))
        os._exit(0)
    _, status = os.waitpid(pid, 0)
    assert status == 0
    assert torch.equal(t, torch.arange(1024, dtype=torch.int32))


# -- torch: DataLoader workers --------------------------------------------------------------------------


class _Pids(Dataset[int]):
    """Each item is the process id of whoever read it."""

    def __len__(self) -> int:
        return 8

    def __getitem__(self, index: int) -> int:
        return os.getpid()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _wait_gone(pids: set[int], seconds: float) -> set[int]:
    deadline = time.monotonic() + seconds
    while (left := {p for p in pids if _alive(p)}) and time.monotonic() < deadline:
        for p in left:  # reap our own children, if they are
            try:
                os.waitpid(p, os.WNOHANG)
            except ChildProcessError:
                pass
        time.sleep(0.05)
    return {p for p in pids if _alive(p)}


def test_shutdown_workers_stops_the_processes() -> None:
    """While the iterator is still referenced (no garbage collection can stop them), the workers are gone."""
    loader = DataLoader(_Pids(), batch_size=2, num_workers=2)
    it = iter(loader)
    pids = {int(p) for p in next(it)} | {int(p) for p in next(it)}
    assert len(pids) == 2 and os.getpid() not in pids
    compat.shutdown_workers(it)
    assert _wait_gone(pids, 10) == set()
    compat.shutdown_workers(iter(DataLoader(_Pids(), batch_size=2)))  # in-process: nothing to stop
    with pytest.raises(TypeError, match="not a DataLoader iterator"):
        compat.shutdown_workers(iter([1, 2]))


def test_drop_persistent_iterator_starts_new_workers() -> None:
    """Persistent workers serve every epoch; stopped and dropped, the next epoch has new ones."""
    loader = DataLoader(_Pids(), batch_size=4, num_workers=1, persistent_workers=True)
    first = {int(p) for b in loader for p in b}
    assert {int(p) for b in loader for p in b} == first and len(first) == 1  # the same worker
    compat.shutdown_workers(loader._iterator)
    compat.drop_persistent_iterator(loader)
    second = {int(p) for b in loader for p in b}
    assert len(second) == 1 and second != first
    compat.shutdown_workers(loader._iterator)
    with pytest.raises(CompatibilityError, match="DataLoader no longer keeps its persistent iterator"):
        compat.drop_persistent_iterator(object())


# -- CPython: reference counts ----------------------------------------------------------------------


def test_refcount_threshold_on_this_python() -> None:
    """A buffer only its list holds counts 2 on CPython 3.12 (the list's, the call's); every live view,
    a view of a view too (numpy points it at the first base), keeps it taken."""
    assert compat._list_only_refs() == 2, "the threshold moved: check cachekit/remote.py's buffer reuse on this Python"
    bufs = [np.empty(1 << 20, np.uint8), np.empty(16, np.uint8)]
    assert compat.only_the_list_holds(bufs, 0) and compat.only_the_list_holds(bufs, 1)
    view = bufs[0][:100]
    assert not compat.only_the_list_holds(bufs, 0) and compat.only_the_list_holds(bufs, 1)
    deeper = view[10:20]
    del view
    assert deeper.base is bufs[0] and not compat.only_the_list_holds(bufs, 0)
    del deeper
    assert compat.only_the_list_holds(bufs, 0)
    alias = bufs[1]
    assert not compat.only_the_list_holds(bufs, 1)
    del alias


# -- prometheus_client --------------------------------------------------------------------------------


def test_prometheus_multiprocess_mode_and_file_names(tmp_path: Path) -> None:
    """Without the variable, values live in the process; with it (set before the first import) a
    process writes ``counter_<pid>.db`` and ``gauge_livesum_<pid>.db``, which live_gauge_pids finds and
    prometheus_client's own mark_process_dead removes."""
    assert os.environ.get("PROMETHEUS_MULTIPROC_DIR") is None
    assert compat.prometheus_multiprocess() is False
    code = ("import json, os\n"
            "from prometheus_client import Counter, Gauge\n"
            "from cachekit.compat import live_gauge_pids, prometheus_multiprocess\n"
            "d = os.environ['PROMETHEUS_MULTIPROC_DIR']\n"
            "Counter('c', 'c', registry=None).inc()\n"
            "Gauge('g', 'g', multiprocess_mode='livesum', registry=None).inc()\n"
            "print(json.dumps([prometheus_multiprocess(), os.getpid(), sorted(live_gauge_pids(d))]))\n")
    env = {**os.environ, "PROMETHEUS_MULTIPROC_DIR": str(tmp_path), "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120,
                          check=True)
    mode, pid, live = json.loads(proc.stdout)
    assert mode is True and live == [pid]
    assert sorted(os.listdir(tmp_path)) == [f"counter_{pid}.db", f"gauge_livesum_{pid}.db"]
    from prometheus_client import multiprocess

    multiprocess.mark_process_dead(pid, str(tmp_path))
    assert compat.live_gauge_pids(str(tmp_path)) == set()
    assert os.listdir(tmp_path) == [f"counter_{pid}.db"]


def test_prometheus_mode_fails_loudly_when_gone(monkeypatch: pytest.MonkeyPatch) -> None:
    from prometheus_client import values

    monkeypatch.delattr(values.ValueClass, "_multiprocess")
    with pytest.raises(CompatibilityError, match=r"prometheus_client .*ValueClass._multiprocess is gone"):
        compat.prometheus_multiprocess()


# -- zarr ---------------------------------------------------------------------------------------------


def test_bfloat16_round_trips_through_zarr(tmp_path: Path) -> None:
    """The extension type through zarr-python's own API: metadata as the format says, every bit back
    (NaN payloads, infinities, signed zero, subnormals), and a store coroutine run by zarr_sync."""
    from zarr.dtype import parse_dtype
    from zarr.storage import LocalStore

    assert isinstance(parse_dtype("bfloat16", zarr_format=3), compat.BFloat16)
    bits = np.array([0x0000, 0x8000, 0x7F80, 0xFF80, 0x7FC1, 0x0001, 0x3F80, 0xC2F7] * 4, np.uint16).reshape(8, 4)
    data = bits.view(ml_dtypes.bfloat16)
    store = LocalStore(tmp_path / "a.zarr")
    arr = zarr.create_array(store, shape=data.shape, chunks=(2, 4), dtype=data.dtype, fill_value=0)
    arr[:] = data
    meta = json.loads((tmp_path / "a.zarr" / "zarr.json").read_text())
    assert meta["data_type"] == "bfloat16" and meta["fill_value"] == 0.0
    assert {"name": "bytes", "configuration": {"endian": "little"}} in meta["codecs"]
    back = zarr.open_array(LocalStore(tmp_path / "a.zarr", read_only=True), mode="r")[:]
    assert back.dtype == np.dtype(ml_dtypes.bfloat16) and np.array_equal(back.view(np.uint16), bits)
    chunk = tmp_path / "a.zarr" / "c" / "0" / "0"
    assert compat.zarr_sync(store.getsize("c/0/0")) == chunk.stat().st_size
    assert compat.zarr_sync(store.exists("c/9/9")) is False
    compat.register_bfloat16()  # idempotent
    from zarr.core.dtype import data_type_registry

    assert data_type_registry.contents["bfloat16"] is compat.BFloat16


def test_bfloat16_reads_in_tensorstore(tmp_path: Path) -> None:
    """What zarr-python writes with the type, TensorStore (the format's other reader) reads bit for bit."""
    import tensorstore as ts  # (the test extra)

    data = np.arange(-8, 8, dtype=np.float32).astype(ml_dtypes.bfloat16).reshape(4, 4) / 3
    path = str(tmp_path / "b.zarr")
    zarr.create_array(path, shape=data.shape, chunks=(2, 4), dtype=data.dtype, fill_value=0)[:] = data
    got = ts.open({"driver": "zarr3", "kvstore": {"driver": "file", "path": path}}).result().read().result()
    assert np.array_equal(np.asarray(got).view(np.uint16), data.view(np.uint16))


# -- transformers ---------------------------------------------------------------------------------------


def _tiny_llama(seed: int = 0) -> Any:
    from transformers import LlamaConfig, LlamaForCausalLM

    cfg = LlamaConfig(vocab_size=64, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
                      num_key_value_heads=2, max_position_embeddings=64,
                      rope_parameters={"rope_type": "default", "rope_theta": 500.0}, tie_word_embeddings=False,
                      use_cache=False, attn_implementation="sdpa")
    torch.manual_seed(seed)
    return LlamaForCausalLM(cfg).eval()


def test_zarr_drain_waits_for_writes_left_running(tmp_path: Path) -> None:
    """A gather that raised leaves its sibling writes running on zarr's loop: drain waits for them."""
    import asyncio

    from zarr.core.buffer.cpu import Buffer
    from zarr.core.sync import _get_loop
    from zarr.storage import LocalStore

    store = LocalStore(str(tmp_path))

    async def slow_write() -> None:
        await asyncio.sleep(0.3)
        await store.set("late", Buffer.from_bytes(b"x"))

    asyncio.run_coroutine_threadsafe(slow_write(), _get_loop())  # nobody awaits it, as after a failed gather
    compat.zarr_drain()
    assert (tmp_path / "late").read_bytes() == b"x"
    assert not list(tmp_path.glob("*.partial"))


def test_4d_mask_is_honoured_by_llama() -> None:
    """A tiny real Llama: the causal 4-D mask gives the logits of the equivalent 2-D padding mask; a
    bidirectional one is not made causal (the first token sees the last); pad keys stay masked."""
    from cachekit.teachers.prismatic import attention_bias

    model = _tiny_llama()
    ids = torch.tensor([[1, 5, 9, 13, 17, 21], [1, 7, 11, 3, 0, 0]])
    valid = torch.tensor([[True] * 6, [True] * 4 + [False] * 2])
    embeds = model.get_input_embeddings()(ids)
    with torch.no_grad():
        want = model(input_ids=ids, attention_mask=valid.long()).logits
        mask = attention_bias(valid, causal=True, dtype=embeds.dtype)
        causal = model.lm_head(compat.llama_hidden_states(model.model, embeds, mask))
        torch.testing.assert_close(causal[valid], want[valid], rtol=0, atol=1e-5)

        def bidirectional(e: torch.Tensor) -> torch.Tensor:
            return compat.llama_hidden_states(model.model, e, attention_bias(valid, causal=False, dtype=e.dtype))

        h = bidirectional(embeds)
        later = embeds.clone()
        later[:, 3] += 1.0  # a later valid token
        assert (bidirectional(later)[:, 0] - h[:, 0]).abs().max() > 1e-3  # seen from position 0: not causal
        pads = embeds.clone()
        pads[1, 4:] = torch.randn(2, embeds.shape[-1])
        assert torch.equal(bidirectional(pads)[1, :4], h[1, :4])  # pad keys masked


def test_4d_mask_check_fails_loudly(monkeypatch: pytest.MonkeyPatch) -> None:
    import transformers.masking_utils as masking

    model = _tiny_llama()
    monkeypatch.setattr(masking, "create_causal_mask", lambda **kw: kw["attention_mask"].clone())
    with pytest.raises(CompatibilityError, match=r"transformers .*no longer returns a 4-D attention mask unchanged"):
        compat.llama_hidden_states(model.model, torch.zeros(1, 2, 32), torch.zeros(1, 1, 2, 2))


def test_rotary_matches_the_formula() -> None:
    """cos/sin of RoPE as the paper writes them: angle p * theta^(-2i/d), each half repeated (float64 here)."""
    from transformers.models.llama.modeling_llama import LlamaRotaryEmbedding

    model = _tiny_llama()
    rotary = model.model.rotary_emb
    assert type(rotary) is LlamaRotaryEmbedding
    d, theta = 32 // 4, 500.0
    pos = torch.arange(20)[None]
    cos, sin = rotary(torch.zeros(1, 20, 32), pos)
    angle = pos[0, :, None].double() * theta ** (-torch.arange(0, d, 2).double() / d)
    torch.testing.assert_close(cos[0].double(), torch.cat([angle.cos(), angle.cos()], -1), rtol=0, atol=1e-6)
    torch.testing.assert_close(sin[0].double(), torch.cat([angle.sin(), angle.sin()], -1), rtol=0, atol=1e-6)


def test_rebuild_rotary_after_a_meta_load() -> None:
    """The RoPE buffers are not in the state dict: after a meta-device load they are meta until
    rebuilt, and rebuilt the model computes exactly what the original does."""
    model = _tiny_llama(seed=3)
    state = model.state_dict()
    assert not any("rotary" in k for k in state)
    with torch.device("meta"):
        loaded = type(model)(model.config)
    loaded.load_state_dict(state, strict=True, assign=True)
    assert loaded.model.rotary_emb.inv_freq.is_meta
    compat.rebuild_rotary(loaded, torch.device("cpu"))
    ids = torch.tensor([[1, 2, 3, 4, 5]])
    with torch.no_grad():
        assert torch.equal(loaded.eval()(input_ids=ids).logits, model(input_ids=ids).logits)
    with torch.device("meta"):
        broken = type(model)(model.config)
    broken.register_buffer("left_on_meta", torch.empty(1, device="meta"), persistent=False)
    with pytest.raises(CompatibilityError, match="buffers not rebuilt after a meta-device load"):
        compat.rebuild_rotary(broken, torch.device("cpu"))


# -- lerobot ------------------------------------------------------------------------------------------


def test_dataset_video_backend(toy_root: Path) -> None:
    """The backend a LeRobotDataset was opened with, as lerobot keeps it."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("cachekit/toy", root=toy_root, video_backend="pyav")
    assert compat.dataset_video_backend(ds) == "pyav"
    with pytest.raises(CompatibilityError, match=r"lerobot .*_video_backend"):
        compat.dataset_video_backend(object())


# -- pydantic-settings: the environment source over a given mapping -------------------------------------


def test_env_source_reads_the_given_mapping(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The source parses the mapping it is given, not os.environ: prefix and case as pydantic-settings
    applies them, empty values ignored, unknown variables left out."""
    from cachekit.server import ServerConfig

    monkeypatch.setenv("CACHEKIT_SERVE_PORT", "1")  # what os.environ says must not leak in
    given = {"CACHEKIT_SERVE_PORT": "9", "cachekit_serve_workers": "3", "CACHEKIT_SERVE_HOST": "",
             "CACHEKIT_SERVE_X": "1"}
    assert compat.env_source(ServerConfig, given)() == {"port": "9", "workers": "3"}
    assert ServerConfig.from_env({**given, "CACHEKIT_SERVE_ROOT": str(tmp_path)}).port == 9

