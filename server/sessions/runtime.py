"""One live session: the real-time device loop, its tuner, watchdog, recorder and telemetry.

The loop runs on its own thread in chunks of ``CHUNK_S`` against absolute deadlines. Every
change from outside (settings, e-stop, resume, markers, calibration, stop) is a command
queued to the loop and applied at the start of the next chunk, so the device is only ever
touched by its own thread and an e-stop reaches standby within one chunk. Nothing on the loop
waits for the database or a subscriber: the recorder and the persistence callback hand off to
their own threads, the hub never blocks."""

from __future__ import annotations

import bisect
import contextlib
import logging
import math
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from core_fuzzy.tuner import GAIN_MAX, GAIN_MIN, GainTuner
from server.devices.base import Device, DeviceLost
from server.sessions.fanout import TelemetryHub
from server.sessions.frames import FrameBuilder
from server.sessions.watchdog import Watchdog, WatchdogLimits

log = logging.getLogger(__name__)

CHUNK_S = 0.010
#: Lateness beyond which a chunk counts as late (the issue's deadline).
LATE_S = 0.005
#: Behind by more than this (a stalled process, a calibration), the loop starts afresh from
#: now instead of bursting to catch up.
RESYNC_S = 0.200
#: Late chunks remembered with their time, so a benchmark can ask which fell in its window
#: and whether the sessions were late together (a process-wide stall) or each on its own.
LATE_EVENTS = 256
#: Upper edges (ms) of the lateness histogram of every chunk; the last bucket is above 200.
LATENESS_EDGES_MS = (1.0, 2.0, 3.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0)


def _realtime(priority: int) -> bool:
    """Put the calling thread (Linux: the scheduler sees each thread) under SCHED_RR at
    ``priority``, when allowed; True if it is. A loop that sleeps 97 % of its period then
    wakes on time even when other processes keep both cores busy; the kernel's real-time
    throttling still leaves them 5 % of every second."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
    except (OSError, PermissionError):
        return False  # not permitted (no CAP_SYS_NICE): the loop runs at normal priority
    return True


class Recorder(Protocol):
    def append(self, rows: np.ndarray) -> None: ...
    def flush(self, timeout: float | None = 30.0) -> bool: ...
    def event(self, kind: str, t: float, data: dict[str, Any],
              user_id: int | None = None) -> None: ...
    def close(self) -> object: ...


class SessionError(Exception):
    """A command that cannot be applied in the session's present state (HTTP 409)."""


class Cancelled(Exception):
    """The session was stopped or e-stopped while a calibration ran."""


@dataclass
class Timing:
    chunks: int = 0
    late: int = 0
    resyncs: int = 0
    max_late_ms: float = 0.0
    busy_s: float = 0.0  # time spent working (not sleeping) on the loop
    #: (time.monotonic() at the chunk's start, lateness in ms) of recent late chunks and
    #: resyncs; CLOCK_MONOTONIC is the machine's, so other processes can place them in time
    recent_late: deque[tuple[float, float]] = field(
        default_factory=lambda: deque(maxlen=LATE_EVENTS))
    #: chunks per lateness bucket (LATENESS_EDGES_MS): differenced, a window's distribution
    histogram: list[int] = field(default_factory=lambda: [0] * (len(LATENESS_EDGES_MS) + 1))

    def record(self, began: float, late_s: float) -> None:
        """Count one chunk that started ``late_s`` after its deadline."""
        late_ms = late_s * 1e3
        self.chunks += 1
        self.max_late_ms = max(self.max_late_ms, late_ms)
        self.histogram[bisect.bisect_left(LATENESS_EDGES_MS, late_ms)] += 1
        if late_s > LATE_S:
            self.recent_late.append((began, late_ms))


@dataclass
class Snapshot:
    """What the API reports about a live session (copied on the loop thread)."""

    status: str
    mode: str
    movement_type: str
    gain_bicep: float
    gain_tricep: float
    threshold_bicep: float
    threshold_tricep: float
    tuner_enabled: bool
    tuner_available: bool
    standby_reason: str | None
    faults: list[str]
    calibration: dict[str, Any] | None
    t: float
    timing: dict[str, Any]
    recording_error: str | None


