"""The device host: the live sessions' loops, away from the web server's interpreter lock.

A host runs in a process of its own (``main``), so the loops share their interpreter lock and
garbage collector with nothing but each other: not with request handlers, telemetry sockets
or the dashboard. It can also run on a thread of the server (``serve``), for a device factory
that only exists in that process (tests inject faults that way); the protocol is the same.

Over one connection the host takes requests (tuples: open, discard, run, op, stop, sync, exit) and
sends batches of what the loops produce: rows and events for the recording, frames for the
telemetry hub, changes for the audit log, replies, and the sessions' latest snapshots. The
recording is written by the server, so a crash of either side loses what it always could:
the last second. The loops never wait for the connection: a sender thread
does, and the host ends its sessions (devices to standby) when the server goes away."""

from __future__ import annotations

import contextlib
import gc
import itertools
import logging
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from core_fuzzy.engine import compile_spec
from core_fuzzy.tuner import GainTuner
from server.devices.base import Device
from server.sessions.priority import SHARED_PRIORITY, SharedLockPriority
from server.sessions.runtime import LiveSession, SessionError
from server.sessions.watchdog import WatchdogLimits
from sim_device.settings import TuningProfile

log = logging.getLogger(__name__)

#: A device loop waking for its deadline waits for the interpreter lock; by default a busy
#: thread keeps it up to 5 ms, the whole lateness budget of a chunk.
SWITCH_INTERVAL_S = 0.001
#: How often a host in a process of its own checks that the server is still its parent.
PARENT_CHECK_S = 0.5
#: How long the host waits for its loops to end (devices in standby) when told to exit.
EXIT_WAIT_S = 5.0
#: The sender gathers what the loops produce for this long before it sends a batch. Sent item
#: by item, eight 1 kHz sessions (rows and a frame every 10 ms chunk) made ~1,600 messages a
#: second, and pickling, sending, reading and unpickling them took a third of a core on each
#: side; gathered, a batch carries every session's chunk for at most this much more latency.
SEND_INTERVAL_S = 0.005
#: A session's rows are sent once they cover this many chunks (or with anything else of that
#: session but a frame, or any reply), and its snapshot at least this often (and with
#: anything but rows and frames): each is a message the server's reader unpickles and handles
#: under its interpreter lock, where the requests and sockets wait.
ROWS_EVERY_CHUNKS = 5
SNAPSHOT_INTERVAL_S = 0.05
#: Channels the gain tuner reads; a device without them cannot be tuned.
TUNER_CHANNELS = frozenset({"i_h", "effort_b", "effort_t"})

DeviceFactory = Callable[[Any, TuningProfile], Device]


@dataclass(frozen=True)
class HostConfig:
    """What every session of a host shares."""

    rt_priority: int = 0
    watchdog: WatchdogLimits | None = None


@dataclass(frozen=True)
class Opened:
    """A device the host opened for a session that is not running yet."""

    token: int
    channels: tuple[str, ...]
    rate_hz: float
    tunable: bool


@dataclass(frozen=True)
class RunConfig:
    """How a session's loop starts (the profile is compiled into its tuner on the host)."""

    tuner_enabled: bool
    tuner_period_s: float
    thresholds: tuple[float, float]
    gains: tuple[float, float]


def sensor_ranges(device: Device) -> dict[str, tuple[float, float]]:
    """Full-scale ranges the watchdog calls saturation, as the device declares them."""
    ranges = getattr(device, "sensor_ranges", None)
    return dict(ranges) if ranges else {}


