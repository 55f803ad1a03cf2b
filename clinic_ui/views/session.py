"""Session control: start and stop a device session for the picked patient, the E-STOP (a
panel that floats over the scene while a session runs), resume after a fault, mode,
movement, thresholds, gains and tuner, guided calibration, markers and "Try on device"; the
live telemetry, plots and inference trace of the session, read from its hub by this tab's
own thread at most ``RATE_HZ`` times a second.

Every action goes through ``server.sessions.service`` (or the manager for start and stop),
as the REST API's do, so each is audited; the plots show the session's recorded events,
whoever made them (this tab, another one, the REST API, the watchdog)."""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import select

from clinic_ui.context import ClientContext, Refused
from clinic_ui.session_events import EventReader, tried_profile
from clinic_ui.telemetry_view import TelemetryView
from clinic_ui.trace_view import TraceView
from clinic_ui.views import Layout
from clinic_ui.views.session_start import StartForm, reporting
from server.patients.schemas import PatientOut
from server.profiles.models import ProfileVersion
from server.sessions import service
from server.sessions.fanout import Subscription
from server.sessions.host import RemoteSession
from server.sessions.manager import SessionManager, session_for
from server.sessions.models import LIVE_STATUSES, DeviceSession
from server.sessions.runtime import Snapshot
from server.sessions.schemas import MarkerIn, SettingsPatch
from server.users.models import User
from sim_device.settings import TuningProfile

log = logging.getLogger(__name__)

#: Most reads of the session's hub per second (each takes every frame since the last).
RATE_HZ = 30.0
STATE_S = 0.1  # the session's state (status, calibration) is re-read this often
EVENTS_S = 0.5  # new events are read from the recording this often
LOOKUP_S = 1.0  # sessions started or ended elsewhere are looked for this often
MODES = ("dual", "bicep", "tricep", "standby")
MOVEMENTS = ("proportional", "constant", "exponential")
PHASES = ("rest", "bicep", "tricep")
PROMPTS = {
    "rest": "**Relax the arm completely** and let it rest: no effort at all.",
    "bicep": "**Bend the elbow as hard as you can**: maximum biceps contraction, hold it.",
    "tricep": "**Straighten the elbow as hard as you can**: maximum triceps contraction, "
              "hold it.",
}
DEVICE_TEXT = {"vertical": "vertical curl", "horizontal": "horizontal table-top",
               "push": "push against a load"}
#: Where the arm stands in the scene: in front of and between the two control surfaces, and
#: the camera a session starts with (the arm large, the surfaces and their points behind).
ARM_POSITION = (0.0, -0.7, 0.78)
CAMERA = ((0.2, -3.3, 1.7), (0.1, 0.0, 0.8))


@dataclass
class _Attached:
    """The live session this tab shows."""

    id: int
    live: RemoteSession
    patient_id: int
    profile_version: int
    description: str
    sub: Subscription
    events: EventReader
    snapshot: Snapshot | None = None
    fault_detail: str = ""
    tried: str = ""
    synced: dict[str, float] = field(default_factory=dict)


def describe_device(kind: str, device: dict[str, Any]) -> str:
    if kind == "sim":
        scenario = device.get("scenario")
        thresholds = f"{scenario} thresholds" if scenario else "the profile's thresholds"
        return (f"simulated MyoPro 2 · {DEVICE_TEXT.get(device.get('task', ''), '')} · "
                f"{thresholds} · virtual patient {device.get('virtual_patient_seed', 0)}")
    return f"live device {device.get('serial', '')} over LSL"


def calibration_progress(cal: dict[str, Any] | None) -> tuple[str, float] | None:
    """(phase, overall fraction 0-1) of a running calibration, None when none runs."""
    if not cal or not cal.get("running"):
        return None
    phase = str(cal.get("phase", "rest"))
    i = PHASES.index(phase) if phase in PHASES else 0
    return phase, min(1.0, (i + float(cal.get("fraction", 0.0))) / len(PHASES))


