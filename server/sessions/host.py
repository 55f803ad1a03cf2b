"""The server's side of a device host: requests out, the loops' output in, one proxy per session.

``DeviceHost`` starts a host (``server.sessions.worker``) in a process of its own or on a
thread, sends it requests and reads what it sends back on one reader thread: rows and events
go to each session's ``RecordingWriter``, frames to its ``TelemetryHub``, changes to the
manager's callback. ``RemoteSession`` is what the API and the dashboard hold: the same calls
as a ``LiveSession`` (snapshot, commands, stop), answered by the loop on the host. A host
process that dies ends its sessions as failed; the server keeps serving."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import logging
import multiprocessing
import os
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Any

from server.recordings.writer import RecordingWriter
from server.sessions.fanout import TelemetryHub
from server.sessions.runtime import SessionError, Snapshot, recording_error, recording_timing
from server.sessions.worker import DeviceFactory, HostConfig, Opened, RunConfig, main, serve
from sim_device.settings import TuningProfile

log = logging.getLogger(__name__)

#: How long a command waits for its session's loop (a chunk is 10 ms).
COMMAND_TIMEOUT_S = 2.0
#: How long opening a device may take (a live device's stream is looked up for 5 s).
OPEN_TIMEOUT_S = 30.0
#: How long a host process may take to start and exit.
START_TIMEOUT_S = 60.0
EXIT_TIMEOUT_S = 10.0

ChangeCallback = Callable[[str, dict[str, Any]], None]

#: Names of sessions on hosts: unique in this process (session ids are per database).
_keys = itertools.count(1)
_shared: dict[HostConfig, DeviceHost] = {}
_shared_lock = threading.Lock()


def shared_host(config: HostConfig) -> DeviceHost:
    """The device host process for ``config``, started if none runs: every manager in this
    process (one per app; tests make many) shares it, so it starts once. It ends with this
    process, or by itself when this process dies."""
    with _shared_lock:
        host = _shared.get(config)
        if host is None or not host.alive:
            host = _shared[config] = DeviceHost(config)
        return host


class HostGone(SessionError):
    """The device host ended (its process died or the server is shutting down)."""


class RemoteSession:
    """A live session whose loop runs on a device host."""

    def __init__(self, host: DeviceHost, key: int, session_id: int, recorder: RecordingWriter,
                 on_change: ChangeCallback, snapshot: Snapshot | None = None) -> None:
        self.id = session_id
        self.key = key  # the session's name on its host
        self.host = host
        self.recorder = recorder
        self.hub = TelemetryHub()
        self.on_change = on_change
        #: set when the recording lost data or cannot be written (the session runs on)
        self.recording_error: str | None = None
        self.status = "running"
        self.end_reason = ""
        self._snapshot = snapshot
        self._ended = threading.Event()  # the host reported the loop's end
        self._stopped = threading.Event()  # ... and the recording is closed

    # --- state -------------------------------------------------------------------------------

    @property
    def alive(self) -> bool:
        return not self._ended.is_set()

    @property
    def loop_tid(self) -> int | None:
        """The kernel's id of the loop's thread (on the host; Linux ids are system-wide)."""
        snap = self._snapshot
        return snap.timing.get("loop_tid") if snap is not None else None

    def snapshot(self) -> Snapshot:
        snap = self._snapshot
        if snap is None:
            raise SessionError(f"session {self.id} has not reported yet")
        stats = self.recorder.stats
        self.recording_error = recording_error(self.recording_error, stats)
        status = self.status if self._stopped.is_set() else snap.status
        return dataclasses.replace(snap, status=status, recording_error=self.recording_error,
                                   timing={**snap.timing, **recording_timing(stats)})

    def wait_stopped(self, timeout: float | None = None) -> bool:
        return self._stopped.wait(timeout)

    # --- commands ------------------------------------------------------------------------------

    def _op(self, name: str, **kwargs: Any) -> Any:
        if not self.alive:
            raise SessionError(f"session {self.id} has ended")
        return self.host.request(("op", self.key, name, kwargs), COMMAND_TIMEOUT_S,
                                 f"session {self.id} did not answer within "
                                 f"{COMMAND_TIMEOUT_S} s")

    def estop(self, user_id: int | None) -> None:
        self._op("estop", user_id=user_id)

    def resume(self, user_id: int | None) -> str:
        return self._op("resume", user_id=user_id)

    def update(self, changes: dict[str, Any], user_id: int | None) -> dict[str, Any]:
        return self._op("update", changes=changes, user_id=user_id)

    def use_controllers(self, profile: TuningProfile, user_id: int | None) -> None:
        """Tune with ``profile``'s controllers and tuner settings from the next period on."""
        self._op("use_controllers", profile=profile, user_id=user_id)

    def marker(self, label: str, note: str, user_id: int | None) -> float:
        return self._op("marker", label=label, note=note, user_id=user_id)

    def calibrate(self, user_id: int | None) -> None:
        self._op("calibrate", user_id=user_id)

    def stop(self, reason: str = "stopped", timeout: float = 5.0) -> None:
        """End the loop (the device is left in standby) and wait for the recording to close."""
        if not self.end_reason:
            self.end_reason = reason
        if self.alive:
            # A host that is gone reports the session's end as a failure by itself.
            with contextlib.suppress(SessionError):
                self.host.request(("stop", self.key, reason), COMMAND_TIMEOUT_S,
                                  f"session {self.id}'s device host did not answer")
        self._stopped.wait(timeout)

    # --- what the host reports (the host's reader and closer threads) -----------------------

    def _ended_on_host(self, status: str, reason: str) -> None:
        self.status = status
        if reason:
            self.end_reason = reason
        self._ended.set()


