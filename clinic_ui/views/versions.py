"""The Versions tab: a patient's profile history with diffs, "make active", loading a version
into the editor, and controller files (.fis, .fcl, .fll) out of and into the editor."""

from __future__ import annotations

from pydantic import TypeAdapter
from viser import GuiEvent, GuiUploadButtonHandle

from clinic_ui.context import ClientContext
from clinic_ui.draft import CONTROLLERS
from clinic_ui.views import Layout
from core_fuzzy import formats
from core_fuzzy.errors import FormatError
from server.patients import service as patients
from server.patients.schemas import PatientOut
from server.profiles import service as profiles
from server.profiles.schemas import ProfileSummary, Reason
from server.users.models import User
from sim_device.settings import TuningProfile

NONE = "—"
PREVIOUS = "the version before"
FORMATS = ("fis", "fcl", "fll")
#: Differences listed at once; the rest are counted.
SHOWN = 40
_reason = TypeAdapter(Reason)


def _decode(data: bytes) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return data.decode("latin-1")  # MATLAB on Windows writes the system code page


class VersionsView:
    def __init__(self, ctx: ClientContext, layout: Layout) -> None:
        self.ctx = ctx
        self.versions: dict[str, ProfileSummary] = {}
        gui = ctx.client.gui
        editor = ctx.viewer.can_edit
        with layout.tab("Versions"):
            self.picker = gui.add_dropdown("Version", (NONE,))
            self.details = gui.add_markdown("Pick a patient above.")
            self.compare = gui.add_dropdown("Compare with", (PREVIOUS,))
            self.diff = gui.add_markdown("")
            self.load = gui.add_button("Load into the editor", icon="pencil", disabled=True)
            self.activate = gui.add_button("Make active…", icon="check", disabled=True,
                                           visible=editor)
            with gui.add_folder("Controller files", expand_by_default=False):
                self.file_controller = gui.add_dropdown("Controller", CONTROLLERS)
                self.file_format = gui.add_dropdown("Format", FORMATS)
                self.download = gui.add_button("Download from this version", icon="download",
                                               disabled=True)
                self.upload: GuiUploadButtonHandle = gui.add_upload_button(
                    "Import into the editor…", icon="upload", disabled=not editor,
                    visible=editor, mime_type=".fis,.fcl,.fll,text/plain")
        self.picker.on_update(ctx.action(lambda _: self._show()))
        self.compare.on_update(ctx.action(lambda _: self._show_diff()))
        self.load.on_click(ctx.action(self._load))
        self.activate.on_click(ctx.action(self._ask_activate))
        self.download.on_click(ctx.action(self._download))
        self.upload.on_upload(ctx.action(self._import))
        ctx.patient_changed.connect(lambda _: self._list())
        ctx.profile_changed.connect(self._list)

    def _list(self, select: int | None = None) -> None:
        patient = self.ctx.patient
        self.versions = {}
        if patient is not None:
            with self.ctx.db() as (db, user):
                rows = profiles.list_versions(db, patients.get_visible(db, user, patient.id))
                authors = {u.id: u.full_name or u.email for u in db.query(User).filter(
                    User.id.in_({r.author_id for r in rows if r.author_id}))}
            for row in reversed(rows):
                by = authors.get(row.author_id, "system") if row.author_id else "system"
                text = (f"v{row.version} · {row.created_at:%Y-%m-%d %H:%M} · {by}"
                        + (" · active" if row.active else ""))
                self.versions[text] = row
        labels = tuple(self.versions) or (NONE,)
        self.picker.options = labels
        self.compare.options = (PREVIOUS, *labels)
        wanted = select if select is not None else (patient.active_version if patient else None)
        self.picker.value = next((k for k, v in self.versions.items() if v.version == wanted),
                                 labels[0])
        self.compare.value = PREVIOUS
        self._show()

    def _selected(self) -> ProfileSummary | None:
        return self.versions.get(self.picker.value)

    def _show(self) -> None:
        row = self._selected()
        has = row is not None
        self.load.disabled = self.download.disabled = not has
        self.activate.disabled = not has or bool(row and row.active)
        if row is None:
            self.details.content = ("Pick a patient above." if self.ctx.patient is None
                                    else "This patient has no profile versions yet.")
            self.diff.content = ""
            return
        base = f"version {row.base_version}" if row.base_version else "nothing (first)"
        self.details.content = (f"**Version {row.version}**" + (" · active" if row.active else "")
                                + f"  \nBased on {base}  \nReason: {row.reason}")
        self._show_diff()

    def _spec(self, version: int) -> TuningProfile:
        patient = self.ctx.patient
        assert patient is not None
        with self.ctx.db() as (db, user):
            row = profiles.get_version(db, patients.get_visible(db, user, patient.id), version)
            return TuningProfile.model_validate_json(row.spec)

    def _show_diff(self) -> None:
        row = self._selected()
        if row is None:
            self.diff.content = ""
            return
        if self.compare.value == PREVIOUS:
            other = row.version - 1 if row.version > 1 else None
        else:
            chosen = self.versions.get(self.compare.value)
            other = chosen.version if chosen else None
        if other is None or other == row.version:
            self.diff.content = "*Nothing to compare with.*"
            return
        old = self._spec(other).model_dump(mode="json", by_alias=True)
        new = self._spec(row.version).model_dump(mode="json", by_alias=True)
        changes = profiles.diff(old, new)
        if not changes:
            self.diff.content = f"No differences from version {other}."
            return
        lines = [f"**{len(changes)} difference(s) from version {other}**", "",
                 "| where | was | now |", "| --- | --- | --- |"]
        lines += [f"| `{c.path}` | {c.old!r} | {c.new!r} |" for c in changes[:SHOWN]]
        if len(changes) > SHOWN:
            lines.append(f"| … {len(changes) - SHOWN} more | | |")
        self.diff.content = "\n".join(lines)

    def _load(self, _: object) -> None:
        row = self._selected()
        if row is not None:
            self.ctx.load_version.emit(row.version)
            self.ctx.notify("Loaded", f"Version {row.version} is in the editor (Rules and "
                            "Memberships tabs).")

    def _ask_activate(self, _: object) -> None:
        row = self._selected()
        if row is None:
            return
        gui = self.ctx.client.gui
        modal = gui.add_modal(f"Make version {row.version} active")
        with modal:
            gui.add_markdown("The device uses the active version from the next session on.")
            reason = gui.add_text("Reason", "", multiline=True)
            message = gui.add_markdown("")
            ok = gui.add_button("Make active", icon="check")
            cancel = gui.add_button("Cancel", color="gray")
        cancel.on_click(self.ctx.action(lambda _: modal.close()))

        def do(_: object) -> None:
            try:
                self._activate(row.version, reason.value)
            except Exception as exc:
                message.content = f"**Not changed:** {getattr(exc, 'detail', exc)}"
                raise
            modal.close()

        ok.on_click(self.ctx.action(do))

    def _activate(self, version: int, reason_text: str) -> None:
        patient = self.ctx.patient
        if patient is None:
            return
        reason = _reason.validate_python(reason_text)
        with self.ctx.db() as (db, user):
            self.ctx.require_editor(user)
            row = patients.get_visible(db, user, patient.id)
            profiles.set_active(db, row, version, reason, user, self.ctx.address)
            db.commit()
            self.ctx.patient = PatientOut.model_validate(row)
        self.ctx.notify("Active version", f"Version {version} is now active.")
        self.ctx.profile_changed.emit(version)
        self.ctx.load_version.emit(version)

    def _download(self, _: object) -> None:
        row, patient = self._selected(), self.ctx.patient
        if row is None or patient is None:
            return
        name, fmt = self.file_controller.value, self.file_format.value
        spec = getattr(self._spec(row.version).controllers, name)
        try:
            text = formats.dumps(spec, fmt)
        except FormatError as exc:
            self.ctx.notify("Cannot write that format", str(exc), error=True)
            return
        self.ctx.client.send_file_download(f"{patient.code}_v{row.version}_{name}.{fmt}",
                                           text.encode("utf-8"), save_immediately=True)

    def _import(self, event: GuiEvent[GuiUploadButtonHandle]) -> None:
        self.ctx.require_editor_role()
        upload = event.target.value
        ext = upload.name.rsplit(".", 1)[-1].lower() if "." in upload.name else ""
        if ext not in FORMATS:
            self.ctx.notify("Unknown file type", f"{upload.name}: exotune reads "
                            + ", ".join(f".{f}" for f in FORMATS), error=True)
            return
        try:
            spec = formats.loads(_decode(upload.content), ext, source=upload.name)
        except FormatError as exc:
            self.ctx.notify("Cannot read the file", str(exc), error=True)
            return
        if len(spec.inputs) != 2:
            self.ctx.notify("Wrong shape", f"{self.file_controller.value} needs two inputs; "
                            f"{upload.name} has {len(spec.inputs)}", error=True)
            return
        self.ctx.import_controller.emit((self.file_controller.value, spec, upload.name))

    def close(self) -> None:
        self.versions = {}