@dataclass
class _Command:
    apply: Callable[[], Any]
    future: Future[Any] = field(default_factory=Future)


ChangeCallback = Callable[[str, dict[str, Any]], None]

#: The commands a session takes from outside, by name (``LiveSession.op``).
OPS = frozenset({"estop", "resume", "update", "use_controllers", "marker", "calibrate"})


def recording_error(error: str | None, stats: Any) -> str | None:
    """The recording's error, until the writer has written everything it held back while
    the database was away (then nothing is missing and the error is over)."""
    if error is not None and stats is not None and \
            getattr(stats, "failing", True) is False and not stats.fatal and \
            stats.chunks_dropped == 0 and stats.events_dropped == 0 and \
            stats.pending_chunks == 0 and stats.pending_events == 0:
        return None
    return error


def recording_timing(stats: Any) -> dict[str, Any]:
    """The recording's cost and losses as a session's timing reports them."""
    if stats is None:
        return {}
    return {"recording_cpu_s": round(stats.writer_cpu_s, 6),
            "recording_dropped_samples": stats.samples_dropped}


class LiveSession:
    """The device loop of one session and everything it drives."""

    def __init__(self, session_id: int, device: Device, *, recorder: Recorder,
                 hub: TelemetryHub | None = None, tuner: GainTuner | None = None,
                 tuner_enabled: bool = False, tuner_period_s: float = 0.1,
                 thresholds: tuple[float, float] = (20.0, 20.0),
                 gains: tuple[float, float] = (10.0, 10.0),
                 ranges: Mapping[str, tuple[float, float]] | None = None,
                 watchdog: WatchdogLimits | None = None,
                 on_change: ChangeCallback | None = None, rt_priority: int = 0) -> None:
        self.id = session_id
        self.device = device
        self.recorder = recorder
        self.hub = hub if hub is not None else TelemetryHub()
        self._tuner = tuner
        self._tuner_enabled = bool(tuner_enabled and tuner is not None)
        self._tuner_every = max(1, round(tuner_period_s * device.rate_hz))
        self._since_tune = 0
        self._thresholds = thresholds
        self._gains = (min(max(gains[0], GAIN_MIN), GAIN_MAX),
                       min(max(gains[1], GAIN_MIN), GAIN_MAX))
        self._watchdog = Watchdog(device.channels, device.rate_hz, ranges, watchdog)
        self._frame = FrameBuilder(device.channels)
        self._on_change = on_change or (lambda kind, data: None)
        self._commands: queue.SimpleQueue[_Command] = queue.SimpleQueue()
        self._stopping = threading.Event()
        self._stopped = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"session-{session_id}",
                                        daemon=True)
        self._idx = {name: i for i, name in enumerate(device.channels)}
        self._run_mode = device.mode if device.mode != "standby" else "dual"
        self._standby_reason: str | None = "settings" if device.mode == "standby" else None
        self._faults: list[str] = []
        self._calibration: dict[str, Any] | None = None
        self._last_row: np.ndarray | None = None
        self._t = 0.0
        self.timing = Timing()
        self._late_seen = (0, 0)
        self._late_list: list[list[float]] = []
        self.rt_priority = rt_priority
        self.realtime = False
        #: set when the recording lost data or cannot be written (the session runs on)
        self.recording_error: str | None = None
        self.end_reason = ""
        self.status = "running"
        self._snapshot = self._make_snapshot()

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        self.device.set_gains(*self._gains)
        if self._tuner is not None:
            self._tuner.set_gains(*self._gains)
        self._thread.start()

    def stop(self, reason: str = "stopped", timeout: float = 5.0) -> None:
        """End the loop (the device is left in standby) and close the recording."""
        if not self.end_reason:
            self.end_reason = reason
        self._stopping.set()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    @property
    def thread(self) -> threading.Thread:
        """The device loop's thread (it sets its own priority: see ``rt_priority``)."""
        return self._thread

    def snapshot(self) -> Snapshot:
        return self._snapshot

    # --- commands (any thread) -----------------------------------------------------------------

    def call(self, fn: Callable[[], Any], timeout: float = 2.0) -> Any:
        """Run ``fn`` on the loop thread at the start of the next chunk; its result or error."""
        if self._stopped.is_set() or self._stopping.is_set():
            raise SessionError(f"session {self.id} has ended")
        cmd = _Command(fn)
        self._commands.put(cmd)
        try:
            return cmd.future.result(timeout)
        except TimeoutError:
            raise SessionError(f"session {self.id} did not answer within {timeout} s") from None

    def submit(self, fn: Callable[[], Any]) -> Future[Any]:
        cmd = _Command(fn)
        self._commands.put(cmd)
        return cmd.future

    def op(self, name: str, **kwargs: Any) -> Future[Any]:
        """Queue the command ``name`` (one of ``OPS``) for the next chunk without waiting."""
        if name not in OPS:
            raise SessionError(f"no session command {name!r}")
        if self._stopped.is_set() or self._stopping.is_set():
            fut: Future[Any] = Future()
            fut.set_exception(SessionError(f"session {self.id} has ended"))
            return fut
        return self.submit(getattr(self, f"_op_{name}")(**kwargs))

    def estop(self, user_id: int | None) -> None:
        self.call(self._op_estop(user_id))

    def resume(self, user_id: int | None) -> str:
        return self.call(self._op_resume(user_id))

    def update(self, changes: dict[str, Any], user_id: int | None) -> dict[str, Any]:
        """Apply validated setting changes; returns {name: [old, new]} of what changed."""
        return self.call(self._op_update(changes, user_id))

    def use_controllers(self, f_ed: Any, f_eo: Any, settings: Any,
                        user_id: int | None) -> None:
        """Tune with other controllers and tuner settings from the next period on (the
        gains carry over)."""
        self.call(self._op_use_controllers(f_ed, f_eo, settings, user_id))

    def marker(self, label: str, note: str, user_id: int | None) -> float:
        return self.call(self._op_marker(label, note, user_id))

    def calibrate(self, user_id: int | None) -> None:
        """Start a calibration on the loop (progress in snapshots and frames)."""
        self.call(self._op_calibrate(user_id))

    # --- what each command does on the loop thread ---------------------------------------------

    def _op_estop(self, user_id: int | None) -> Callable[[], None]:
        def apply() -> None:
            self._enter_standby("estop")
            self._event("estop", {}, user_id)
        return apply

    def _op_resume(self, user_id: int | None) -> Callable[[], str]:
        def apply() -> str:
            if self._standby_reason is None:
                raise SessionError("the session is not in standby")
            if self._calibration is not None and self._calibration.get("running"):
                raise SessionError("a calibration is running")
            old = {"standby_reason": self._standby_reason, "faults": list(self._faults)}
            self._faults = []
            self._watchdog.reset(time.monotonic())
            self._standby_reason = None
            self._set_device_mode(self._run_mode)
            self._event("resume", {"mode": self._run_mode, "was": old}, user_id)
            return self._run_mode
        return apply

    def _op_update(self, changes: dict[str, Any],
                   user_id: int | None) -> Callable[[], dict[str, Any]]:
        def apply() -> dict[str, Any]:
            diff: dict[str, Any] = {}
            if "mode" in changes:
                mode = changes["mode"]
                if mode != "standby" and self._standby_reason in ("estop", "fault"):
                    cause = "an e-stop" if self._standby_reason == "estop" else "a fault"
                    raise SessionError(f"the session is in standby after {cause}: resume "
                                       f"it first")
            gains = (changes.get("gain_bicep", self._gains[0]),
                     changes.get("gain_tricep", self._gains[1]))
            if gains != self._gains:
                diff["gains"] = [list(self._gains), list(gains)]
                self._apply_gains(gains)
            th = (changes.get("threshold_bicep", self._thresholds[0]),
                  changes.get("threshold_tricep", self._thresholds[1]))
            if th != self._thresholds:
                self.device.set_thresholds(*th)
                diff["thresholds"] = [list(self._thresholds), list(th)]
                self._thresholds = th
            if "movement_type" in changes and changes["movement_type"] != \
                    self.device.movement_type:
                diff["movement_type"] = [self.device.movement_type, changes["movement_type"]]
                self.device.set_movement_type(changes["movement_type"])
            if "mode" in changes:
                mode = changes["mode"]
                current = "standby" if self._standby_reason else self._run_mode
                if mode != current:
                    diff["mode"] = [current, mode]
                if mode == "standby":
                    if self._standby_reason is None:
                        self._enter_standby("settings")
                else:
                    self._run_mode = mode
                    self._standby_reason = None
                    self._set_device_mode(mode)
            if "tuner" in changes and bool(changes["tuner"]) != self._tuner_enabled:
                if changes["tuner"] and self._tuner is None:
                    raise SessionError("this session has no tuner (its profile's tuner is "
                                       "off)")
                diff["tuner"] = [self._tuner_enabled, bool(changes["tuner"])]
                self._tuner_enabled = bool(changes["tuner"])
                if self._tuner_enabled and self._tuner is not None:
                    self._tuner.set_gains(*self._gains)
                    self._since_tune = 0
            if diff:
                self._event("settings", diff, user_id)
            return diff
        return apply

    def _op_use_controllers(self, f_ed: Any, f_eo: Any, settings: Any,
                            user_id: int | None) -> Callable[[], None]:
        def apply() -> None:
            self._tuner = GainTuner(f_ed, f_eo, settings, gain_bicep=self._gains[0],
                                    gain_tricep=self._gains[1])
            self._tuner_every = max(1, round(settings.period_s * self.device.rate_hz))
            self._since_tune = 0
            self._event("controllers", {"period_s": settings.period_s,
                                        "enabled": self._tuner_enabled}, user_id)
        return apply

    def _op_marker(self, label: str, note: str, user_id: int | None) -> Callable[[], float]:
        def apply() -> float:
            self._event("marker", {"label": label, "note": note}, user_id)
            return self._t
        return apply

    def _op_calibrate(self, user_id: int | None) -> Callable[[], None]:
        def apply() -> None:
            if self._calibration is not None and self._calibration.get("running"):
                raise SessionError("a calibration is already running")
            self._calibration = {"running": True, "phase": "rest", "fraction": 0.0,
                                 "user_id": user_id}
        return apply

    # --- the loop ------------------------------------------------------------------------------

    def _run(self) -> None:
        n = max(1, round(CHUNK_S * self.device.rate_hz))
        self.realtime = _realtime(self.rt_priority)
        deadline = time.monotonic()
        try:
            self._set_device_mode("standby" if self._standby_reason else self._run_mode)
            while not self._stopping.is_set():
                deadline += CHUNK_S
                delay = deadline - time.monotonic()
                if delay > 0:
                    self._stopping.wait(delay)
                    if self._stopping.is_set():
                        break
                began = time.monotonic()
                late = began - deadline
                if late > RESYNC_S:
                    self.timing.resyncs += 1
                    deadline = began
                elif late > LATE_S:
                    self.timing.late += 1
                self.timing.record(began, late)
                self._chunk(n)
                if self._calibration is not None and self._calibration.get("running"):
                    self._run_calibration()
                    deadline = time.monotonic()
                self.timing.busy_s += time.monotonic() - began
        except Exception as exc:  # the loop itself failed: end this session, not the server
            log.exception("session %s: device loop failed", self.id)
            self.end_reason = f"device loop failed: {exc}"
            self.status = "failed"
        finally:
            self._finish()

    def _chunk(self, n: int) -> None:
        self._drain_commands()
        now = time.monotonic()
        try:
            rows = self.device.read(n)
        except DeviceLost as exc:
            rows = np.empty((0, len(self.device.channels)))
            self._fault(["device_lost"], str(exc))
        except Exception as exc:  # a device error is a fault of this session only
            log.warning("session %s: device read failed: %s", self.id, exc)
            rows = np.empty((0, len(self.device.channels)))
            self._fault([f"device_error:{type(exc).__name__}"], str(exc))
        else:
            if rows.shape[0] and "t" in self._idx:
                t = float(rows[-1, self._idx["t"]])  # events of this chunk carry its time
                self._t = t if math.isfinite(t) else self._t
            faults = self._watchdog.check(rows, now)
            if faults:
                self._fault(faults, "")
        if rows.shape[0]:
            self.recorder.append(rows)
            self._last_row = rows[-1]
            self._tune(rows.shape[0])
        self._publish()
        self._snapshot = self._make_snapshot()

    def _tune(self, k: int) -> None:
        if not (self._tuner_enabled and self._tuner is not None and
                self._standby_reason is None and self._last_row is not None):
            self._since_tune = 0
            return
        self._since_tune += k
        if self._since_tune < self._tuner_every:
            return
        self._since_tune = 0
        row = self._last_row
        try:
            i_h, e_b, e_t = (float(row[self._idx[c]]) for c in ("i_h", "effort_b", "effort_t"))
        except KeyError:
            return  # a device without these channels cannot be tuned (checked at start)
        if not all(map(math.isfinite, (i_h, e_b, e_t))):
            return
        step = self._tuner.step(i_h, e_b, e_t, self.device.latched)
        self._apply_gains((step.gain_bicep, step.gain_tricep), sync_tuner=False)

    def _apply_gains(self, gains: tuple[float, float], sync_tuner: bool = True) -> None:
        b = min(max(float(gains[0]), GAIN_MIN), GAIN_MAX)
        t = min(max(float(gains[1]), GAIN_MIN), GAIN_MAX)
        self.device.set_gains(b, t)
        self._gains = (b, t)
        if sync_tuner and self._tuner is not None:
            self._tuner.set_gains(b, t)

    def _publish(self, calibration: dict[str, Any] | None = None) -> None:
        if self._last_row is None:
            return
        frame = self._frame(self._last_row, mode=self._device_mode(),
                            movement_type=self.device.movement_type, faults=self._faults,
                            calibrating=calibration is not None)
        frame["session_id"] = self.id
        frame["tuner"] = self._tuner_enabled
        frame["wall_time"] = time.time()
        if calibration is not None:
            frame["calibration"] = calibration
        self.hub.publish(frame)

    def _drain_commands(self) -> None:
        while True:
            try:
                cmd = self._commands.get_nowait()
            except queue.Empty:
                return
            if not cmd.future.set_running_or_notify_cancel():
                continue
            try:
                result = cmd.apply()
            except Exception as exc:
                cmd.future.set_exception(exc)
            else:
                # the caller reads the state its command made as soon as it returns
                self._snapshot = self._make_snapshot()
                cmd.future.set_result(result)

    def _run_calibration(self) -> None:
        assert self._calibration is not None
        user_id = self._calibration.get("user_id")
        mode_before = self._device_mode()
        self._event("calibration_start", {}, user_id)

        def progress(phase: str, fraction: float) -> None:
            self._drain_commands()  # an e-stop or stop lands here while calibrating
            if self._stopping.is_set() or self._standby_reason in ("estop", "fault"):
                raise Cancelled
            self._calibration = {"running": True, "phase": phase, "fraction": fraction,
                                 "user_id": user_id}
            self._publish({"phase": phase, "fraction": round(fraction, 3)})
            self._snapshot = self._make_snapshot()

        try:
            result = self.device.calibrate(progress)
        except Cancelled:
            self._calibration = {"running": False, "cancelled": True}
            self._event("calibration_cancelled", {}, user_id)
        except Exception as exc:
            self._calibration = {"running": False, "error": str(exc)}
            self._event("calibration_failed", {"error": str(exc)}, user_id)
        else:
            values = {"env_max_b": result.env_max_b, "env_max_t": result.env_max_t,
                      "theta_i": result.theta_i, "width_i": result.width_i}
            self._calibration = {"running": False, "done": True, "result": values}
            self._event("calibration", values, user_id)
        if self._standby_reason is None:
            self._set_device_mode(mode_before)
        self._watchdog.reset(time.monotonic())
        self._snapshot = self._make_snapshot()

    # --- state ---------------------------------------------------------------------------------

    def _device_mode(self) -> str:
        return "standby" if self._standby_reason else self._run_mode

    def _set_device_mode(self, mode: str) -> None:
        with contextlib.suppress(DeviceLost):  # the watchdog reports it on the next read
            self.device.set_mode(mode)

    def _enter_standby(self, reason: str) -> None:
        # An e-stop or a fault outranks a clinician's standby; it then needs an explicit resume.
        if self._standby_reason is None or reason in ("estop", "fault"):
            self._standby_reason = reason if self._standby_reason != "estop" else "estop"
        self._set_device_mode("standby")
        self._snapshot = self._make_snapshot()

    def _fault(self, faults: list[str], detail: str) -> None:
        new = [f for f in faults if f not in self._faults]
        if not new:
            return
        self._faults = sorted(set(self._faults) | set(faults))
        self._enter_standby("fault")
        data = {"faults": new, "detail": detail}
        self._event("fault", data, None)

    def _event(self, kind: str, data: dict[str, Any], user_id: int | None) -> None:
        self.recorder.event(kind, self._t, data, user_id)
        try:
            self._on_change(kind, {**data, "t": self._t, "user_id": user_id})
        except Exception:
            log.exception("session %s: change callback failed", self.id)

    def _make_snapshot(self) -> Snapshot:
        stats = getattr(self.recorder, "stats", None)  # a RecordingWriter's WriterStats
        if callable(stats):
            stats = None
        status = self.status if self.status in ("stopped", "failed") else (
            "standby" if self._standby_reason else "running")
        return Snapshot(
            status=status, mode=self._device_mode(), movement_type=self.device.movement_type,
            gain_bicep=self._gains[0], gain_tricep=self._gains[1],
            threshold_bicep=self._thresholds[0], threshold_tricep=self._thresholds[1],
            tuner_enabled=self._tuner_enabled, tuner_available=self._tuner is not None,
            standby_reason=self._standby_reason, faults=list(self._faults),
            calibration=None if self._calibration is None else {
                k: v for k, v in self._calibration.items() if k != "user_id"},
            t=self._t,
            timing=self._timing(stats), recording_error=self._recording_error(stats))

    def _recording_error(self, stats: Any) -> str | None:
        self.recording_error = recording_error(self.recording_error, stats)
        return self.recording_error

    def _timing(self, stats: Any) -> dict[str, Any]:
        t = self.timing
        # Rebuilt every chunk, so the late list is copied only when it has grown.
        if self._late_seen != (t.late, t.resyncs):
            self._late_seen = (t.late, t.resyncs)
            self._late_list = [[round(m, 6), round(ms, 3)] for m, ms in t.recent_late]
        out: dict[str, Any] = {
            "realtime": self.realtime, "loop_tid": self._thread.native_id,
            "chunks": t.chunks, "late": t.late,
            "resyncs": t.resyncs, "max_late_ms": round(t.max_late_ms, 3),
            "loop_busy_s": round(t.busy_s, 6), "recent_late": self._late_list,
            "lateness_edges_ms": list(LATENESS_EDGES_MS), "lateness_hist": list(t.histogram),
            **recording_timing(stats)}
        return out

    def _finish(self) -> None:
        self._set_device_mode("standby")
        if self.status != "failed":
            self.status = "stopped"
        self._drain_commands_as_ended()
        try:
            self.recorder.event("stop", self._t, {"reason": self.end_reason}, None)
            if self.recorder.close() is False and self.recording_error is None:
                self.recording_error = "the recording is incomplete"
        except Exception:
            log.exception("session %s: closing the recording failed", self.id)
        try:
            self.device.close()
        except Exception:
            log.exception("session %s: closing the device failed", self.id)
        self.hub.close()
        self._snapshot = self._make_snapshot()
        self._stopped.set()
        try:
            self._on_change("ended", {"status": self.status, "reason": self.end_reason,
                                      "t": self._t})
        except Exception:
            log.exception("session %s: change callback failed", self.id)

    def _drain_commands_as_ended(self) -> None:
        while True:
            try:
                cmd = self._commands.get_nowait()
            except queue.Empty:
                return
            if cmd.future.set_running_or_notify_cancel():
                cmd.future.set_exception(SessionError(f"session {self.id} has ended"))

    def wait_stopped(self, timeout: float | None = None) -> bool:
        return self._stopped.wait(timeout)
