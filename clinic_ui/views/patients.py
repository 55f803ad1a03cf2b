"""The Patient tab: the picked patient's details and notes, and creating a patient."""

from __future__ import annotations

from sqlalchemy import select

from clinic_ui.context import ClientContext
from clinic_ui.views import Layout
from server.patients import service as patients
from server.patients.schemas import PatientCreate, PatientOut, PatientUpdate
from server.users.models import CareTeam
from server.users.service import team_ids

NO_TEAM = "(no care team)"


class PatientsView:
    def __init__(self, ctx: ClientContext, layout: Layout) -> None:
        self.ctx = ctx
        gui = ctx.client.gui
        editor = ctx.viewer.can_edit
        with layout.tab("Patient"):
            self.details = gui.add_markdown("Pick a patient above.")
            self.notes = gui.add_text("Notes", "", multiline=True, disabled=True,
                                      visible=False)
            self.save_notes = gui.add_button("Save notes", disabled=True, visible=False,
                                             icon="device-floppy")
            self.save_notes.on_click(ctx.action(self._save_notes))
            self.teams: dict[str, int] = self._teams()
            with gui.add_folder("New patient", expand_by_default=False, visible=editor):
                gui.add_markdown("A pseudonymous code only: no names in exotune.")
                self.new_code = gui.add_text("Code", "", hint="letters, digits, . _ -")
                self.new_team = gui.add_dropdown(
                    "Care team", tuple(self.teams) or (NO_TEAM,))
                self.new_notes = gui.add_text("Notes", "", multiline=True)
                create = gui.add_button("Create patient", icon="user-plus")
                create.on_click(ctx.action(self._create))
        ctx.patient_changed.connect(self._show)

    def _teams(self) -> dict[str, int]:
        with self.ctx.db() as (db, user):
            query = select(CareTeam).order_by(CareTeam.name)
            if user.role != "admin":
                query = query.where(CareTeam.id.in_(team_ids(db, user.id)))
            return {t.name: t.id for t in db.scalars(query)}

    def _show(self, patient: PatientOut | None) -> None:
        editor = self.ctx.viewer.can_edit
        self.notes.visible = self.save_notes.visible = patient is not None
        if patient is None:
            self.details.content = "Pick a patient above."
            return
        team = next((n for n, i in self.teams.items() if i == patient.team_id),
                    f"care team {patient.team_id}")
        active = f"version {patient.active_version}" if patient.active_version else "none yet"
        self.details.content = (
            f"**{patient.code}** · {team}  \nActive profile: {active}  \n"
            f"Since {patient.created_at:%Y-%m-%d}")
        self.notes.value = patient.notes
        self.notes.disabled = self.save_notes.disabled = not editor

    def _save_notes(self, _: object) -> None:
        current = self.ctx.patient
        if current is None:
            return
        with self.ctx.db() as (db, user):
            self.ctx.require_editor(user)
            patient = patients.get_visible(db, user, current.id)
            patients.update(db, patient, PatientUpdate(notes=self.notes.value), user,
                            self.ctx.address)
            db.commit()
            out = PatientOut.model_validate(patient)
        self.ctx.patient = out
        self.ctx.notify("Notes saved", f"The notes of {out.code} are saved.")

    def _create(self, _: object) -> None:
        if self.new_team.value not in self.teams:
            self.ctx.notify("No care team", "You are in no care team; ask an admin.",
                            error=True)
            return
        data = PatientCreate(code=self.new_code.value.strip(),
                             team_id=self.teams[self.new_team.value],
                             notes=self.new_notes.value)
        with self.ctx.db() as (db, user):
            self.ctx.require_editor(user)
            patient = patients.create(db, data, user, self.ctx.address)
            db.commit()
            out = PatientOut.model_validate(patient)
        self.new_code.value = self.new_notes.value = ""
        self.ctx.notify("Patient created", f"{out.code} was created.")
        self.ctx.patients_changed.emit(out.id)

    def close(self) -> None:
        """Nothing runs in the background."""