class SessionView:
    def __init__(self, ctx: ClientContext, layout: Layout) -> None:
        self.ctx = ctx
        self.layout = layout
        app_state = ctx.state.app_state
        self.mgr: SessionManager | None = getattr(app_state, "session_manager", None)
        self._lock = threading.RLock()
        self._attached: _Attached | None = None
        self._patient_id: int | None = None
        self._choice: int | None = None  # a session picked by hand among several
        self._closed = threading.Event()
        self._wake = threading.Event()
        client = ctx.client
        gui = client.gui
        editor = ctx.viewer.can_edit

        with layout.tab("Session"):
            self.summary = gui.add_markdown("Pick a patient to run a device session.")
            self.which = gui.add_dropdown("Live session", ("—",), visible=False)
            self.start_form = StartForm(ctx, self.mgr, self._started)
            self.start_form.show(False)
            self.settings = gui.add_folder("Device settings", visible=False)
            with self.settings:
                self.mode = gui.add_dropdown("Mode", MODES, disabled=not editor)
                self.movement = gui.add_dropdown("Movement", MOVEMENTS, disabled=not editor)
                self.tuner = gui.add_checkbox("Fuzzy tuner on", True, disabled=not editor)
                self.th_b = gui.add_number("Threshold bicep %", 20.0, min=1.0, max=100.0,
                                           step=1.0, disabled=not editor)
                self.th_t = gui.add_number("Threshold tricep %", 20.0, min=1.0, max=100.0,
                                           step=1.0, disabled=not editor)
                self.g_b = gui.add_number("Gain bicep", 10.0, min=0.2, max=20.0, step=0.1,
                                          disabled=not editor)
                self.g_t = gui.add_number("Gain tricep", 10.0, min=0.2, max=20.0, step=0.1,
                                          disabled=not editor)
                self.reason = gui.add_text("Reason", "", disabled=not editor,
                                           hint="why (kept in the audit log)")
                self.apply = gui.add_button("Apply thresholds and gains", icon="check",
                                            visible=editor)
            self.calibration = gui.add_folder("Calibration", visible=False)
            with self.calibration:
                gui.add_markdown("Guided calibration, with the device in standby: 3 s at "
                                 "rest, then 3 s of maximum biceps and 3 s of maximum "
                                 "triceps contraction. Read the prompts to the patient.")
                self.calibrate = gui.add_button("Start calibration", icon="activity",
                                                visible=editor)
                self.cal_prompt = gui.add_markdown("")
                self.cal_bar = gui.add_progress_bar(0.0, visible=False, color="teal")
            self.markers = gui.add_folder("Marker", visible=False)
            with self.markers:
                self.marker_text = gui.add_text("Label", "", disabled=not editor,
                                                hint="e.g. cup lifted")
                self.marker = gui.add_button("Add marker", icon="flag", color="gray",
                                             visible=editor)
            self.stop = gui.add_button("Stop session", icon="player-stop", color="orange",
                                       visible=False)
            if not editor:
                gui.add_markdown("*You can watch a session and press E-STOP; starting and "
                                 "changing one needs a clinician.*")

        # The E-STOP floats over the scene in its own panel, so no scrolling of the control
        # panel ever hides it.
        self.safety = gui.add_panel(visible=False)
        with self.safety.add_tab("Safety", icon="hand-stop"):
            self.estop = gui.add_button("E-STOP", color="red",
                                        hint="stop the device now (standby)")
            # viser's buttons are one size; the button's DOM id is its handle's uuid.
            gui.add_html(f"<style>[id='{self.estop._impl.uuid}']{{height:68px;font-size:28px;"
                         "font-weight:800;letter-spacing:0.08em}</style>")
            self.state = gui.add_markdown("")
            self.resume = gui.add_button("Resume", color="green", icon="player-play",
                                         visible=False)
            self.prompt = gui.add_markdown("", visible=False)
            self.prompt_bar = gui.add_progress_bar(0.0, visible=False, color="teal")
            self.tried_md = gui.add_markdown("", visible=False)
        self.safety.float(x=-14, y=14, width=380, height=225)

        self.live_panel = gui.add_panel(visible=False)
        from clinic_ui.views.tuner import SCENE_X
        with self.live_panel.add_tab("Signals", icon="activity"):
            self.telemetry = TelemetryView(client, window_s=20.0, prefix="/session",
                                           arm_position=ARM_POSITION, arm_scale=2.0)
        with self.live_panel.add_tab("Inference", icon="target"):
            self.trace = TraceView(client, surface_x=SCENE_X, prefix="/session/trace")
        self.live_panel.dock_left()
        self.live_panel.set_width(500)
        self.telemetry.arm.root.visible = False

        with layout.header("Profile"):
            self.try_button = gui.add_button("Try on device (not saved)", icon="test-pipe",
                                             color="violet", visible=False)
            self.try_note = gui.add_markdown("", visible=False)

        self.estop.on_click(self._estop)
        self.resume.on_click(ctx.action(lambda _: self._act("resume")))
        self.stop.on_click(ctx.action(lambda _: self._stop()))
        self.mode.on_update(ctx.action(lambda e: self._change({"mode": e.target.value})))
        self.movement.on_update(ctx.action(
            lambda e: self._change({"movement_type": e.target.value})))
        self.tuner.on_update(ctx.action(lambda e: self._change({"tuner": bool(e.target.value)})))
        self.apply.on_click(ctx.action(lambda _: self._apply_numbers()))
        self.calibrate.on_click(ctx.action(lambda _: self._act("calibrate")))
        self.marker.on_click(ctx.action(lambda _: self._add_marker()))
        self.try_button.on_click(ctx.action(lambda _: self._try_on_device()))
        self.which.on_update(ctx.action(lambda e: self._pick_session(e.target.value)))
        ctx.patient_changed.connect(self._on_patient)
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f"session-ui-{client.client_id}")
        self._thread.start()

    # --- which session -------------------------------------------------------------------------

    def _on_patient(self, patient: PatientOut | None) -> None:
        with self._lock:
            self._patient_id = patient.id if patient is not None else None
            self._choice = None
            self._detach("")
        self.start_form.load_versions(self._patient_id,
                                      patient.active_version if patient else None)
        self._show_idle()
        self._wake.set()

    def _started(self, session_id: int) -> None:
        with self._lock:
            self._choice = session_id
        self._wake.set()

    def _pick_session(self, label: str) -> None:
        with self._lock:
            try:
                self._choice = int(label.split()[1])
            except (IndexError, ValueError):
                return
        self._wake.set()

    def _live_rows(self) -> list[DeviceSession]:
        if self.mgr is None or self._patient_id is None:
            return []
        ids = [s.id for s in self.mgr.all()]
        if not ids:
            return []
        with self.ctx.state.sessions() as db:
            rows = db.scalars(select(DeviceSession).where(
                DeviceSession.id.in_(ids), DeviceSession.patient_id == self._patient_id,
                DeviceSession.status.in_(LIVE_STATUSES)).order_by(DeviceSession.id.desc()))
            out = list(rows)
            db.expunge_all()
        return out

    def _lookup(self) -> None:
        rows = self._live_rows()
        with self._lock:
            att = self._attached
            ids = [r.id for r in rows]
            wanted = self._choice if self._choice in ids else (ids[0] if ids else None)
            if att is not None and (att.id != wanted or not att.live.alive):
                self._detach(f"Session {att.id} has ended." if att.id not in ids else "")
                att = None
            if att is None and wanted is not None:
                row = next(r for r in rows if r.id == wanted)
                self._attach(row)
            self.which.options = tuple(f"session {r.id}" for r in rows) or ("—",)
            if self._attached is not None:
                self.which.value = f"session {self._attached.id}"
            self.which.visible = len(rows) > 1
        if self._attached is None:
            self._show_idle()

    def _attach(self, row: DeviceSession) -> None:
        assert self.mgr is not None
        live = self.mgr.get(row.id)
        if live is None:
            return
        with self.ctx.state.sessions() as db:
            starter = db.get(User, row.started_by)
            spec = db.scalar(select(ProfileVersion.spec).where(
                ProfileVersion.patient_id == row.patient_id,
                ProfileVersion.version == row.profile_version))
        started = f"{row.started_at:%H:%M} UTC by {starter.email if starter else 'someone'}"
        device = describe_device(row.device_kind, json.loads(row.device))
        description = (f"**Session {row.id}** · {device} · profile version "
                       f"{row.profile_version} · started {started}")
        # From the oldest frame the hub still holds: the plots open with seconds of history.
        att = _Attached(row.id, live, row.patient_id, row.profile_version, description,
                        live.hub.subscribe(from_latest=False), EventReader(row.id))
        self._attached = att
        self.telemetry.reset()
        self.trace.reset()
        if spec is not None:
            profile = TuningProfile.model_validate_json(spec)
            self.trace.set_controllers(profile.controllers.f_Ed, profile.controllers.f_Eo,
                                       f"profile version {row.profile_version}")
        self._read_events(att)
        self.telemetry.arm.root.visible = True
        self.ctx.client.camera.position, self.ctx.client.camera.look_at = CAMERA
        self.live_panel.visible = self.safety.visible = True
        self.start_form.show(False)
        for folder in (self.settings, self.calibration, self.markers):
            folder.visible = True
        self.stop.visible = self.ctx.viewer.can_edit
        self.try_button.visible = self.try_note.visible = self.ctx.viewer.can_edit
        self.try_note.content = (f"*Runs the editor's profile on session {row.id} without "
                                 "saving it; save a version to keep it.*")
        self._show_state(att, force=True)

    def _detach(self, message: str) -> None:
        att = self._attached
        if att is None:
            return
        self._attached = None
        att.sub.close()
        self.live_panel.visible = self.safety.visible = False
        self.telemetry.arm.root.visible = False
        self.trace.reset()
        for handle in (self.settings, self.calibration, self.markers, self.stop,
                       self.try_button, self.try_note):
            handle.visible = False
        if message:
            self.ctx.notify("Session ended", message)

    def _show_idle(self) -> None:
        if self._attached is not None:
            return
        patient = self.ctx.patient
        if patient is None:
            self.summary.content = "Pick a patient to run a device session."
            self.start_form.show(False)
        elif patient.active_version is None and not self.start_form.starting:
            self.summary.content = f"{patient.code} has no profile yet: save one first."
            self.start_form.show(False)
        else:
            self.summary.content = (f"No session runs for **{patient.code}**." +
                                    (" Start one below." if self.ctx.viewer.can_edit else ""))
            self.start_form.show(True)

    # --- the tab's own thread ------------------------------------------------------------------

    def _run(self) -> None:
        period = 1.0 / RATE_HZ
        next_lookup = next_state = next_events = 0.0
        tick = time.monotonic()
        while not (self._closed.is_set() or self.ctx.closed):
            began = time.monotonic()
            try:
                if began >= next_lookup or self._wake.is_set():
                    self._wake.clear()
                    self._lookup()
                    next_lookup = began + LOOKUP_S
                with self._lock:
                    att = self._attached
                    if att is not None:
                        self._pump(att)
                        if began >= next_events:
                            self._read_events(att)
                            next_events = began + EVENTS_S
                        if began >= next_state:
                            self._show_state(att)
                            next_state = began + STATE_S
            except Exception:  # a bad frame or a closed client must not end the thread
                log.exception("session view: update failed")
            # An even schedule (a late wake-up shortens the next wait), never a burst: after
            # a stall of more than a period the schedule starts afresh.
            tick += period if self._attached is not None else LOOKUP_S
            now = time.monotonic()
            if tick < now - period:
                tick = now
            if tick > now and self._wake.wait(tick - now):
                tick = time.monotonic()  # woken (a patient picked, a start): act now

    def _pump(self, att: _Attached) -> None:
        items = att.sub.take()
        if not items:
            return
        frames = [p.frame for p in items]
        self.telemetry.push(frames)
        self.trace.push(frames)

    def _read_events(self, att: _Attached) -> None:
        with self.ctx.state.sessions() as db:
            events = att.events.read(db)
            tried = tried_profile(db, att.id) if any(
                e.kind == "controllers" for e in events) else None
        for e in events:
            self.telemetry.add_event(e.t, e.label)
            if e.kind == "fault":
                att.fault_detail = str(e.data.get("detail") or "")
        if tried is not None:
            profile, who, at = tried
            att.tried = f"an **unsaved** profile tried by {who} at {at} UTC"
            self.trace.set_controllers(profile.controllers.f_Ed, profile.controllers.f_Eo,
                                       att.tried)
            self.tried_md.content = f"Tuning with {att.tried} (not a saved version)."
            self.tried_md.visible = True

    def _show_state(self, att: _Attached, force: bool = False) -> None:
        snap = att.live.snapshot()
        if snap is att.snapshot and not force:
            return
        att.snapshot = snap
        editor = self.ctx.viewer.can_edit
        with self.ctx.client.atomic():
            if snap.status == "standby":
                reason = snap.standby_reason
                if reason == "estop":
                    text = "■ **STANDBY — E-STOP.** The device holds still."
                elif reason == "fault":
                    detail = f" ({att.fault_detail})" if att.fault_detail else ""
                    text = (f"■ **STANDBY — FAULT:** {', '.join(snap.faults) or 'fault'}"
                            f"{detail}. The device holds still.")
                else:
                    text = "■ **Standby** (mode set to standby)."
                if reason in ("estop", "fault"):
                    text += (" Resume when it is safe." if editor else
                             " A clinician can resume.")
            elif snap.status == "running":
                text = (f"● **Running** · {snap.mode} · {snap.movement_type} · tuner "
                        f"{'on' if snap.tuner_enabled else 'off'}")
            else:
                text = f"**{snap.status}**"
            if snap.recording_error:
                text += f"  \n⚠ Recording: {snap.recording_error}"
            self.state.content = text
            self.resume.visible = editor and snap.standby_reason in ("estop", "fault")
            timing = snap.timing
            self.summary.content = (
                f"{att.description}  \n{text}  \nDevice loop: {int(timing.get('chunks', 0))} "
                f"chunks, {int(timing.get('late', 0))} late")
            self._show_calibration(snap.calibration)
            self._sync_settings(att, snap)

    def _show_calibration(self, cal: dict[str, Any] | None) -> None:
        progress = calibration_progress(cal)
        if progress is not None:
            phase, fraction = progress
            step = PHASES.index(phase) + 1 if phase in PHASES else 1
            prompt = f"Calibrating, step {step} of 3: {PROMPTS.get(phase, phase)}"
            for md, bar in ((self.cal_prompt, self.cal_bar), (self.prompt, self.prompt_bar)):
                md.content = prompt
                md.visible = True
                bar.value = round(100.0 * fraction, 1)
                bar.visible = True
            self.calibrate.disabled = True
            return
        self.calibrate.disabled = False
        self.prompt.visible = self.prompt_bar.visible = self.cal_bar.visible = False
        if cal and cal.get("done"):
            r = cal.get("result") or {}
            self.cal_prompt.content = (
                "Calibration done: maximum envelopes bicep "
                f"{r.get('env_max_b', float('nan')):.4g}, tricep "
                f"{r.get('env_max_t', float('nan')):.4g}; intention threshold "
                f"{r.get('theta_i', float('nan')):.3g}.")
        elif cal and cal.get("cancelled"):
            self.cal_prompt.content = "Calibration cancelled (stopped or e-stopped)."
        elif cal and cal.get("error"):
            self.cal_prompt.content = f"Calibration failed: {cal['error']}"
        else:
            self.cal_prompt.content = ""

    def _sync_settings(self, att: _Attached, snap: Snapshot) -> None:
        """Show the session's settings in the inputs (the server's own writes are ignored by
        the callbacks); numbers only when the session's value changed, so typing is not
        overwritten, and the tuned gains only while the tuner is off."""
        self.mode.value = snap.mode
        self.movement.value = snap.movement_type
        self.tuner.value = snap.tuner_enabled
        self.tuner.disabled = not (self.ctx.viewer.can_edit and snap.tuner_available)
        values = {"threshold_bicep": snap.threshold_bicep,
                  "threshold_tricep": snap.threshold_tricep,
                  "gain_bicep": snap.gain_bicep, "gain_tricep": snap.gain_tricep}
        inputs = self._numbers()
        for name, value in values.items():
            if name.startswith("gain") and snap.tuner_enabled and name in att.synced:
                continue
            if att.synced.get(name) != value:
                att.synced[name] = value
                inputs[name].value = round(value, 2)

    def _numbers(self) -> dict[str, Any]:
        return {"threshold_bicep": self.th_b, "threshold_tricep": self.th_t,
                "gain_bicep": self.g_b, "gain_tricep": self.g_t}

    # --- actions ---------------------------------------------------------------------------------

    def _session(self) -> _Attached:
        att = self._attached
        if att is None or self.mgr is None:
            raise Refused("no session runs for this patient")
        return att

    def _estop(self, event: Any) -> None:
        """Not through ``ctx.action``: an e-stop must not wait behind this tab's other
        actions for its lock. Any user who sees the session may press it, as in the API."""
        if getattr(event, "client", None) is None or self.ctx.closed:
            return
        if self.ctx.state.logins.touch(self.ctx.viewer.sid) is None:
            return
        with reporting(self.ctx, "e-stop"):
            att = self._session()
            assert self.mgr is not None
            with self.ctx.db() as (db, user):
                service.estop(db, self.mgr, session_for(db, user, att.id), user,
                              self.ctx.address)
            self._show_state(att, force=True)

    def _act(self, action: str) -> None:
        att = self._session()
        assert self.mgr is not None
        with self.ctx.db() as (db, user):
            self.ctx.require_editor(user)
            row = session_for(db, user, att.id)
            if action == "resume":
                service.resume(db, self.mgr, row, user, self.ctx.address)
            elif action == "calibrate":
                service.calibrate(db, self.mgr, row, user, self.ctx.address)
        self._show_state(att, force=True)

    def _change(self, changes: dict[str, Any], reason: str = "") -> None:
        att = self._session()
        assert self.mgr is not None
        self.ctx.require_editor_role()
        patch = SettingsPatch.model_validate({**changes, "reason": reason})
        with self.ctx.db() as (db, user):
            self.ctx.require_editor(user)
            service.change_settings(db, self.mgr, session_for(db, user, att.id), user,
                                    patch.changes(), patch.reason, self.ctx.address)
        self._show_state(att, force=True)

    def _apply_numbers(self) -> None:
        att = self._session()
        changes = {name: float(handle.value) for name, handle in self._numbers().items()
                   if float(handle.value) != round(att.synced.get(name, float("nan")), 2)}
        if not changes:
            self.ctx.notify("Nothing to apply", "The thresholds and gains are as shown.")
            return
        self._change(changes, self.reason.value.strip())
        for name in changes:
            att.synced.pop(name, None)  # show what the session now has
        self.reason.value = ""

    def _add_marker(self) -> None:
        att = self._session()
        assert self.mgr is not None
        marker = MarkerIn.model_validate({"label": self.marker_text.value})
        with self.ctx.db() as (db, user):
            self.ctx.require_editor(user)
            service.add_marker(self.mgr, session_for(db, user, att.id), user, marker.label,
                               marker.note)
        self.marker_text.value = ""
        self._wake.set()

    def _stop(self) -> None:
        att = self._session()
        assert self.mgr is not None
        with self.ctx.db() as (db, user):
            self.ctx.require_editor(user)
            self.mgr.stop(db, session_for(db, user, att.id), user, self.ctx.address)
        with self._lock:
            self._detach("")
        self.ctx.notify("Session stopped", f"Session {att.id} is stopped; its recording is "
                                           "kept.")
        self._wake.set()

    def _try_on_device(self) -> None:
        from clinic_ui.views.tuner import TunerView

        att = self._session()
        assert self.mgr is not None
        self.ctx.require_editor_role()
        tuner = self.layout.view(TunerView)
        draft = tuner.draft if tuner is not None else None
        if draft is None or draft.patient_id != att.patient_id:
            raise Refused("load this patient's profile into the editor first")
        profile = draft.for_trial()
        note = draft.trial_note()
        with self.ctx.db() as (db, user):
            self.ctx.require_editor(user)
            service.try_profile(db, self.mgr, session_for(db, user, att.id), user, profile,
                                self.ctx.address)
        self.ctx.notify("Trying on the device — not saved",
                        f"Session {att.id} now tunes with {note}. Nothing is saved: use "
                        "Save as new version to keep it.")
        self._wake.set()

    def close(self) -> None:
        self._closed.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        with self._lock:
            att = self._attached
            self._attached = None
        if att is not None:
            att.sub.close()
