"""Trials side by side in worker processes that die with their parent, report their progress, and one run per folder.

A killed parent (``kill -9``, a closed terminal, a cluster's pre-emption) must not leave
its workers training on, racing the restarted run for the same checkpoints and CSVs: on
Linux each worker asks the kernel for ``SIGKILL`` when its parent goes
(``PR_SET_PDEATHSIG``), and a watchdog thread checks the parent elsewhere. A second run
on an output folder that a live run holds is refused (an advisory ``flock``, released by
the kernel however the holder ends). Ctrl-C is the parent's to handle: workers ignore
``SIGINT``; the parent asks them to stop after their current iteration, so that they exit as
finished workers do (a terminated one would leave the replay buffers' semaphores behind).
Every trial-iteration is reported through :func:`report_progress` to the parent's one
progress bar (a queue from a worker, a direct call in the parent).
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

_PR_SET_PDEATHSIG = 1


def _watch_parent(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(1)
        time.sleep(0.5)


_progress = None  # where this process reports its trial-iterations: a queue (a worker) or a function
_stop = None  # set by the parent on Ctrl-C: a worker ends its trial's current iteration and exits


def stop_requested() -> bool:
    """Whether the parent asked this worker to stop (after a Ctrl-C)."""
    return _stop is not None and _stop.is_set()


def set_progress(channel) -> None:
    """Report this process's trial-iterations to ``channel``: a queue, a function, or None."""
    global _progress
    _progress = channel


def report_progress(name: str, seed: int, iteration: int, mean_return: float) -> None:
    """One trial-iteration done (nothing happens where no one listens)."""
    if _progress is None:
        return
    item = (name, seed, iteration, mean_return)
    _progress(*item) if callable(_progress) else _progress.put(item)


def init_worker(parent: int, progress=None, stop=None) -> None:
    """Pool initializer: die with ``parent``; leave Ctrl-C to it (``stop``, an event it sets,
    ends the worker's trial after its current iteration); report progress to its queue
    ``progress``; quiet TorchRL; no process-shared tqdm lock."""
    global _stop
    _stop = stop
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):  # an exotic libc: the watchdog below still works
            pass
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops the pool on Ctrl-C: no traceback per worker
    set_progress(progress)
    # tqdm's default lock is a multiprocessing semaphore; a worker ended by its pool
    # would leak it ("leaked semaphore" warnings at exit). Workers show no bars anyway.
    from tqdm.auto import tqdm

    tqdm.set_lock(threading.RLock())
    logging.getLogger("torchrl").setLevel(logging.WARNING)


class RunLocked(RuntimeError):
    """Another live run writes to the same output folder."""


@contextmanager
def run_lock(out: Path):
    """Hold ``out/.lock`` for the duration of a run; :class:`RunLocked` if a live run holds it."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / ".lock"
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock, say so once
        logging.getLogger(__name__).warning("no file locking on this platform: %s is not protected", out)
        yield
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            raise RunLocked(
                f"another run (pid {holder}) is writing to {out}; wait for it to end or choose another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock
