"""Replaying a recorded session as telemetry frames and plot events, at 1x or 4x, on a timer
thread (no viser here: the review view gives it a sink)."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from clinic_ui.session_events import describe
from server.recordings.reader import RecordedEvent, Recording
from server.sessions.frames import FrameBuilder

log = logging.getLogger(__name__)

#: Frames per second of recording time, as a live session publishes them (one per 10 ms
#: chunk): the plots see a replay as they saw the session.
FRAME_RATE_HZ = 100.0
#: How often the player wakes to hand over what has come due (25 updates a second).
TICK_S = 0.04
SPEEDS = (1.0, 4.0)
#: Frames and (device time, label) events handed over at once.
Due = tuple[list[dict[str, Any]], list[tuple[float, str]]]


@dataclass(frozen=True)
class DeviceState:
    """What a frame says besides the channels, as the session's events set it."""

    mode: str = "assist"
    movement_type: str = "both"
    faults: tuple[str, ...] = ()
    calibrating: bool = False
    tuner: bool = False


def _new(change: Any) -> Any:
    # Settings events hold {name: [old, new]}.
    return change[1] if isinstance(change, list | tuple) and len(change) == 2 else change


def states(events: Sequence[RecordedEvent]) -> tuple[np.ndarray, list[DeviceState]]:
    """The device state from each event on: event times (ascending) and the state after
    each, replaying the session loop's rules (an e-stop or fault is standby until resumed;
    a calibration runs from its start to its result)."""
    state = DeviceState()
    run_mode = state.mode
    times: list[float] = []
    out: list[DeviceState] = []
    for e in events:
        d = e.data
        if e.kind == "start":
            settings = d.get("settings") if isinstance(d.get("settings"), dict) else {}
            run_mode = str(settings.get("mode", run_mode))
            state = DeviceState(run_mode, str(settings.get("movement_type",
                                                           state.movement_type)),
                                tuner=bool(d.get("tuner", state.tuner)))
        elif e.kind == "settings":
            changes: dict[str, Any] = {}
            if "mode" in d:
                # Standby keeps the mode to resume to; any other mode becomes it (the loop
                # refuses one during an e-stop or fault, so none is recorded then).
                mode = str(_new(d["mode"]))
                if mode != "standby":
                    run_mode = mode
                changes["mode"] = mode
            if "movement_type" in d:
                changes["movement_type"] = str(_new(d["movement_type"]))
            if "tuner" in d:
                changes["tuner"] = bool(_new(d["tuner"]))
            state = _replace(state, **changes)
        elif e.kind == "estop":
            state = _replace(state, mode="standby")
        elif e.kind == "fault":
            faults = d.get("faults")
            names = tuple(str(f) for f in faults) if isinstance(faults, list) else ("fault",)
            state = _replace(state, mode="standby", faults=names)
        elif e.kind == "resume":
            run_mode = str(d.get("mode", run_mode))
            state = _replace(state, mode=run_mode, faults=())
        elif e.kind == "calibration_start":
            state = _replace(state, calibrating=True)
        elif e.kind in ("calibration", "calibration_failed", "calibration_cancelled"):
            state = _replace(state, calibrating=False)
        elif e.kind == "stop":
            state = _replace(state, mode="standby")
        else:
            continue
        times.append(e.t)
        out.append(state)
    return np.asarray(times, dtype=np.float64), out


def _replace(state: DeviceState, **changes: Any) -> DeviceState:
    return DeviceState(**{**state.__dict__, **changes})


def default_label(e: RecordedEvent) -> str:
    """An event in the words the live plots use."""
    return describe(e.kind, e.data)


