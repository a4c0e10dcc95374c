"""Worker processes that never outlive their parent.

A build, a :class:`~cachekit.loader.CacheLoader` and ``cachekit serve --workers N`` start worker
processes (DataLoader workers, uvicorn's workers). When their parent is killed with SIGKILL (OOM
killer, a scheduler's hard limit, ``kill -9``) nobody tells them: torch's own watchdog notices only
between batches and a worker then blocks on a full result pipe nobody reads, so orphans were seen
alive 90 s later, each holding a decoder, file handles and memory, and keeping multiprocessing's
resource tracker alive through the pipe they inherited.

:func:`die_with_parent` asks the kernel to send SIGKILL to the calling process the moment its parent
exits (Linux ``prctl(PR_SET_PDEATHSIG)``), or, with ``kernel=False``, elsewhere, or if prctl fails,
a daemon thread polls the parent's pid twice a second and exits the process when it is gone. Either
way a parent that died before the call is caught by comparing the parent pid with the one the
parent recorded.

Why not always the kernel's way: for PR_SET_PDEATHSIG the "parent" is the *thread* that forked the
worker, so workers started from a thread that then ends would be killed although the process lives.
The build and uvicorn start their workers from the main thread and use it; a
:class:`~cachekit.loader.CacheLoader` (persistent workers, iterated from whatever thread the
training code uses) takes the polling watch instead.

A build's decode workers are forked by multiprocessing's fork server (:func:`decode_context`), so
their parent is the server, not the build: :class:`WorkerInit` then watches the build's own pid
(:func:`watch_process`), and the server exits once its workers have.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.context
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = ["DECODE_PRELOAD", "PARENT_ENV", "WorkerInit", "decode_context", "die_with_parent", "watch_process"]

#: Environment variable through which a supervisor tells processes it spawns its pid.
PARENT_ENV = "CACHEKIT_PARENT_PID"
_PR_SET_PDEATHSIG = 1
_POLL_S = 0.5


def _prctl_pdeathsig(sig: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch(parent: int) -> None:
    while True:
        time.sleep(_POLL_S)
        if os.getppid() != parent:
            os._exit(1)


def die_with_parent(parent: int | None = None, *, kernel: bool = True) -> None:
    """Make the calling process exit when its parent process ``parent`` (default: the current parent) dies.

    Call it first thing in a worker. ``kernel=True``: the kernel kills it at once (Linux; only if the
    thread that started it lives as long as the worker should, see the module docstring); otherwise,
    or where that is unavailable, a thread checks every 0.5 s. Costs one system call or one sleeping thread.
    """
    parent = os.getppid() if parent is None else int(parent)
    if not (kernel and _prctl_pdeathsig(signal.SIGKILL)):
        threading.Thread(target=_watch, args=(parent,), name="cachekit-parent-watch", daemon=True).start()
    if os.getppid() != parent:  # the parent died before the kernel was told to watch it
        os._exit(1)


class WorkerInit:
    """A DataLoader ``worker_init_fn`` that calls :func:`die_with_parent` and then the user's own
    (``kernel``: as for :func:`die_with_parent`).

    Built in the parent, so it records the parent's pid (a worker whose parent died before it started
    exits at once); picklable, for the ``spawn`` and ``forkserver`` start methods.
    """

    def __init__(self, then: Callable[[int], Any] | None = None, *, kernel: bool = True):
        self.parent = os.getpid()
        self.then = then
        self.kernel = kernel

    def __call__(self, worker_id: int) -> None:
        if os.getppid() == self.parent:
            die_with_parent(self.parent, kernel=self.kernel)
        else:  # forked by multiprocessing's fork server, which lives as long as its workers do
            watch_process(self.parent)
        if self.then is not None:
            self.then(worker_id)


def watch_process(pid: int) -> None:
    """Exit the calling process (``os._exit(1)``) when process ``pid`` exits, or now if it is gone.

    For a worker whose parent is not the process it serves: multiprocessing's fork server passes
    every worker the pipe whose end tells the server its client is gone, so the server outlives
    a SIGKILLed client as long as the workers live, and the kernel's parent-death signal (which
    refers to the server) never comes. A daemon thread waits on a pidfd (Linux; exact, immune to
    pid reuse) or polls every 0.5 s.
    """
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        os._exit(1)
    except (AttributeError, OSError):  # no pidfd here: poll
        threading.Thread(target=_poll_pid, args=(pid,), name="cachekit-parent-watch", daemon=True).start()
        return

    def wait() -> None:
        select.select([fd], [], [])
        os._exit(1)

    threading.Thread(target=wait, name="cachekit-parent-watch", daemon=True).start()


def _poll_pid(pid: int) -> None:
    while True:
        time.sleep(_POLL_S)
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            os._exit(1)
        except PermissionError:  # alive, another user's
            pass


#: What a build's decode workers import: loaded once in the fork server instead of in every worker.
DECODE_PRELOAD = ["cachekit.source", "cachekit.teachers", "lerobot.datasets.lerobot_dataset",
                  "lerobot.datasets.video_utils", "pyarrow.parquet"]


def decode_context() -> multiprocessing.context.BaseContext:
    """The start method of a build's decode workers: multiprocessing's fork server (started now, in the
    background, with :data:`DECODE_PRELOAD` imported there once), where the platform has one, else spawn.

    A spawned worker imports torch, lerobot and cachekit itself (8-11 s of CPU here, per worker, each
    build); a worker forked from the server starts in well under a second. The server is one
    single-threaded process per build process and forks nothing but workers; a worker it forked exits
    when the build does (:func:`watch_process`), and the server then exits too.
    """
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    from multiprocessing import forkserver

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(DECODE_PRELOAD)  # effective only before the server first starts
    forkserver.ensure_running()
    return ctx
