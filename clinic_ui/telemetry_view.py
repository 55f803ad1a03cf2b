"""Telemetry in one browser tab: the 3D arm, a text readout and uPlot plots over a sliding
window, fed telemetry frames (DESIGN.md "Telemetry frame") in batches.

The caller decides the pace: a live session's reader calls ``push`` at most ~30 times a
second with every frame since its last call (``Subscription.take``); a replay calls it with
the frames of each tick. Each ``push`` moves the arm and the readout to the newest frame; the
plots, which carry the whole window (most of the bytes sent), are redrawn at most
``plot_refresh_hz`` times a second. ``push`` keeps one plot point per 1/``plot_hz`` of device
time, so a producer publishing as fast as it can costs the dashboard a dictionary lookup per
surplus frame and nothing more."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

from clinic_ui.arm import ArmModel

BICEP, TRICEP, DELTA, INTENT, ANGLE, TARGET, EVENT = (
    "#d6304e", "#2f6fd6", "#7b4fb8", "#2e9e5b", "#3a4250", "#50a0e6", "#8a8f98")
#: Numeric frame fields the plots keep (one row per kept point), plus the two derived
#: envelope thresholds.
FIELDS = ("t", "env_b", "env_t", "effort_b", "effort_t", "delta_e", "threshold_b",
          "threshold_t", "i_h", "gain_b", "gain_t", "pressure_b_v", "pressure_t_v",
          "theta_deg", "theta_target_deg", "env_threshold_b", "env_threshold_t")
_COL = {name: i for i, name in enumerate(FIELDS)}
_FRAME_FIELDS = FIELDS[:-2]
#: Where the event lines' ends go: above the line (1 = top of the plot) and below the plot
#: (clipped away), so the path joining one event's line to the next is never drawn.
_EVENT_TOP, _EVENT_BELOW = 1.0, -1.0


@dataclass(frozen=True)
class Series:
    field: str
    label: str
    color: str
    dashed: bool = False


@dataclass(frozen=True)
class PlotSpec:
    title: str
    series: tuple[Series, ...]
    y_range: tuple[float, float] | None  # None: fitted to the data (the envelopes)


PLOTS = (
    PlotSpec("sEMG envelopes · dashed: where the effort reaches its threshold", (
        Series("env_b", "bicep", BICEP), Series("env_t", "tricep", TRICEP),
        Series("env_threshold_b", "bicep threshold", BICEP, True),
        Series("env_threshold_t", "tricep threshold", TRICEP, True)), None),
    PlotSpec("Efforts and ΔE (%)", (
        Series("effort_b", "E bicep", BICEP), Series("effort_t", "E tricep", TRICEP),
        Series("delta_e", "ΔE", DELTA, True), Series("threshold_b", "threshold b", BICEP, True),
        Series("threshold_t", "threshold t", TRICEP, True)), (0.0, 100.0)),
    PlotSpec("Intention I_h", (Series("i_h", "I_h", INTENT),), (0.0, 1.0)),
    PlotSpec("Gains", (Series("gain_b", "G bicep", BICEP), Series("gain_t", "G tricep", TRICEP)),
             (0.0, 20.0)),
    PlotSpec("Pad pressures (V)", (Series("pressure_b_v", "flexion pad", BICEP),
                                   Series("pressure_t_v", "extension pad", TRICEP)), (0.0, 3.0)),
    PlotSpec("Elbow angle (°)", (Series("theta_deg", "elbow", ANGLE),
                                 Series("theta_target_deg", "intended", TARGET, True)),
             (-5.0, 135.0)),
)


def _number(frame: Mapping[str, Any], key: str) -> float:
    value = frame.get(key)
    if isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    return math.nan


class _Ring:
    """The kept points, oldest first, in a preallocated array (amortised O(1) appends)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._data = np.full((len(FIELDS), 2 * capacity), np.nan)
        self._start = 0
        self._end = 0

    def __len__(self) -> int:
        return self._end - self._start

    def clear(self) -> None:
        self._start = self._end = 0

    def append(self, row: Sequence[float]) -> None:
        if self._end == self._data.shape[1]:
            keep = self.capacity - 1
            self._data[:, :keep] = self._data[:, self._end - keep:self._end]
            self._start, self._end = 0, keep
        self._data[:, self._end] = row
        self._end += 1
        if len(self) > self.capacity:
            self._start += 1

    def view(self, since: float) -> np.ndarray:
        """The points with t >= ``since`` (a view: copy before keeping it)."""
        data = self._data[:, self._start:self._end]
        first = int(np.searchsorted(data[0], since, side="left"))
        return data[:, first:]