@dataclass(eq=False)
class Replay:
    """A recording thinned to the live frame rate, with a position in recording time that
    runs at ``speed`` times the wall clock while playing.

    ``t`` is each kept row's device time; positions are seconds from the first row."""

    session_id: int
    channels: tuple[str, ...]
    rows: np.ndarray  # float32 (frames, channels)
    t: np.ndarray  # float64 device time of each kept row
    events: tuple[RecordedEvent, ...]
    #: What each event's line on the plots says.
    labels: tuple[str, ...] = ()
    state_times: np.ndarray = field(default_factory=lambda: np.empty(0))
    state_list: list[DeviceState] = field(default_factory=list)
    speed: float = 1.0
    position: float = 0.0
    playing: bool = False
    _anchor_wall: float = 0.0
    _anchor_pos: float = 0.0
    _next_frame: int = 0
    _next_event: int = 0

    def __post_init__(self) -> None:
        self._frame = FrameBuilder(self.channels)
        if len(self.labels) != len(self.events):
            self.labels = tuple(default_label(e) for e in self.events)
        if not self.state_list:
            self.state_times, self.state_list = states(self.events)

    @classmethod
    def of(cls, recording: Recording, frame_rate_hz: float = FRAME_RATE_HZ,
           label: Callable[[RecordedEvent], str] = default_label) -> Replay:
        """The rows a live session would have published: every ``rate / frame_rate``-th;
        ``label`` words the events."""
        data = recording.data
        if "t" in recording.channels:
            t = recording.column("t").astype(np.float64)
        else:
            t0 = recording.t0 or 0.0
            t = t0 + np.arange(recording.n_samples, dtype=np.float64) / recording.rate_hz
        step = max(1, round(recording.rate_hz / frame_rate_hz))
        # The last row of each chunk-sized block, as the live loop publishes it.
        keep = np.arange(step - 1, recording.n_samples, step)
        if recording.n_samples and (keep.size == 0 or keep[-1] != recording.n_samples - 1):
            keep = np.append(keep, recording.n_samples - 1)
        events = tuple(recording.events)
        return cls(recording.session_id, recording.channels, np.ascontiguousarray(data[keep]),
                   t[keep], events, tuple(label(e) for e in events))

    # --- time -------------------------------------------------------------------------------

    @property
    def start_t(self) -> float:
        return float(self.t[0]) if self.t.size else 0.0

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if self.t.size else 0.0

    @property
    def finished(self) -> bool:
        return self.position >= self.duration and self._next_frame >= len(self.t)

    def play(self, now: float, speed: float | None = None) -> None:
        if speed is not None:
            self.set_speed(speed, now)
        if self.finished:
            self.rewind()
        self._anchor_wall, self._anchor_pos = now, self.position
        self.playing = True

    def set_speed(self, speed: float, now: float) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be positive, got {speed!r}")
        if self.playing:
            self.position = self._at(now)
            self._anchor_wall, self._anchor_pos = now, self.position
        self.speed = float(speed)

    def pause(self, now: float) -> Due:
        """Stop the clock at ``now``; what had come due until then."""
        if not self.playing:
            return [], []
        due = self.advance(now)
        self.playing = False
        return due

    def rewind(self) -> None:
        """Back to the start, paused (stop)."""
        self.playing = False
        self.position = 0.0
        self._next_frame = self._next_event = 0

    def _at(self, now: float) -> float:
        return min(self.duration, self._anchor_pos + (now - self._anchor_wall) * self.speed)

    # --- what has come due -------------------------------------------------------------------

    def advance(self, now: float) -> Due:
        """The frames and (device time, label) events between the last call and ``now``
        (nothing while paused). Reaching the end pauses the replay there."""
        if not self.playing:
            return [], []
        self.position = self._at(now)
        upto = self.start_t + self.position
        end = int(np.searchsorted(self.t, upto, side="right"))
        frames = [self.frame(i) for i in range(self._next_frame, end)]
        self._next_frame = max(self._next_frame, end)
        events: list[tuple[float, str]] = []
        while self._next_event < len(self.events) and self.events[self._next_event].t <= upto:
            events.append(self._due_event())
        if self.position >= self.duration:
            self.playing = False
            # Events after the last sample (the stop) belong to the end of the replay.
            while self._next_event < len(self.events):
                events.append(self._due_event())
        return frames, events

    def _due_event(self) -> tuple[float, str]:
        k = self._next_event
        self._next_event += 1
        return float(self.events[k].t), self.labels[k]

    def state_at(self, t: float) -> DeviceState:
        k = int(np.searchsorted(self.state_times, t, side="right")) - 1
        return self.state_list[k] if k >= 0 else DeviceState()

    def frame(self, i: int) -> dict[str, Any]:
        """DESIGN.md's telemetry frame of kept row ``i``, as the live session built it."""
        t = float(self.t[i])
        state = self.state_at(t)
        frame = self._frame(self.rows[i], mode=state.mode, movement_type=state.movement_type,
                            faults=state.faults, calibrating=state.calibrating)
        frame["session_id"] = self.session_id
        frame["tuner"] = state.tuner
        frame["replay"] = True
        return frame