class DeviceHost:
    """One device host and the sessions it runs."""

    def __init__(self, config: HostConfig, factory: DeviceFactory | None = None) -> None:
        """A host in a process of its own with the default device factory, or, given a
        ``factory`` (which need not survive pickling), on a thread of this process."""
        self.config = config
        self.in_process = factory is not None
        self._conn, child = multiprocessing.Pipe(duplex=True)
        self._sessions: dict[int, RemoteSession] = {}
        self._pending: dict[int, Future[Any]] = {}
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._gone: str | None = None
        # Closing a recording waits for its last second to be written: off the reader.
        self._closer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="device-host-end")
        self.process: multiprocessing.process.BaseProcess | None = None
        if factory is not None:
            self._thread: threading.Thread | None = threading.Thread(
                target=serve, args=(child, factory, config), name="device-host", daemon=True)
            self._thread.start()
        else:
            self._thread = None
            ctx = multiprocessing.get_context("spawn")
            self.process = ctx.Process(target=main, args=(child, config, os.getpid()),
                                       name="exotune-device-host", daemon=True)
            self.process.start()
            child.close()
        self._reader = threading.Thread(target=self._read, name="device-host-read",
                                        daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.process.pid if self.process is not None and self.process.pid else \
            os.getpid()

    @property
    def alive(self) -> bool:
        return self._gone is None

    def sessions(self) -> list[RemoteSession]:
        with self._lock:
            return list(self._sessions.values())

    # --- requests ----------------------------------------------------------------------------

    def request(self, msg: tuple[Any, ...], timeout: float, late: str) -> Any:
        """Send ``msg`` (its kind first) and wait for the host's answer; an error the host
        raised is raised here."""
        fut: Future[Any] = Future()
        with self._lock:
            if self._gone is not None:
                raise HostGone(self._gone)
            req = next(self._ids)
            self._pending[req] = fut
        try:
            with self._send_lock:
                self._conn.send((msg[0], req, *msg[1:]))
        except (OSError, ValueError) as exc:
            with self._lock:
                self._pending.pop(req, None)
            raise HostGone(f"the device host is gone: {exc}") from None
        try:
            return fut.result(timeout)
        except FutureTimeout:
            with self._lock:
                self._pending.pop(req, None)
            raise SessionError(late) from None

    def open(self, spec: Any, profile: TuningProfile) -> Opened:
        return self.request(("open", spec, profile), OPEN_TIMEOUT_S,
                            f"the device did not open within {OPEN_TIMEOUT_S} s")

    def sync(self, timeout: float = COMMAND_TIMEOUT_S) -> bool:
        """Wait until what the loops produced before this call has reached the writers and
        hubs; False if the host did not answer."""
        try:
            self.request(("sync",), timeout, "the device host did not answer")
        except SessionError:
            return False
        return True

    def discard(self, token: int) -> None:
        try:
            self.request(("discard", token), COMMAND_TIMEOUT_S, "the device host did not answer")
        except SessionError:
            log.warning("device %s could not be closed on its host", token)

    def run(self, token: int, session_id: int, cfg: RunConfig, recorder: RecordingWriter,
            on_change: ChangeCallback) -> RemoteSession:
        """Start the loop of an opened device as session ``session_id``."""
        key = next(_keys)
        remote = RemoteSession(self, key, session_id, recorder, on_change)
        with self._lock:
            self._sessions[key] = remote
        try:
            self.request(("run", token, key, session_id, cfg), START_TIMEOUT_S,
                         "the device host did not start the session")
        except BaseException:
            with self._lock:
                self._sessions.pop(key, None)
            # Should the host start it after all, it stops at once (device in standby).
            with contextlib.suppress(OSError, ValueError), self._send_lock:
                self._conn.send(("stop", 0, key, "the server gave up starting it"))
            raise
        return remote

    def close(self, timeout: float = EXIT_TIMEOUT_S) -> None:
        """Tell the host to end its sessions and exit; wait for it."""
        if self._gone is None:
            try:
                with self._send_lock:
                    self._conn.send(("exit", 0))
            except (OSError, ValueError):
                pass
        self._reader.join(timeout)
        if self._thread is not None:
            self._thread.join(timeout)
        if self.process is not None:
            self.process.join(timeout)
            if self.process.is_alive():
                self.process.kill()
                self.process.join(timeout)
        self._closer.shutdown(wait=True)
        self._conn.close()

    # --- what the host sends -------------------------------------------------------------------

    def _read(self) -> None:
        why = "the device host ended"
        try:
            while True:
                try:
                    batch = self._conn.recv()
                except (EOFError, OSError):
                    break
                self._dispatch(batch)
        except Exception as exc:  # a bad message: nothing later can be trusted either
            log.exception("device host: reading its output failed")
            why = f"the server could not read the device host: {exc}"
        finally:
            self._host_gone(why)

    def _dispatch(self, batch: list[tuple[Any, ...]]) -> None:
        with self._lock:
            sessions = dict(self._sessions)
        # The newest snapshots first: a change handled below reads the state it made.
        latest: set[int] = set()
        for item in batch:
            if item[0] == "snap" and item[1] in sessions:
                sessions[item[1]]._snapshot = item[2]
                latest.add(item[1])
        for item in batch:
            try:
                self._handle(item, sessions, latest)
            except Exception as exc:  # one session's bad output must not end the others
                remote = sessions.get(item[1]) if item[0] != "reply" else None
                log.exception("device host: %s of session %s could not be handled", item[0],
                              remote.id if remote is not None else "?")
                if remote is not None:
                    remote.recording_error = f"the server could not take the session's " \
                                             f"{item[0]}: {exc}"

    def _handle(self, item: tuple[Any, ...], sessions: dict[int, RemoteSession],
                latest: set[int]) -> None:
        kind = item[0]
        if kind == "snap":
            return
        if kind == "reply":
            _, req, ok, value, sid, snap = item
            if snap is not None and sid in sessions and sid not in latest:
                sessions[sid]._snapshot = snap
            with self._lock:
                fut = self._pending.pop(req, None)
            if fut is not None and not fut.done():
                if ok:
                    fut.set_result(value)
                else:
                    fut.set_exception(value)
            return
        remote = sessions.get(item[1])
        if remote is None:
            return
        if kind == "rows":
            remote.recorder.append(item[2])
        elif kind == "frame":
            remote.hub.publish(item[2])
        elif kind == "event":
            remote.recorder.event(item[2], item[3], item[4], item[5])
        elif kind == "change":
            self._change(remote, item[2], item[3])
        elif kind == "close":
            self._closer.submit(self._close_recording, remote)
        elif kind == "ended":
            remote._ended_on_host(item[2], item[3])
            self._closer.submit(self._finish, remote)

    def _change(self, remote: RemoteSession, kind: str, data: dict[str, Any]) -> None:
        try:
            remote.on_change(kind, data)
        except Exception:
            log.exception("session %s: change callback failed", remote.id)

    def _close_recording(self, remote: RemoteSession) -> None:
        try:
            if remote.recorder.close() is False and remote.recording_error is None:
                remote.recording_error = "the recording is incomplete"
        except Exception:
            log.exception("session %s: closing the recording failed", remote.id)

    def _finish(self, remote: RemoteSession) -> None:
        if not remote.recorder.closed:  # the host died before it said "close"
            self._close_recording(remote)
        remote.hub.close()
        with self._lock:
            self._sessions.pop(remote.key, None)
        remote._stopped.set()
        self._change(remote, "ended", {"status": remote.status, "reason": remote.end_reason})

    def _host_gone(self, why: str) -> None:
        code = None
        if self.process is not None:
            self.process.join(1.0)
            code = self.process.exitcode
        if code not in (None, 0):
            why = f"the device host process ended unexpectedly (exit code {code})"
        with self._lock:
            self._gone = why
            pending, self._pending = list(self._pending.values()), {}
            left = [r for r in self._sessions.values() if r.alive]
        for fut in pending:
            if not fut.done():
                fut.set_exception(HostGone(why))
        for remote in left:
            log.error("session %s: %s", remote.id, why)
            remote._ended_on_host("failed", why)
            self._closer.submit(self._finish, remote)