def _nice_ceiling(v: float) -> float:
    """The smallest of 1, 2, 2.5, 5 times a power of ten that is >= v (> 0)."""
    exp = 10.0 ** math.floor(math.log10(v))
    return next(m * exp for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * exp >= v * (1 - 1e-12))


def _readout(frame: Mapping[str, Any], fighting: bool) -> str:
    def fmt(key: str, spec: str, unit: str = "") -> str:
        v = _number(frame, key)
        return f"{v:{spec}}{unit}" if math.isfinite(v) else "—"

    target = _number(frame, "theta_target_deg")
    intended = f" (intended {target:.0f}°)" if math.isfinite(target) else ""
    status = str(frame.get("status") or "—")
    fight = " · **⚠ fighting**" if fighting else ""
    return (f"**t {fmt('t', '.2f', ' s')}** · elbow **{fmt('theta_deg', '.1f', '°')}**"
            f"{intended} · *{status}*{fight}  \n"
            f"G bicep {fmt('gain_b', '.2f')} · G tricep {fmt('gain_t', '.2f')} · "
            f"I_h {fmt('i_h', '.2f')} · ΔE {fmt('delta_e', '.0f', ' %')}")


class TelemetryView:
    """Plots, readout and arm for telemetry frames, in ``client``'s current GUI container
    (the plots and readout) and scene (the arm under ``prefix``)."""

    def __init__(self, client: viser.ClientHandle, *, window_s: float = 20.0,
                 plot_hz: float = 20.0, plot_refresh_hz: float = 20.0,
                 prefix: str = "/telemetry",
                 arm_position: tuple[float, float, float] = (0.0, -0.45, 0.55),
                 arm_scale: float = 1.6, plot_height: int = 118) -> None:
        if not (1.0 <= window_s <= 120.0 and math.isfinite(window_s)):
            raise ValueError(f"window_s must be within 1-120 s, got {window_s!r}")
        if not (1.0 <= plot_hz <= 200.0):
            raise ValueError(f"plot_hz must be within 1-200, got {plot_hz!r}")
        if not (1.0 <= plot_refresh_hz <= 60.0):
            raise ValueError(f"plot_refresh_hz must be within 1-60, got {plot_refresh_hz!r}")
        self.client = client
        self.window_s = float(window_s)
        self._dt = 1.0 / plot_hz
        self._plot_period = 1.0 / plot_refresh_hz
        self._plots_drawn = -math.inf
        self._lock = threading.Lock()
        self._ring = _Ring(math.ceil(window_s * plot_hz) + 2)
        self._next_t = -math.inf
        self._last_t: float | None = None
        self._env_th = [math.nan, math.nan]
        self._events: list[tuple[float, str]] = []
        self._dirty_plots = True
        self._dirty_events = False
        self._env_top: float | None = None
        self.latest: dict[str, Any] | None = None
        #: How many frames came in and how many times the tab was redrawn (for benchmarks).
        self.frames_in = 0
        self.renders = 0
        self._plot_height = plot_height
        gui = client.gui
        # A borderless box holds the view's GUI, so a plot can be rebuilt in its place from
        # the reader's thread (viser's container context is per thread).
        self.box = gui.add_folder(None)
        with self.box:
            self.readout = gui.add_markdown("*Waiting for telemetry…*")
            self.plots: list[viser.GuiUplotHandle] = [self._make_plot(spec, spec.y_range)
                                                      for spec in PLOTS]
            self.events_md = gui.add_markdown("", visible=False)
        self.arm = ArmModel(client.scene, f"{prefix}/arm", position=arm_position,
                            scale=arm_scale)

    def _make_plot(self, spec: PlotSpec, y_range: tuple[float, float] | None,
                   order: float | None = None,
                   data: tuple[np.ndarray, ...] | None = None) -> viser.GuiUplotHandle:
        series: list[dict[str, Any]] = [{"label": "s (0 = now)"}]
        for s in spec.series:
            series.append({"label": s.label, "stroke": s.color, "width": 1.5,
                           "points": {"show": False},
                           **({"dash": [5, 4]} if s.dashed else {})})
        series.append({"label": "events", "stroke": EVENT, "width": 1.0, "dash": [2, 3],
                       "scale": "ev", "points": {"show": False}})
        if data is None:
            nan2 = np.full(2, np.nan)
            data = (np.array([-self.window_s, 0.0]), *(nan2 for _ in spec.series), nan2)
        # Time runs from -window to 0 (now) on a fixed axis: viser's uPlot keeps a fixed x
        # range across data pushes, whereas an axis following absolute time goes by its
        # zoom bookkeeping, which drifts off the data whenever the chart is hidden a while.
        return self.client.gui.add_uplot(
            data, tuple(series),  # type: ignore[arg-type]
            title=spec.title, scales={"x": {"time": False, "range": [-self.window_s, 0.0]},
                                      "y": {"range": list(y_range or (0.0, 1.0))},
                                      "ev": {"range": [0.0, 1.0]}},
            axes=({"size": 30}, {"size": 46}), legend={"live": False},
            padding=(10, 16, 0, 0),  # room for the top tick label under the title
            height=self._plot_height, order=order)

    # --- feeding -----------------------------------------------------------------------------

    def push(self, frames: Sequence[Mapping[str, Any]]) -> None:
        """Take ``frames`` (in time order) and redraw once (the plots if their refresh is
        due)."""
        if not frames:
            return
        with self._lock:
            for frame in frames:
                self._ingest(frame)
            self.frames_in += len(frames)
            self._render()

    def refresh(self) -> None:
        """Redraw now, plots included (e.g. when a replay pauses)."""
        with self._lock:
            self._render(force=True)

    def add_event(self, t: float, label: str) -> None:
        """An event (setting change, e-stop, marker, ...) at device time ``t``: a line on
        every plot and a line in the list under them."""
        if not math.isfinite(t):
            return
        with self._lock:
            self._events.append((float(t), str(label)))
            self._events.sort(key=lambda e: e[0])
            del self._events[:-200]
            self._dirty_plots = self._dirty_events = True
            if self.latest is not None:
                self._render(force=True)

    def reset(self) -> None:
        """Forget every frame and event (a new session, a replay from the start)."""
        with self._lock:
            self._ring.clear()
            self._next_t = -math.inf
            self._last_t = None
            self._env_th = [math.nan, math.nan]
            self._env_top = None
            self._events.clear()
            self.latest = None
            self.readout.content = "*Waiting for telemetry…*"
            self.events_md.content = ""
            self.events_md.visible = False
            empty = np.array([-self.window_s, 0.0])
            nan2 = np.full(2, np.nan)
            for plot in self.plots:
                plot.data = (empty, *(nan2 for _ in plot.data[1:]))

    def remove(self) -> None:
        with self._lock:
            self.box.remove()
            self.arm.remove()

    # --- internals ---------------------------------------------------------------------------

    def _ingest(self, frame: Mapping[str, Any]) -> None:
        t = frame.get("t")
        if not isinstance(t, int | float) or not math.isfinite(t):
            return
        t = float(t)
        if self._last_t is not None and t < self._last_t - 1e-9:
            # Time went backwards: another session, or a replay started over.
            self._ring.clear()
            self._next_t = -math.inf
        self._last_t = t
        self.latest = frame  # type: ignore[assignment]
        if t < self._next_t - 1e-6:
            return  # between two plot points: only the arm and the readout show it
        self._next_t = self._next_t + self._dt if t - self._next_t < self._dt else t + self._dt
        row = [_number(frame, k) for k in _FRAME_FIELDS]
        for i, m in enumerate("bt"):
            env, effort = row[_COL[f"env_{m}"]], row[_COL[f"effort_{m}"]]
            threshold = row[_COL[f"threshold_{m}"]]
            # E = 100 (G/10) env / env_max is linear in env until it clips: the envelope at
            # which E reaches the threshold is env * threshold / E (it falls as the gain rises).
            if 0.05 < effort < 99.95 and math.isfinite(env * threshold):
                self._env_th[i] = env * threshold / effort
        row += self._env_th
        self._ring.append(row)
        self._dirty_plots = True

    def _render(self, force: bool = False) -> None:
        frame = self.latest
        if frame is None:
            return
        now = time.monotonic()
        with self.client.atomic():
            self.arm.update(frame)
            self.readout.content = _readout(frame, self.arm.fighting)
            if self._dirty_plots and self._last_t is not None and (
                    force or now - self._plots_drawn >= self._plot_period * 0.9):
                self._plots_drawn = now
                self._draw_plots(self._last_t)
            if self._dirty_events:
                self._draw_events()
        self.renders += 1

    def _draw_plots(self, now: float) -> None:
        since = now - self.window_s
        data = self._ring.view(since)
        if data.shape[1] == 0 or data[_COL["t"], 0] > since + self._dt:
            # Pad to a full window so the time axis keeps its scale from the first second.
            pad = np.full((data.shape[0], 1), np.nan)
            pad[_COL["t"], 0] = since
            data = np.hstack([pad, data])
        # Each event is three points at its time (below the plot, top, below again): a
        # vertical line, and the path on to the next event runs below the plot, unseen.
        times = [t for t, _ in self._events if since <= t <= now]
        events = np.full(data.shape[1], np.nan)
        if times:
            at = np.searchsorted(data[_COL["t"]], np.repeat(times, 3))
            filler = np.full((data.shape[0], len(at)), np.nan)
            filler[_COL["t"]] = np.repeat(times, 3)
            data = np.insert(data, at, filler, axis=1)
            events = np.insert(events, at, np.tile([_EVENT_BELOW, _EVENT_TOP, _EVENT_BELOW],
                                                   len(times)))
        self._fit_envelopes(data)
        # float32 on the wire: half the bytes of every redraw (the plots are most of what a
        # tab receives) and far more precision than a plot's pixels show.
        x = (data[_COL["t"]] - now).astype(np.float32)
        data, events = data.astype(np.float32), events.astype(np.float32)
        for plot, spec in zip(self.plots, PLOTS, strict=True):
            plot.data = (x, *(data[_COL[s.field]] for s in spec.series), events)
        self._dirty_plots = False

    def _fit_envelopes(self, data: np.ndarray) -> None:
        """The envelope plot's y range: fixed (uPlot's autoscaling does not survive the NaN
        gaps, and a steady axis is calmer), raised at once when a value would leave it,
        lowered when the window's values stay under a quarter of it."""
        values = data[[_COL["env_b"], _COL["env_t"]]]
        finite = values[np.isfinite(values)]
        if finite.size == 0:
            return
        peak = float(finite.max())
        if peak <= 0.0:
            return
        if self._env_top is None or peak > self._env_top or (
                peak < self._env_top / 4 and len(self._ring) >= self._ring.capacity - 2):
            top = _nice_ceiling(peak * 1.15)
            if top != self._env_top:
                self._env_top = top
                # A new chart, not new scales: viser's uPlot keeps its x zoom across data
                # pushes, and a chart rebuilt for changed scales comes back zoomed wrongly.
                old = self.plots[0]
                with self.box:
                    self.plots[0] = self._make_plot(PLOTS[0], (0.0, top), order=old.order,
                                                    data=old.data)
                old.remove()

    def _draw_events(self) -> None:
        recent = self._events[-6:]
        self.events_md.content = "**Events** (dotted lines on the plots)  \n" + "  \n".join(
            f"{t:8.2f} s · {label}" for t, label in reversed(recent))
        self.events_md.visible = bool(recent)
        self._dirty_events = False
