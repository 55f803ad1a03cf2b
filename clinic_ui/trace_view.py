"""The inference trace in one browser tab: a bar per rule of f_Ed and f_Eo at the live
operating point, and that point moving on each controller's control surface in the scene."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import viser

from clinic_ui.surfaces import scene_point
from clinic_ui.trace import (
    ControllerTrace,
    Latch,
    OperatingPoint,
    operating_point,
    rule_label,
    trace_both,
)
from core_fuzzy.engine import Controller, compile_spec
from core_fuzzy.spec import ControllerSpec

NAMES = ("f_Ed", "f_Eo")
POINT = (25, 25, 30)


def _color(consequent: float) -> str:
    # The surfaces' colours: blue lowers the gain, red raises it.
    return "red" if consequent > 1e-9 else "blue" if consequent < -1e-9 else "gray"


class _Bars:
    """One controller's folder: its summary line and a labelled bar per rule."""

    def __init__(self, gui: viser.GuiApi, folder: viser.GuiFolderHandle,
                 spec: ControllerSpec) -> None:
        self.handles: list[Any] = []
        self.labels: list[viser.GuiMarkdownHandle] = []
        self.bars: list[viser.GuiProgressBarHandle] = []
        self.texts = [rule_label(r) for r in spec.rules]
        self.shown: list[int] = []
        with folder:
            self.summary = gui.add_markdown("")
            self.handles.append(self.summary)
            for text in self.texts:
                label = gui.add_markdown(f"{text} · 0 %")
                bar = gui.add_progress_bar(0.0, color="gray")
                self.labels.append(label)
                self.bars.append(bar)
                self.handles += [label, bar]
                self.shown.append(0)

    def show(self, t: ControllerTrace, summary: str) -> None:
        self.summary.content = summary
        for i, rule in enumerate(t.bars[:len(self.bars)]):
            pct = round(100.0 * min(max(rule.share, 0.0), 1.0))
            self.bars[i].value = float(pct)
            self.bars[i].color = _color(rule.consequent)
            if pct != self.shown[i]:
                self.labels[i].content = f"{self.texts[i]} · **{pct} %**"
                self.shown[i] = pct

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()


class TraceView:
    """Built in ``client``'s current GUI container; the points go under ``prefix`` in the
    scene, over the surfaces drawn at ``surface_x`` (x offset per controller)."""

    def __init__(self, client: viser.ClientHandle, *, surface_x: Mapping[str, float],
                 prefix: str = "/trace", rate_hz: float = 10.0) -> None:
        self.client = client
        self.surface_x = dict(surface_x)
        self.prefix = prefix
        self._period = 1.0 / rate_hz
        self._lock = threading.Lock()
        self._latch = Latch()
        self._controllers: dict[str, Controller] = {}
        self._specs: dict[str, ControllerSpec] = {}
        self._bars: dict[str, _Bars] = {}
        self._last_render = -math.inf
        self._latest: Mapping[str, Any] | None = None
        self.point: OperatingPoint | None = None
        self.traces: tuple[ControllerTrace, ControllerTrace] | None = None
        gui = client.gui
        self.intro = gui.add_markdown(
            "Why the gains change: each period the tuner evaluates **f_Ed** at (I_h, G_d) "
            "for the dominant muscle's gain and **f_Eo** at (I_h, ΔE) for the other's. "
            "A bar is a rule's share of the result (red raises the gain, blue lowers it).")
        self.source = gui.add_markdown("")
        self.point_md = gui.add_markdown("*Waiting for telemetry…*")
        self.folders = {n: gui.add_folder(t) for n, t in (
            ("f_Ed", "f_Ed · dominant gain"), ("f_Eo", "f_Eo · opposing gain"))}
        scene = client.scene
        self._points = {n: scene.add_icosphere(f"{prefix}/{n}/point", 0.028, POINT,
                                               visible=False, cast_shadow=False,
                                               receive_shadow=False) for n in NAMES}
        self._stems = {n: scene.add_line_segments(
            f"{prefix}/{n}/stem", np.zeros((1, 2, 3), np.float32), POINT, thickness=0.004,
            visible=False) for n in NAMES}

    def set_controllers(self, f_ed: ControllerSpec, f_eo: ControllerSpec, source: str) -> None:
        """The controllers the session tunes with (its profile version, or a tried draft)."""
        with self._lock:
            self._specs = {"f_Ed": f_ed, "f_Eo": f_eo}
            self._controllers = {"f_Ed": compile_spec(f_ed), "f_Eo": compile_spec(f_eo)}
            for bars in self._bars.values():
                bars.remove()
            self._bars = {n: _Bars(self.client.gui, self.folders[n], self._specs[n])
                          for n in NAMES}
            self.source.content = f"Controllers: {source}"
            self._last_render = -math.inf

    def push(self, frames: Sequence[Mapping[str, Any]]) -> None:
        """Follow the latch through every frame; redraw at most ``rate_hz`` times a second,
        at the newest frame."""
        if not frames:
            return
        with self._lock:
            for frame in frames:
                self._latch.update(frame)
            self._latest = frames[-1]
            now = time.monotonic()
            if now - self._last_render < self._period or not self._controllers:
                return
            self._last_render = now
            self._render(self._latest)

    def reset(self) -> None:
        with self._lock:
            self._latch.reset()
            self._latest = None
            self.point = None
            self.traces = None
            self.point_md.content = "*Waiting for telemetry…*"
            for n in NAMES:
                self._points[n].visible = self._stems[n].visible = False

    def remove(self) -> None:
        with self._lock:
            for bars in self._bars.values():
                bars.remove()
            for handle in (self.intro, self.source, self.point_md, *self.folders.values()):
                handle.remove()
            for n in NAMES:
                self._points[n].remove()
                self._stems[n].remove()

    def _render(self, frame: Mapping[str, Any]) -> None:
        point = operating_point(frame, self._latch.muscle)
        if point is None:
            self.point_md.content = ("*The tuner's inputs are missing or not finite in this "
                                     "frame: the gains stay as they are.*")
            return
        ed, eo = trace_both(self._controllers["f_Ed"], self._controllers["f_Eo"], point)
        self.point, self.traces = point, (ed, eo)
        o = "tricep" if point.dominant == "bicep" else "bicep"
        why = ("the device last moved its way" if point.latched else
               "no threshold crossed yet: the larger effort")
        with self.client.atomic():
            self.point_md.content = (
                f"Dominant muscle **{point.dominant}** ({why}); I_h **{point.i_h:.2f}**, "
                f"G_d **{point.gain_dominant:.2f}**, ΔE = E_d − E_o **{point.delta_e:+.0f} %**")
            self._bars["f_Ed"].show(ed, f"δ **{ed.output:+.2f}** for the {point.dominant} gain "
                                        f"({point.gain_dominant:.2f}) per period"
                                    + ("" if ed.fired else " · *no rule fires*"))
            self._bars["f_Eo"].show(eo, f"δ **{eo.output:+.2f}** for the {o} gain "
                                        f"({point.gain_opposing:.2f}) per period"
                                    + ("" if eo.fired else " · *no rule fires*"))
            for name, t, x2 in (("f_Ed", ed, point.gain_dominant), ("f_Eo", eo, point.delta_e)):
                u, v, w = scene_point(self._specs[name], point.i_h, x2, t.output)
                pos = (self.surface_x.get(name, 0.0) + u, v, w)
                self._points[name].position = pos
                self._stems[name].points = np.array([[[pos[0], pos[1], 0.0], pos]], np.float32)
                self._points[name].visible = self._stems[name].visible = True
