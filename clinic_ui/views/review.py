"""The Review tab: a patient's past device sessions, a recording replayed through the 3D arm
and the live plots at 1x or 4x, and the recording as CSV or EDF+ to download."""

from __future__ import annotations

import json
import logging
import threading
import time
from datetime import datetime

from sqlalchemy import select

from clinic_ui.context import ClientContext, Refused
from clinic_ui.replay import Player, Replay, default_label
from clinic_ui.telemetry_view import TelemetryView
from clinic_ui.views import Layout
from server.patients import service as patients
from server.recordings.export import export_edf, export_filename, iter_csv
from server.recordings.reader import RecordedEvent, Recording, RecordingCorrupt, read_recording
from server.sessions.models import DeviceSession
from server.users.models import User

log = logging.getLogger(__name__)
NONE = "—"
#: Sessions listed at once (newest first).
LISTED = 100
SPEEDS = {"1x": 1.0, "4x": 4.0}
#: Where the replayed arm stands: where the live session's arm does (a replay shows a past
#: session as the session showed it); that one is hidden while no session runs.
ARM_POSITION = (0.0, -0.55, 0.62)
#: The position readout changes at most this often (s of wall time).
READOUT_S = 0.2


def _when(at: datetime | None) -> str:
    return "—" if at is None else f"{at:%Y-%m-%d %H:%M:%S} UTC"


def _device(row: DeviceSession) -> str:
    try:
        d = json.loads(row.device)
    except ValueError:
        return row.device_kind
    if d.get("kind") == "sim":
        scenario = d.get("scenario") or "the profile's thresholds"
        return (f"simulated: {d.get('task', '?')} task, {scenario}, virtual patient "
                f"{d.get('virtual_patient_seed', 0)}")
    if d.get("kind") == "lsl":
        return f"live device {d.get('serial', '?')} (LSL)"
    return row.device_kind