class Sink(Protocol):
    """Where a player hands frames and events (the review view's TelemetryView)."""

    def push(self, frames: list[dict[str, Any]]) -> None: ...

    def add_event(self, t: float, label: str) -> None: ...


class Player:
    """Plays a :class:`Replay` into a sink on its own thread, ``TICK_S`` apart; ``on_tick``
    hears the position after each hand-over (for a progress readout)."""

    def __init__(self, replay: Replay, sink: Sink, *,
                 clock: Callable[[], float] = time.monotonic, tick_s: float = TICK_S,
                 on_tick: Callable[[Replay], None] | None = None,
                 lock: threading.RLock | None = None) -> None:
        self.replay = replay
        self.sink = sink
        self.clock = clock
        self.tick_s = tick_s
        self.on_tick = on_tick
        # The view's lock: a click (pause, stop) and a tick never interleave.
        self.lock = lock if lock is not None else threading.RLock()
        self._wake = threading.Event()
        self._closed = False
        self._thread: threading.Thread | None = None

    def play(self, speed: float | None = None) -> None:
        with self.lock:
            self.replay.play(self.clock(), speed)
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, daemon=True,
                                                name=f"replay-{self.replay.session_id}")
                self._thread.start()
            self._wake.set()

    def set_speed(self, speed: float) -> None:
        with self.lock:
            self.replay.set_speed(speed, self.clock())

    def pause(self) -> None:
        with self.lock:
            self._hand_over(self.replay.pause(self.clock()))

    def stop(self) -> None:
        """Back to the start; the caller clears the plots."""
        with self.lock:
            self.replay.rewind()

    def close(self) -> None:
        """Stop for good; returns once no hand-over is under way, so the sink can go."""
        with self.lock:
            self._closed = True
        self._wake.set()

    def tick(self) -> bool:
        """One hand-over; False once the replay is paused, stopped or over."""
        with self.lock:
            if self._closed or not self.replay.playing:
                return False
            self._deliver()
            return self.replay.playing

    def _deliver(self) -> None:
        self._hand_over(self.replay.advance(self.clock()))

    def _hand_over(self, due: Due) -> None:
        frames, events = due
        if frames:
            self.sink.push(frames)
        for t, label in events:
            self.sink.add_event(t, label)
        if self.on_tick is not None:
            self.on_tick(self.replay)

    def _run(self) -> None:
        next_at = self.clock()
        while not self._closed:
            try:
                going = self.tick()
            except Exception:
                log.exception("replaying session %s failed", self.replay.session_id)
                with self.lock:
                    self.replay.playing = False
                going = False
            if not going:
                # Park until played again (or closed).
                self._wake.clear()
                with self.lock:
                    if self.replay.playing or self._closed:
                        continue
                self._wake.wait()
                next_at = self.clock()
                continue
            # Absolute deadlines: a slow hand-over does not slow the replay's clock (the
            # position comes from the clock), only how often the plots hear of it.
            next_at += self.tick_s
            delay = next_at - self.clock()
            if delay > 0:
                self._wake.wait(delay)
                self._wake.clear()
            else:
                next_at = self.clock()