class _Outbox:
    """Everything for the server, sent in batches by one thread so no loop waits on the
    connection. A session's rows go in pieces of ``ROWS_EVERY_CHUNKS`` chunks, and before
    anything else of it but its frames; its snapshot goes at the end of a batch, with
    anything but rows and frames, and with frames at least every ``SNAPSHOT_INTERVAL_S``."""

    def __init__(self, conn: Connection, lives: dict[int, LiveSession]) -> None:
        self._conn = conn
        self._lives = lives
        self._q: queue.SimpleQueue[tuple[Any, ...] | None] = queue.SimpleQueue()
        self.broken = threading.Event()
        self.thread = threading.Thread(target=self._send, name="device-host-send",
                                       daemon=True)
        self.thread.start()

    def put(self, item: tuple[Any, ...]) -> None:
        self._q.put(item)

    def close(self) -> None:
        self._q.put(None)
        self.thread.join(EXIT_WAIT_S)

    def _send(self) -> None:
        last = 0.0
        #: rows not sent yet, by session, oldest first
        rows: dict[int, list[np.ndarray]] = {}
        #: when each session's snapshot was last sent
        snapped: dict[int, float] = {}
        while True:
            item = self._q.get()
            if item is None:
                self._conn_send(self._rows_due(rows, set(rows)))
                return
            wait = last + SEND_INTERVAL_S - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            got = [item]
            done = False
            while True:
                try:
                    more = self._q.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    done = True
                    break
                got.append(more)
            now = time.monotonic()
            batch: list[tuple[Any, ...]] = []
            snap: set[int] = set()
            for it in got:
                kind = it[0]
                if kind == "rows":
                    pending = rows.setdefault(it[1], [])
                    pending.append(it[2])
                    if len(pending) >= ROWS_EVERY_CHUNKS:
                        batch.extend(self._rows_due(rows, {it[1]}))
                    continue
                if kind == "frame":
                    if now - snapped.get(it[1], 0.0) >= SNAPSHOT_INTERVAL_S:
                        snap.add(it[1])
                elif kind == "reply":  # a sync is answered after everything queued before it
                    batch.extend(self._rows_due(rows, set(rows)))
                else:  # an event, a change, the end of the recording: after its rows
                    batch.extend(self._rows_due(rows, {it[1]}))
                    snap.add(it[1])
                batch.append(it)
            if done:
                batch.extend(self._rows_due(rows, set(rows)))
            for sid in snap:
                live = self._lives.get(sid)
                if live is not None:
                    batch.append(("snap", sid, live.snapshot()))
                    snapped[sid] = now
            for sid in [sid for sid in snapped if sid not in self._lives]:
                del snapped[sid]
            self._conn_send(batch)
            last = time.monotonic()
            if done:
                return

    @staticmethod
    def _rows_due(rows: dict[int, list[np.ndarray]], sids: set[int]) -> list[tuple[Any, ...]]:
        out = []
        for sid in sids:
            pending = rows.pop(sid, None)
            if pending:
                out.append(("rows", sid, pending[0] if len(pending) == 1
                            else np.concatenate(pending)))
        return out

    def _conn_send(self, batch: list[tuple[Any, ...]]) -> None:
        if batch and not self.broken.is_set():
            try:
                self._conn.send(batch)
            except (OSError, ValueError):  # the server is gone: the host ends
                self.broken.set()


class _PipeRecorder:
    """A session's recorder on the host: rows and events go to the server's writer."""

    def __init__(self, key: int, out: _Outbox) -> None:
        self._sid = key
        self._out = out

    def append(self, rows: np.ndarray) -> None:
        self._out.put(("rows", self._sid, rows))

    def event(self, kind: str, t: float, data: dict[str, Any],
              user_id: int | None = None) -> None:
        self._out.put(("event", self._sid, kind, t, data, user_id))

    def flush(self, timeout: float | None = 30.0) -> bool:
        return True  # the server's writer holds what matters

    def close(self) -> None:
        self._out.put(("close", self._sid))


class _PipeHub:
    """A session's telemetry on the host: every frame goes to the server's hub."""

    def __init__(self, key: int, out: _Outbox) -> None:
        self._sid = key
        self._out = out

    def publish(self, frame: dict[str, object]) -> None:
        self._out.put(("frame", self._sid, frame))

    def close(self) -> None:
        pass  # the server closes its hub when the session's end arrives


