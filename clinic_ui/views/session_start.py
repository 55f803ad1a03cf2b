"""Starting a device session from the dashboard: which device (the simulator with a task,
scenario and virtual patient, or a live LSL device found on this machine), which profile
version, tuner on or off; the start itself runs off the callback threads."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from fastapi import HTTPException
from pydantic import ValidationError
from sqlalchemy import select

from clinic_ui.context import ClientContext, Refused
from server.profiles.models import ProfileVersion
from server.profiles.service import CheckError
from server.sessions.manager import SessionManager
from server.sessions.schemas import SessionStart

if TYPE_CHECKING:
    from server.devices.lsl import DeviceInfo

log = logging.getLogger(__name__)

SIMULATED = "Simulated MyoPro 2 (virtual patient)"
TASKS = {"vertical curl": "vertical", "horizontal table-top": "horizontal",
         "push against a load": "push"}
SCENARIOS = {"normal (20 %)": "normal", "sensitive (10 %)": "sensitive",
             "resistant (40 %)": "resistant", "the profile's thresholds": None}
#: How long "Find devices" listens for LSL devices (discover blocks this long).
DISCOVER_S = 1.5


@contextmanager
def reporting(ctx: ClientContext, what: str) -> Iterator[None]:
    """Show what went wrong in an action that runs outside ``ctx.action`` (a worker thread,
    or the e-stop, which must never wait for the tab's lock)."""
    try:
        yield
    except Refused as exc:
        ctx.notify("Not allowed", str(exc), error=True)
    except HTTPException as exc:
        ctx.notify(f"Could not {what}", str(exc.detail), error=True)
    except CheckError as exc:
        ctx.notify("The checks found errors", str(exc), error=True)
    except ValidationError as exc:
        ctx.notify("Invalid value", "; ".join(
            e["msg"].removeprefix("Value error, ") for e in exc.errors()), error=True)
    except Exception:
        log.exception("dashboard: could not %s", what)
        ctx.notify(f"Could not {what}", "The action failed; it was logged.", error=True)


def device_label(info: DeviceInfo) -> str:
    channels = f"{len(info.channels)} channels" if info.channels else "channels unreadable"
    return f"LSL · {info.serial} ({info.hostname}, {channels}, {info.rate_hz:g} Hz)"


class StartForm:
    """The "Start a session" folder of the Session tab."""

    def __init__(self, ctx: ClientContext, mgr: SessionManager | None,
                 started: Callable[[int], None]) -> None:
        self.ctx = ctx
        self.mgr = mgr
        self._started = started
        self._devices: dict[str, DeviceInfo] = {}
        self._versions: dict[str, int] = {}
        self.starting = False
        gui = ctx.client.gui
        self.folder = gui.add_folder("Start a session", visible=ctx.viewer.can_edit)
        with self.folder:
            self.device = gui.add_dropdown("Device", (SIMULATED,))
            self.find = gui.add_button("Find devices", icon="radar", color="gray",
                                       hint="look for live devices publishing over LSL on "
                                            f"this machine ({DISCOVER_S:g} s)")
            self.task = gui.add_dropdown("Task", tuple(TASKS), hint="the paper's tasks")
            self.scenario = gui.add_dropdown("Thresholds", tuple(SCENARIOS),
                                             hint="the paper's scenarios set both thresholds")
            self.seed = gui.add_number("Virtual patient", 0, min=0, max=2_147_483_647, step=1,
                                       hint="seed of the simulated wearer (0: the first)")
            self.version = gui.add_dropdown("Profile", ("active version",))
            self.tuner = gui.add_checkbox("Fuzzy tuner on", True,
                                          hint="tune both gains from the start")
            self.start = gui.add_button("Start session", icon="player-play", color="green")
            self.status = gui.add_markdown("")
            self.progress = gui.add_progress_bar(100.0, animated=True, visible=False)
        self.device.on_update(ctx.action(lambda _: self._device_changed()))
        self.find.on_click(ctx.action(lambda _: self._find()))
        self.start.on_click(ctx.action(lambda _: self._start()))

    # --- what to start -----------------------------------------------------------------------

    def load_versions(self, patient_id: int | None, active: int | None) -> None:
        self._versions = {}
        if patient_id is not None:
            with self.ctx.db() as (db, _):
                rows = db.scalars(select(ProfileVersion.version).where(
                    ProfileVersion.patient_id == patient_id)
                    .order_by(ProfileVersion.version.desc())).all()
            for v in rows:
                self._versions[f"version {v}" + (" (active)" if v == active else "")] = v
        options = tuple(self._versions) or ("no profile yet",)
        self.version.options = options
        self.version.value = next((k for k, v in self._versions.items() if v == active),
                                  options[0])
        self.start.disabled = not self._versions

    def _device_changed(self) -> None:
        sim = self.device.value == SIMULATED
        for handle in (self.task, self.scenario, self.seed):
            handle.visible = sim

    def _find(self) -> None:
        self.ctx.require_editor_role()
        self.find.disabled = True
        self.status.content = f"Looking for live devices ({DISCOVER_S:g} s)…"
        threading.Thread(target=self._discover, name="lsl-discover", daemon=True).start()

    def _discover(self) -> None:
        found: list[DeviceInfo] = []
        try:
            with reporting(self.ctx, "look for devices"):
                from server.devices.lsl import discover
                found = discover(DISCOVER_S)
        finally:
            self.find.disabled = False
        self._devices = {device_label(d): d for d in found}
        keep = self.device.value if self.device.value in self._devices else SIMULATED
        self.device.options = (SIMULATED, *self._devices)
        self.device.value = keep
        self._device_changed()
        self.status.content = (f"Found {len(found)} live device{'s' * (len(found) != 1)}: "
                               "pick one under Device." if found else
                               "No live device found on this machine (a device publishes "
                               "an LSL stream of type EXO; see docs/lsl.md).")

    def request(self, patient_id: int) -> SessionStart:
        device: dict[str, Any]
        if self.device.value == SIMULATED:
            device = {"kind": "sim", "task": TASKS[self.task.value],
                      "scenario": SCENARIOS[self.scenario.value],
                      "virtual_patient_seed": int(self.seed.value)}
        else:
            info = self._devices.get(self.device.value)
            if info is None:
                raise Refused("that device is no longer listed: find devices again")
            device = {"kind": "lsl", "serial": info.serial}
        return SessionStart.model_validate({
            "patient_id": patient_id, "profile_version": self._versions.get(self.version.value),
            "device": device, "tuner": bool(self.tuner.value)})

    # --- starting ----------------------------------------------------------------------------

    def _start(self) -> None:
        self.ctx.require_editor_role()
        patient = self.ctx.patient
        if patient is None or self.starting:
            return
        if self.mgr is None:
            raise Refused("this dashboard runs without the API's session manager")
        req = self.request(patient.id)
        self.starting = True
        self.start.disabled = True
        self.progress.visible = True
        what = "the simulated device" if req.device.kind == "sim" else "the live device"
        self.status.content = (f"Starting {what} for {patient.code}… (the first start on a "
                               "new machine compiles the simulator: up to half a minute)")
        # Off the callback pool: a start may compile or wait for an LSL device, and other
        # tabs' clicks share that pool.
        threading.Thread(target=self._start_worker, args=(req,), name="session-start",
                         daemon=True).start()

    def _start_worker(self, req: SessionStart) -> None:
        assert self.mgr is not None
        started: int | None = None
        try:
            with reporting(self.ctx, "start the session"), self.ctx.db() as (db, user):
                self.ctx.require_editor(user)
                started = self.mgr.start(db, user, req, self.ctx.address).id
        finally:
            self.starting = False
            self.start.disabled = not self._versions
            self.progress.visible = False
            self.status.content = "" if started is not None else "Not started."
        if started is not None:
            self._started(started)

    def show(self, visible: bool) -> None:
        self.folder.visible = visible and self.ctx.viewer.can_edit