class ReviewView:
    def __init__(self, ctx: ClientContext, layout: Layout) -> None:
        self.ctx = ctx
        gui = ctx.client.gui
        self.listed: dict[str, int] = {}
        self.replay: Replay | None = None
        self.player: Player | None = None
        self.telemetry: TelemetryView | None = None
        self._shown_at = 0.0
        self._readout_lock = threading.Lock()
        with layout.tab("Review"):
            self.intro = gui.add_markdown("Pick a patient above.")
            self.session = gui.add_dropdown("Recorded session", (NONE,))
            self.refresh = gui.add_button("Refresh the list", icon="refresh", color="gray")
            self.details = gui.add_markdown("")
            with gui.add_folder("Replay"):
                # Enabled from the start: viser 1.1.1 draws a button group's later
                # "disabled" changes only on its next rebuild; a click without a session
                # is refused.
                self.play = gui.add_button_group("Play at", tuple(SPEEDS))
                self.pause = gui.add_button("Pause", icon="player-pause", disabled=True)
                self.stop = gui.add_button("Stop", icon="player-stop", disabled=True,
                                           color="gray")
                self.position = gui.add_markdown("")
                self.replay_folder = gui.add_folder(None)
            with gui.add_folder("Export the recording", expand_by_default=False):
                self.csv = gui.add_button("Download CSV", icon="file-spreadsheet",
                                          disabled=True)
                self.edf = gui.add_button("Download EDF+", icon="file-download",
                                          disabled=True)
        self.session.on_update(ctx.action(lambda _: self._select()))
        self.refresh.on_click(ctx.action(lambda _: self._list()))
        self.play.on_click(ctx.action(lambda e: self._play(SPEEDS[e.target.value])))
        self.pause.on_click(ctx.action(lambda _: self._pause()))
        self.stop.on_click(ctx.action(lambda _: self._stop()))
        self.csv.on_click(ctx.action(lambda _: self._download("csv")))
        self.edf.on_click(ctx.action(lambda _: self._download("edf")))
        ctx.patient_changed.connect(lambda _: self._list())

    # --- the list ----------------------------------------------------------------------------

    def _list(self) -> None:
        patient = self.ctx.patient
        keep = self.listed.get(self.session.value)
        self.listed = {}
        if patient is not None:
            with self.ctx.db() as (db, user):
                patients.get_visible(db, user, patient.id)
                rows = db.scalars(select(DeviceSession)
                                  .where(DeviceSession.patient_id == patient.id)
                                  .order_by(DeviceSession.id.desc()).limit(LISTED)).all()
            for r in rows:
                seconds = (r.ended_at - r.started_at).total_seconds() if r.ended_at else None
                length = f" · {seconds:.0f} s" if seconds is not None else ""
                label = (f"#{r.id} · {r.status} · {r.started_at:%Y-%m-%d %H:%M}{length} · "
                         f"{r.device_kind}")
                self.listed[label] = r.id
        labels = tuple(self.listed) or (NONE,)
        self.session.options = labels
        by_id = {v: k for k, v in self.listed.items()}
        self.session.value = by_id.get(keep, labels[0]) if keep is not None else labels[0]
        if patient is None:
            self.intro.content = "Pick a patient above."
        elif not self.listed:
            self.intro.content = f"{patient.code} has no device sessions yet."
        else:
            self.intro.content = (f"Device sessions of **{patient.code}**, newest first: "
                                  "replay one through the arm and the plots, or export it.")
        self._select()

    def _row(self) -> tuple[DeviceSession, str] | None:
        """The picked session of the current patient and who started it."""
        patient, sid = self.ctx.patient, self.listed.get(self.session.value)
        if patient is None or sid is None:
            return None
        with self.ctx.db() as (db, user):
            patients.get_visible(db, user, patient.id)
            row = db.get(DeviceSession, sid)
            if row is None or row.patient_id != patient.id:
                return None
            starter = db.get(User, row.started_by) if row.started_by else None
            db.expunge(row)
        return row, starter.email if starter is not None else "system"

    def _select(self) -> None:
        picked = self._row()
        if self.replay is not None and (picked is None or
                                        picked[0].id != self.replay.session_id):
            self._unload()
        self.csv.disabled = self.edf.disabled = picked is None
        if picked is None:
            self.details.content = ""
            self.position.content = ""
            return
        row, starter = picked
        length = ("" if row.ended_at is None else
                  f" ({(row.ended_at - row.started_at).total_seconds():.1f} s)")
        self.details.content = "  \n".join([
            f"**Session #{row.id}** · {row.status}",
            f"Device: {_device(row)}",
            f"Profile version {row.profile_version} · tuner "
            f"{'on' if row.tuner else 'off'} at the start · started by {starter}",
            f"Start: {_when(row.started_at)}",
            f"End: {_when(row.ended_at)}{length}",
            f"End reason: {row.end_reason or '—'}",
        ])
        if self.replay is None:
            self.position.content = "*Press 1x or 4x to replay the recording.*"

    # --- reading a recording -----------------------------------------------------------------

    def _recording(self) -> tuple[Recording, dict[int, str]]:
        picked = self._row()
        if picked is None:
            raise Refused("pick a session first")
        row = picked[0]
        with self.ctx.db() as (db, _):
            try:
                # Like the API's export: a recording with holes is still worth reading.
                recording = read_recording(db, row.id, allow_gaps=True)
            except RecordingCorrupt as exc:
                raise Refused(f"the recording of session {row.id} is damaged: {exc}") \
                    from None
            ids = {e.user_id for e in recording.events if e.user_id is not None}
            emails = {u.id: u.email for u in db.scalars(select(User).where(User.id.in_(ids)))}
        if recording.n_samples == 0:
            raise Refused(f"session {row.id} has no recorded second yet")
        return recording, emails

    # --- replay ------------------------------------------------------------------------------

    def _load(self) -> Player:
        recording, emails = self._recording()

        def label(e: RecordedEvent) -> str:
            text = default_label(e)
            who = emails.get(e.user_id) if e.user_id is not None else None
            return f"{text} · {who}" if who else text

        self.replay = Replay.of(recording, label=label)
        if self.telemetry is None:
            with self.replay_folder:
                self.telemetry = TelemetryView(self.ctx.client, prefix="/review",
                                               arm_position=ARM_POSITION)
        else:
            self.telemetry.reset()
        self.player = Player(self.replay, self.telemetry, on_tick=self._show_position)
        return self.player

    def _play(self, speed: float) -> None:
        player = self.player
        if player is None:
            player = self._load()
        elif player.replay.playing:
            player.set_speed(speed)
            self._show_position(player.replay, force=True)
            return
        if player.replay.finished or player.replay.position == 0.0:
            # From the start: the plots begin empty, like the session did.
            player.stop()
            assert self.telemetry is not None
            self.telemetry.reset()
        player.play(speed)
        self.pause.disabled = self.stop.disabled = False
        self._show_position(player.replay, force=True)

    def _pause(self) -> None:
        if self.player is not None:
            self.player.pause()
            self._show_position(self.player.replay, force=True)

    def _stop(self) -> None:
        if self.player is not None:
            self.player.pause()
            self.player.stop()
            if self.telemetry is not None:
                self.telemetry.reset()
            self._show_position(self.player.replay, force=True)

    def _show_position(self, replay: Replay, force: bool = False) -> None:
        """The replay's place (called by the player's thread after each hand-over)."""
        now = time.monotonic()  # the player's clock
        with self._readout_lock:
            if not force and replay.playing and now - self._shown_at < READOUT_S:
                return
            self._shown_at = now
        state = ("playing" if replay.playing else "finished" if replay.finished else
                 "stopped" if replay.position == 0.0 else "paused")
        self.position.content = (f"Replay of session #{replay.session_id}: "
                                 f"**{replay.position:.1f} s** of {replay.duration:.1f} s · "
                                 f"{replay.speed:g}x · {state}")
        if not replay.playing:
            self.pause.disabled = True
            self.stop.disabled = replay.position == 0.0 and not replay.finished

    def _unload(self) -> None:
        if self.player is not None:
            self.player.close()
        self.player = None
        self.replay = None
        if self.telemetry is not None:
            # Another session's (or patient's) data must not linger in the plots or scene.
            self.telemetry.remove()
            self.telemetry = None
        self.pause.disabled = self.stop.disabled = True
        self.position.content = ""

    # --- export ------------------------------------------------------------------------------

    def _download(self, kind: str) -> None:
        recording, _ = self._recording()
        if kind == "csv":
            content = "".join(iter_csv(recording)).encode("utf-8")
        else:
            try:
                content = export_edf(recording)
            except ValueError as exc:
                raise Refused(f"cannot write EDF+: {exc}") from None
        self.ctx.client.send_file_download(export_filename(recording, kind), content,
                                           save_immediately=True)

    def close(self) -> None:
        if self.player is not None:
            self.player.close()
        self.player = None
        self.replay = None
