"""One verified tab's dashboard: who is logged in, the patient picker, the views' tabs."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import TypeVar

from viser import GuiFolderHandle, GuiTabGroupHandle, GuiTabHandle

from clinic_ui.context import ClientContext
from clinic_ui.logins import LOGGED_OUT
from clinic_ui.views import View, ViewFactory
from server.patients import service as patients
from server.patients.schemas import PatientOut

log = logging.getLogger(__name__)
CHOOSE = "— choose a patient —"
#: At most this many patients are listed at once; the search narrows them.
LISTED = 200
V = TypeVar("V")


class _Layout:
    def __init__(self, ctx: ClientContext, headers: GuiFolderHandle, tabs: GuiTabGroupHandle,
                 views: list[View]) -> None:
        self._ctx = ctx
        self._headers = headers
        self._tabs = tabs
        self._views = views
        self._header_folders: dict[str, GuiFolderHandle] = {}

    def tab(self, title: str) -> GuiTabHandle:
        return self._tabs.add_tab(title)

    def header(self, title: str) -> GuiFolderHandle:
        # One folder per title: a later view adds to an earlier view's header (the session
        # view puts "Try on device" into the profile's).
        folder = self._header_folders.get(title)
        if folder is None:
            with self._headers:
                folder = self._header_folders[title] = self._ctx.client.gui.add_folder(title)
        return folder

    def view(self, kind: type[V]) -> V | None:
        return next((v for v in self._views if isinstance(v, kind)), None)


class Workspace:
    """Builds the tab's GUI after its identity is verified, and tears it down."""

    def __init__(self, ctx: ClientContext, views: Sequence[ViewFactory]) -> None:
        self.ctx = ctx
        gui = ctx.client.gui
        viewer = ctx.viewer
        gui.main_panel.dock_right()
        gui.main_panel.set_width(470)
        gui.add_markdown(f"**exotune** · {viewer.name} · *{viewer.role}*")
        logout = gui.add_button("Log out", icon="logout", color="gray")
        logout.on_click(ctx.action(self._logout))
        with gui.add_folder("Patient picker"):
            self.search = gui.add_text("Find", "", hint="part of a code or of the notes")
            self.picker = gui.add_dropdown("Patient", (CHOOSE,))
        self.search.on_update(ctx.action(lambda _: self._list()))
        self.picker.on_update(ctx.action(lambda _: self._pick()))
        self.codes: dict[str, int] = {}
        # A borderless group above the tabs, so views' always-visible folders sit there.
        headers = gui.add_folder(None)
        tabs = gui.add_tab_group()
        self.views: list[View] = []
        layout = _Layout(ctx, headers, tabs, self.views)
        for factory in views:
            self.views.append(factory(ctx, layout))
        ctx.patients_changed.connect(self._created)
        with ctx.lock:
            self._list()

    def _list(self, select: int | None = None) -> None:
        needle = self.search.value.strip().lower()
        with self.ctx.db() as (db, user):
            found = [p for p in db.scalars(patients.visible(db, user))
                     if not needle or needle in p.code.lower() or needle in p.notes.lower()]
        self.codes = {p.code: p.id for p in found[:LISTED]}
        current = self.ctx.patient
        keep = current.code if current is not None and current.code in self.codes else CHOOSE
        if select is not None:
            keep = next((c for c, i in self.codes.items() if i == select), keep)
        self.picker.options = (CHOOSE, *self.codes)
        self.picker.value = keep
        if select is not None:
            self._pick()

    def _pick(self) -> None:
        code = self.picker.value
        if code == CHOOSE:
            if self.ctx.patient is not None:
                self.ctx.select_patient(None)
            return
        with self.ctx.db() as (db, user):
            patient = PatientOut.model_validate(patients.get_visible(db, user, self.codes[code]))
        self.ctx.select_patient(patient)

    def _created(self, patient_id: int) -> None:
        self.search.value = ""
        self._list(select=patient_id)

    def _logout(self, _: object) -> None:
        with self.ctx.client.gui.add_modal("Logged out"):
            self.ctx.client.gui.add_markdown("You have logged out. [Log in again](../login)")
        self.ctx.client.flush()
        # The proxy closes this tab's websocket and the page returns to the login form.
        self.ctx.state.logins.end(self.ctx.viewer.sid, LOGGED_OUT)

    def close(self) -> None:
        self.ctx.closed = True
        for view in self.views:
            try:
                view.close()
            except Exception:
                log.exception("closing a dashboard view failed")
