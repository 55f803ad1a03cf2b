"""Real-time priority for the threads that share the device loops' interpreter lock.

The loops run on a device host (server.sessions.worker): in a process of their own, the
threads that share their lock are the host's request and sender threads; on a thread of the
server (a test's device factory), they are all the server's threads.

A device loop under SCHED_RR wakes on time even when other processes keep both cores busy,
but it must then take the interpreter lock. When a normal-priority thread of this process
holds it (the host sending telemetry; on a server thread, a request or a writer) and
the kernel has just preempted that thread for another process, the lock stays held until
the thread is scheduled again: tens of milliseconds on a busy machine, and every loop late
at once (priority inversion; measured in docs/benchmarks.md, "device sessions"). Python
cannot lend the lock holder the waiter's priority, so while sessions run this keeps every
Python thread of the process under SCHED_RR too, just above normal and below the loops.

What bounds the cost: the interpreter lock lets these threads use at most about one core
for Python work; the kernel's real-time throttling still leaves other processes 5 % of
every second; child processes and threads start at normal priority (SCHED_RESET_ON_FORK),
so an experiment or a rule-check child never inherits it; and everything returns to
SCHED_OTHER when the last session ends."""

from __future__ import annotations

import logging
import os
import threading
import weakref

log = logging.getLogger(__name__)

#: The SCHED_RR priority of the sharing threads: the lowest real-time priority, so any loop
#: (EXOTUNE_SESSION_RT_PRIORITY, 10 by default) preempts them.
SHARED_PRIORITY = 1
#: How often new threads (a thread pool growing, a recording writer) are raised: they start
#: at normal priority because of SCHED_RESET_ON_FORK.
RESCAN_S = 0.25


def supported() -> bool:
    return all(hasattr(os, name) for name in (
        "sched_setscheduler", "sched_getscheduler", "sched_getparam", "SCHED_RR",
        "SCHED_RESET_ON_FORK"))


def policy_of(tid: int) -> tuple[int, int]:
    """(policy without SCHED_RESET_ON_FORK, priority) of thread ``tid``."""
    policy = os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK
    return policy, os.sched_getparam(tid).sched_priority


class SharedLockPriority:
    """Raises this process's Python threads to SCHED_RR ``priority`` while held.

    ``hold()`` when a session starts and ``release()`` when it ends; the first hold raises
    every thread (then again every ``rescan_s``), the last release restores them. Threads
    passed to ``exclude`` (the device loops, which set their own higher priority) and
    threads someone else put under another policy are left alone. Without permission
    (no CAP_SYS_NICE) it does nothing, like the loops' own SCHED_RR."""

    def __init__(self, priority: int = SHARED_PRIORITY, rescan_s: float = RESCAN_S) -> None:
        self.priority = priority
        self.rescan_s = rescan_s
        self.enabled = priority > 0 and supported()
        self._holds = 0
        self._raised: set[int] = set()
        self._excluded: weakref.WeakSet[threading.Thread] = weakref.WeakSet()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._keeper: threading.Thread | None = None

    @property
    def raised(self) -> frozenset[int]:
        """Native ids of the threads raised now."""
        with self._lock:
            return frozenset(self._raised)

    def exclude(self, thread: threading.Thread) -> None:
        with self._lock:
            self._excluded.add(thread)

    def hold(self) -> None:
        with self._lock:
            self._holds += 1
            if not self.enabled:
                return
            self._raise_all()
            if self._keeper is None:
                self._stop.clear()
                self._keeper = threading.Thread(target=self._keep, name="session-priority",
                                                daemon=True)
                self._keeper.start()

    def release(self) -> None:
        with self._lock:
            self._holds = max(0, self._holds - 1)
            if self._holds:
                return
            keeper, self._keeper = self._keeper, None
            self._stop.set()
            self._restore_all()
        if keeper is not None and keeper is not threading.current_thread():
            keeper.join(self.rescan_s + 1.0)

    def _keep(self) -> None:
        while not self._stop.wait(self.rescan_s):
            with self._lock:
                if self._stop.is_set():
                    return
                self._raise_all()

    def _raise_all(self) -> None:
        # threading.enumerate: only threads that run Python take the interpreter lock; a
        # library's native workers (BLAS, sqlite) never block a loop and could spin at RT.
        alive = {t.native_id: t for t in threading.enumerate() if t.native_id is not None}
        self._raised &= alive.keys()  # ended threads (their ids may be reused)
        for tid, thread in alive.items():
            if tid in self._raised or thread in self._excluded:
                continue
            try:
                if policy_of(tid)[0] != os.SCHED_OTHER:
                    continue  # a loop, or a thread someone else scheduled on purpose
                os.sched_setscheduler(tid, os.SCHED_RR | os.SCHED_RESET_ON_FORK,
                                      os.sched_param(self.priority))
            except PermissionError:
                log.info("no permission for SCHED_RR: the server's threads keep normal "
                         "priority while sessions run")
                self.enabled = False
                return
            except (ProcessLookupError, OSError):
                continue  # the thread ended meanwhile
            self._raised.add(tid)

    def _restore_all(self) -> None:
        for tid in self._raised:
            try:
                if policy_of(tid) == (os.SCHED_RR, self.priority):
                    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                continue  # ended
        self._raised.clear()