class Host:
    """The sessions of one host and the requests that drive them."""

    def __init__(self, conn: Connection, factory: DeviceFactory, config: HostConfig) -> None:
        self.conn = conn
        self.factory = factory
        self.config = config
        self.lives: dict[int, LiveSession] = {}
        self.out = _Outbox(conn, self.lives)
        self.priority = SharedLockPriority(
            SHARED_PRIORITY if config.rt_priority > SHARED_PRIORITY else 0)
        self._opened: dict[int, tuple[Device, GainTuner | None]] = {}
        self._tokens = itertools.count(1)
        self._lock = threading.Lock()
        # Opening a live device may wait seconds for its stream: never on the thread that
        # takes e-stops for the other sessions.
        self._openers = ThreadPoolExecutor(max_workers=2, thread_name_prefix="device-open")

    # --- the request loop ------------------------------------------------------------------

    def serve(self) -> None:
        """Take requests until told to exit or the server goes away; then end every
        session (devices in standby) and return."""
        try:
            while not self.out.broken.is_set():
                try:
                    msg = self.conn.recv()
                except (EOFError, OSError):
                    break
                if msg[0] == "exit":
                    break
                self._handle(msg)
        finally:
            self.end_all("the server went away")
            self._openers.shutdown(wait=False, cancel_futures=True)
            self.out.close()

    def end_all(self, reason: str) -> None:
        lives = list(self.lives.values())
        for live in lives:
            live.stop(reason, timeout=0)
        for live in lives:
            live.wait_stopped(EXIT_WAIT_S)
        with self._lock:
            opened, self._opened = list(self._opened.values()), {}
        for device, _tuner in opened:
            with contextlib.suppress(Exception):
                device.close()

    def _handle(self, msg: tuple[Any, ...]) -> None:
        kind, req = msg[0], msg[1]
        try:
            if kind == "open":
                self._openers.submit(self._open, req, msg[2], msg[3])
            elif kind == "sync":  # answered after everything the loops queued before it
                self._reply(req, None)
            elif kind == "discard":
                self._discard(msg[2])
                self._reply(req, None)
            elif kind == "run":
                self._run(msg[2], msg[3], msg[4], msg[5])
                self._reply(req, None, sid=msg[3])
            elif kind == "op":
                self._op(req, msg[2], msg[3], msg[4])
            elif kind == "stop":
                live = self.lives.get(msg[2])
                if live is not None:
                    live.stop(msg[3], timeout=0)  # its end follows as "ended"
                self._reply(req, None)
            else:
                raise ValueError(f"unknown device-host request {kind!r}")
        except Exception as exc:
            self._reply(req, exc, ok=False)

    def _reply(self, req: int, value: Any, ok: bool = True, sid: int | None = None) -> None:
        live = self.lives.get(sid) if sid is not None else None
        self.out.put(("reply", req, ok, value, sid,
                      live.snapshot() if live is not None else None))

    # --- requests ----------------------------------------------------------------------------

    def _open(self, req: int, spec: Any, profile: TuningProfile) -> None:
        try:
            device = self.factory(spec, profile)
        except Exception as exc:
            self._reply(req, exc, ok=False)
            return
        try:
            tuner: GainTuner | None = GainTuner(
                compile_spec(profile.controllers.f_Ed), compile_spec(profile.controllers.f_Eo),
                profile.tuner, gain_bicep=profile.device.gain_bicep,
                gain_tricep=profile.device.gain_tricep)
            if not set(device.channels) >= TUNER_CHANNELS:
                tuner = None
            opened = Opened(next(self._tokens), tuple(device.channels),
                            float(device.rate_hz), tuner is not None)
        except Exception as exc:
            with contextlib.suppress(Exception):
                device.close()
            self._reply(req, exc, ok=False)
            return
        with self._lock:
            self._opened[opened.token] = (device, tuner)
        self._reply(req, opened)

    def _discard(self, token: int) -> None:
        with self._lock:
            got = self._opened.pop(token, None)
        if got is not None:
            got[0].close()

    def _run(self, token: int, key: int, session_id: int, cfg: RunConfig) -> None:
        """Start ``token``'s device as session ``session_id``; the host and the server call it
        ``key`` (session ids are per database, and one host may serve several)."""
        with self._lock:
            got = self._opened.pop(token, None)
        if got is None:
            raise SessionError(f"no opened device {token} on this host")
        device, tuner = got

        if key in self.lives:
            raise SessionError(f"this host already runs a session as {key}")

        def changed(kind: str, data: dict[str, Any]) -> None:
            if kind == "ended":
                live = self.lives.pop(key, None)
                status = live.status if live is not None else "stopped"
                reason = live.end_reason if live is not None else ""
                self.out.put(("ended", key, status, reason))
                self.priority.release()
            else:
                self.out.put(("change", key, kind, data))

        live = LiveSession(
            session_id, device, recorder=_PipeRecorder(key, self.out),
            hub=_PipeHub(key, self.out),  # type: ignore[arg-type]
            tuner=tuner, tuner_enabled=cfg.tuner_enabled, tuner_period_s=cfg.tuner_period_s,
            thresholds=cfg.thresholds, gains=cfg.gains, ranges=sensor_ranges(device),
            watchdog=self.config.watchdog, on_change=changed,
            rt_priority=self.config.rt_priority)
        # A full collection of the imported world holds the interpreter lock for tens of
        # milliseconds, several chunks. Objects alive now stay alive; out of the collector's
        # sight, a later full collection is short. A young collection first, so recent
        # cyclic garbage is not frozen.
        gc.collect(1)
        gc.freeze()
        self.priority.exclude(live.thread)
        self.lives[key] = live
        self.priority.hold()  # released when the session's end is reported
        live.start()

    def _op(self, req: int, key: int, name: str, kwargs: dict[str, Any]) -> None:
        live = self.lives.get(key)
        if live is None:
            raise SessionError("the session has ended")
        if name == "use_controllers":
            profile: TuningProfile = kwargs.pop("profile")
            kwargs = {"f_ed": compile_spec(profile.controllers.f_Ed),
                      "f_eo": compile_spec(profile.controllers.f_Eo),
                      "settings": profile.tuner, **kwargs}
        fut = live.op(name, **kwargs)

        def answer(f: Future[Any]) -> None:
            exc = f.exception()
            self._reply(req, exc if exc is not None else f.result(), ok=exc is None, sid=key)
        fut.add_done_callback(answer)


def serve(conn: Connection, factory: DeviceFactory, config: HostConfig) -> None:
    """Run a host on this thread until told to exit or the connection closes."""
    try:
        Host(conn, factory, config).serve()
    finally:
        conn.close()  # the server's reader sees the end, as of a process that exits


def main(conn: Connection, config: HostConfig, parent_pid: int) -> None:
    """The entry point of a host process: the default device factory, the server as parent."""
    from server.sessions.manager import default_device_factory

    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(levelname)s device-host %(name)s: %(message)s")
    # Ctrl-C in a terminal reaches the whole process group: the server decides when its
    # sessions end (shut-down writes why), then tells the host to exit.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    gc.collect()
    gc.freeze()
    host = Host(conn, default_device_factory, config)

    def watch_parent() -> None:
        # The connection's end-of-file says the server died, unless a child of the server
        # inherited its end; a new parent says it too.
        while os.getppid() == parent_pid:
            threading.Event().wait(PARENT_CHECK_S)
        host.end_all("the server went away")
        os._exit(0)

    threading.Thread(target=watch_parent, name="device-host-parent", daemon=True).start()
    host.serve()
