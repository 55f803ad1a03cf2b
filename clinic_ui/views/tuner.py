"""The tuner editor: both rule tables, every term's parameters with their MF plots, the
control surfaces in the scene, the checks before saving, and "Save as new version"."""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import TypeAdapter
from viser import GuiFolderHandle, GuiInputHandle, GuiMarkdownHandle, GuiPlotlyHandle

from clinic_ui import mf_plots, rule_table
from clinic_ui.context import ClientContext
from clinic_ui.draft import CONTROLLERS, Draft
from clinic_ui.surfaces import HEIGHT, surface
from clinic_ui.views import Layout
from clinic_ui.views.findings import findings_markdown
from core_fuzzy.spec import ControllerSpec
from server.patients import service as patients
from server.patients.schemas import PatientOut
from server.profiles import service as profiles
from server.profiles.schemas import Reason
from sim_device.settings import TuningProfile

NO_RULE = "— no rule"
TITLES = {"f_Ed": "f_Ed · dominant gain (Table I)", "f_Eo": "f_Eo · opposing gain (Table II)"}
#: Where each controller's surface sits in the scene (x offset of its unit square).
SCENE_X = {"f_Ed": -1.35, "f_Eo": 0.35}
_reason = TypeAdapter(Reason)
#: The edges of the surface's unit square and its output axis, as reference lines.
_BOX = np.array([[[0, 0, 0], [1, 0, 0]], [[1, 0, 0], [1, 1, 0]], [[1, 1, 0], [0, 1, 0]],
                 [[0, 1, 0], [0, 0, 0]], [[0, 1, 0], [0, 1, HEIGHT]]], dtype=np.float32)


class _ControllerWidgets:
    """The GUI of one controller in the Rules and Memberships tabs, rebuilt when its shape
    (inputs, terms) changes."""

    def __init__(self, rules: GuiFolderHandle, memberships: GuiFolderHandle) -> None:
        self.rules_folder = rules
        self.mf_folder = memberships
        self.handles: list[Any] = []
        self.table: GuiMarkdownHandle | None = None
        self.summary: GuiMarkdownHandle | None = None
        self.cells: dict[tuple[str, str], GuiInputHandle[str]] = {}
        self.plots: dict[str, GuiPlotlyHandle] = {}
        self.params: dict[tuple[str, str, str], GuiInputHandle[float]] = {}
        self.outputs: dict[str, GuiInputHandle[float]] = {}
        self.shape: object = None

    def clear(self) -> None:
        for handle in self.handles:
            handle.remove()
        self.handles.clear()
        self.cells.clear()
        self.plots.clear()
        self.params.clear()
        self.outputs.clear()
        self.table = self.summary = None


def _shape(spec: ControllerSpec) -> object:
    return ([(v.name, v.range, [(t.name, t.mf.kind) for t in v.terms]) for v in spec.inputs],
            [t.name for t in spec.output.terms], len(spec.rules))


def _step(lo: float, hi: float) -> float:
    span = (hi - lo) / 100.0
    for nice in (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0):
        if span <= nice:
            return nice
    return 10.0


class TunerView:
    def __init__(self, ctx: ClientContext, layout: Layout) -> None:
        self.ctx = ctx
        self.draft: Draft | None = None
        self._frames: set[str] = set()
        gui = ctx.client.gui
        self.widgets: dict[str, _ControllerWidgets] = {}
        with layout.tab("Rules"):
            self.rules_intro = gui.add_markdown("Pick a patient to edit their profile.")
            rule_folders = {n: gui.add_folder(TITLES[n], visible=False) for n in CONTROLLERS}
        with layout.tab("Memberships"):
            self.mf_intro = gui.add_markdown("Pick a patient to edit their profile.")
            mf_folders = {n: gui.add_folder(TITLES[n].split(" (")[0], visible=False)
                          for n in CONTROLLERS}
        for name in CONTROLLERS:
            self.widgets[name] = _ControllerWidgets(rule_folders[name], mf_folders[name])
        with layout.header("Profile"):
            self.status = gui.add_markdown("No patient picked.")
            self.checks = gui.add_markdown("")
            self.save = gui.add_button("Save as new version…", icon="device-floppy",
                                       disabled=True, visible=ctx.viewer.can_edit)
            self.discard = gui.add_button("Discard changes", icon="arrow-back-up",
                                          color="gray", disabled=True,
                                          visible=ctx.viewer.can_edit)
            if not ctx.viewer.can_edit:
                gui.add_markdown("*You can look at profiles; saving needs a clinician.*")
            with gui.add_folder("Warnings", expand_by_default=False):
                self.warnings = gui.add_markdown("")
        self.save.on_click(ctx.action(self._ask_reason))
        self.discard.on_click(ctx.action(lambda _: self._reload(self._loaded())))
        ctx.patient_changed.connect(self._on_patient)
        ctx.load_version.connect(self._reload)
        ctx.import_controller.connect(self._import)

    # --- loading ---------------------------------------------------------------------------

    def _loaded(self) -> int | None:
        return self.draft.loaded_version if self.draft is not None else None

    def _on_patient(self, patient: PatientOut | None) -> None:
        self.draft = None
        if patient is None or patient.active_version is None:
            text = ("Pick a patient to edit their profile." if patient is None else
                    f"{patient.code} has no profile yet.")
            self._show_nothing(text)
            return
        self._reload(patient.active_version)

    def _show_nothing(self, text: str) -> None:
        self.rules_intro.content = self.mf_intro.content = text
        self.status.content = text
        self.warnings.content = self.checks.content = ""
        self.save.disabled = self.discard.disabled = True
        for w in self.widgets.values():
            w.rules_folder.visible = w.mf_folder.visible = False
        self._hide_surfaces()

    def _reload(self, version: int | None) -> None:
        patient = self.ctx.patient
        if patient is None or version is None:
            return
        with self.ctx.db() as (db, user):
            row = profiles.get_version(db, patients.get_visible(db, user, patient.id), version)
            latest = profiles.latest_version(db, patient.id)
            profile = TuningProfile.model_validate_json(row.spec)
        self.draft = Draft.load(patient.id, version, latest, profile)
        self.rules_intro.content = (
            "Each cell is the rule for one pair of terms: pick what it concludes.")
        self.mf_intro.content = ("Each term's membership function; the plots and the surfaces "
                                 "follow every change.")
        for name in CONTROLLERS:
            self._build(name)
        self._refresh(list(CONTROLLERS))

    # --- building a controller's widgets ---------------------------------------------------

    def _build(self, name: str) -> None:
        assert self.draft is not None
        spec = self.draft.controller(name)
        w = self.widgets[name]
        if w.shape == _shape(spec) and w.handles:
            self._sync_values(name)
            return
        w.clear()
        w.shape = _shape(spec)
        gui = self.ctx.client.gui
        editor = self.ctx.viewer.can_edit
        table = rule_table.table_of(spec)
        options = (*[rule_table.label(t.name) for t in spec.output.terms], NO_RULE)
        with w.rules_folder:
            w.table = gui.add_markdown("")
            w.handles.append(w.table)
            for row in table.rows:
                folder = gui.add_folder(f"{table.row_input} is {rule_table.label(row)}")
                w.handles.append(folder)
                with folder:
                    for col in table.cols:
                        cell = gui.add_dropdown(
                            f"{table.col_input} {rule_table.label(col)}", options,
                            initial_value=self._cell_label(spec, row, col), disabled=not editor,
                            hint=f"IF {table.row_input} IS {row} AND {table.col_input} IS "
                                 f"{col} THEN δ IS …")
                        cell.on_update(self.ctx.action(
                            lambda e, r=row, c=col: self._set_cell(name, r, c, e.target.value)))
                        w.cells[(row, col)] = cell
            if table.others:
                w.handles.append(gui.add_markdown("Rules outside the table (kept as they are):  \n"
                                                  + "  \n".join(spec.rules[i].text("δ")
                                                                for i in table.others)))
            w.summary = gui.add_markdown("")
            w.handles.append(w.summary)
        with w.mf_folder:
            for var in spec.inputs:
                folder = gui.add_folder(f"{var.name} · {var.description or 'input'}")
                w.handles.append(folder)
                with folder:
                    w.plots[var.name] = gui.add_plotly(mf_plots.memberships(var), aspect=0.5,
                                                       config={"displayModeBar": False})
                    lo, hi = var.range
                    for term in var.terms:
                        with gui.add_folder(f"{rule_table.label(term.name)} · {term.mf.kind}",
                                            expand_by_default=False):
                            for param, value in term.mf.model_dump().items():
                                if param == "kind" or not isinstance(value, float):
                                    continue
                                handle = gui.add_number(
                                    f"{param}", value, step=_step(lo, hi), disabled=not editor)
                                handle.on_update(self.ctx.action(
                                    lambda e, v=var.name, t=term.name, p=param:
                                    self._set_param(name, v, t, p, e.target)))
                                w.params[(var.name, term.name, param)] = handle
            out_folder = gui.add_folder(f"{spec.output.name} · output per period",
                                        expand_by_default=False)
            w.handles.append(out_folder)
            with out_folder:
                for term in spec.output.terms:
                    if term.consequent.kind != "constant":
                        continue
                    handle = gui.add_number(rule_table.label(term.name), term.consequent.value,
                                            step=0.1, disabled=not editor)
                    handle.on_update(self.ctx.action(
                        lambda e, t=term.name: self._set_output(name, t, e.target)))
                    w.outputs[term.name] = handle
        w.rules_folder.visible = w.mf_folder.visible = True

    def _cell_label(self, spec: ControllerSpec, row: str, col: str) -> str:
        outs = rule_table.table_of(spec).outputs(spec, row, col)
        return rule_table.label(outs[0]) if outs else NO_RULE

    def _sync_values(self, name: str) -> None:
        """Put the draft's values into existing widgets (the server's own changes are not
        edits: the callbacks ignore them)."""
        assert self.draft is not None
        spec = self.draft.controller(name)
        w = self.widgets[name]
        for (row, col), cell in w.cells.items():
            cell.value = self._cell_label(spec, row, col)
        for (var, term, param), handle in w.params.items():
            handle.value = getattr(spec.input(var).term(term).mf, param)
        for term, handle in w.outputs.items():
            consequent = spec.output.term(term).consequent
            if consequent.kind == "constant":
                handle.value = consequent.value

    # --- edits -----------------------------------------------------------------------------

    def _set_cell(self, name: str, row: str, col: str, value: str) -> None:
        if self.draft is None:
            return
        self.ctx.require_editor_role()
        spec = self.draft.controller(name)
        by_label = {rule_table.label(t.name): t.name for t in spec.output.terms}
        self.draft.set_controller(name, rule_table.with_cell(spec, row, col,
                                                             by_label.get(value)))
        self._refresh([name], plots=False)

    def _set_param(self, name: str, var: str, term: str, param: str,
                   handle: GuiInputHandle[float]) -> None:
        if self.draft is None:
            return
        self.ctx.require_editor_role()
        before = getattr(self.draft.controller(name).input(var).term(term).mf, param)
        try:
            self.draft.set_mf_param(name, var, term, param, float(handle.value))
        except Exception:
            handle.value = before
            raise
        self._refresh([name], highlight=(var, term))

    def _set_output(self, name: str, term: str, handle: GuiInputHandle[float]) -> None:
        if self.draft is None:
            return
        self.ctx.require_editor_role()
        consequent = self.draft.controller(name).output.term(term).consequent
        try:
            self.draft.set_output_value(name, term, float(handle.value))
        except Exception:
            handle.value = getattr(consequent, "value", handle.value)
            raise
        self._refresh([name], plots=False)

    def _import(self, item: tuple[str, ControllerSpec, str]) -> None:
        name, spec, source = item
        if self.draft is None:
            self.ctx.notify("No profile", "Pick a patient with a profile first.", error=True)
            return
        self.draft.import_controller(name, spec, source)
        self._build(name)
        self._refresh([name])
        self.ctx.notify("Imported into the editor",
                        f"{name} now comes from {source}. Check it and save a new version.")

    # --- what follows every change ---------------------------------------------------------

    def _refresh(self, names: list[str], *, plots: bool = True,
                 highlight: tuple[str, str] | None = None) -> None:
        assert self.draft is not None
        draft = self.draft
        for name in names:
            spec = draft.controller(name)
            w = self.widgets[name]
            if w.table is not None:
                changed = rule_table.changed_cells(draft.original_controller(name), spec) \
                    if _shape(draft.original_controller(name))[:2] == _shape(spec)[:2] else set()
                w.table.content = rule_table.markdown(spec, changed)
            surf = surface(spec)
            if w.summary is not None:
                w.summary.content = f"Surface of {name}: {surf.summary()}"
            self._draw_surface(name, spec, surf)
            if plots:
                for var in spec.inputs:
                    plot = w.plots.get(var.name)
                    if plot is not None:
                        plot.figure = mf_plots.memberships(
                            var, highlight[1] if highlight and highlight[0] == var.name else None)
        found = draft.findings()
        errors = [f for f in found if f.severity == "error"]
        self.checks.content, self.warnings.content = findings_markdown(found)
        changes = draft.changes
        loaded = self.ctx.patient
        active = loaded.active_version if loaded else None
        where = f"version {draft.loaded_version}" + (
            " (active)" if draft.loaded_version == active else "")
        if draft.base_version != draft.loaded_version:
            where += f"; saving builds on the latest, version {draft.base_version}"
        count = (f"**{len(changes)} unsaved change{'s' * (len(changes) != 1)}**"
                 if changes else "no unsaved changes")
        if draft.imported:
            count += " · imported " + ", ".join(draft.imported)
        self.status.content = f"**{loaded.code if loaded else ''}** · {where} · {count}"
        self.save.disabled = not (self.ctx.viewer.can_edit and changes and not errors)
        self.discard.disabled = not changes

    def _draw_surface(self, name: str, spec: ControllerSpec, surf: Any) -> None:
        scene = self.ctx.client.scene
        x = SCENE_X[name]
        if name not in self._frames:
            # A parent node to hide the controller's surface and labels with, in one go.
            scene.add_frame(f"/tuner/{name}", show_axes=False)
            scene.add_line_segments(f"/tuner/{name}/box", _BOX + np.array([x, 0.0, 0.0]),
                                    colors=(150, 160, 170), thickness=0.006)
            self._frames.add(name)
        # No shadows: they cost every frame and say nothing about a control surface.
        scene.add_mesh_trimesh(f"/tuner/{name}/surface", surf.mesh, position=(x, 0.0, 0.0),
                               cast_shadow=False, receive_shadow=False)
        a, b = spec.inputs[0], spec.inputs[1]
        scene.add_label(f"/tuner/{name}/title", f"{name}: {spec.output.name} over "
                        f"{a.name} × {b.name}", position=(x + 0.5, 1.05, HEIGHT + 0.15))
        scene.add_label(f"/tuner/{name}/x", f"{a.name} {a.range[0]:g} → {a.range[1]:g}",
                        position=(x + 0.5, -0.12, 0.0))
        scene.add_label(f"/tuner/{name}/y", f"{b.name} {b.range[0]:g} → {b.range[1]:g}",
                        position=(x - 0.12, 0.5, 0.0))

    def _hide_surfaces(self) -> None:
        for name in CONTROLLERS:
            self.ctx.client.scene.remove_by_name(f"/tuner/{name}")
        self._frames.clear()

    # --- saving ----------------------------------------------------------------------------

    def _ask_reason(self, _: object) -> None:
        draft = self.draft
        if draft is None or not draft.changes:
            return
        gui = self.ctx.client.gui
        modal = gui.add_modal("Save as new version")
        with modal:
            changes = draft.changes
            listed = "  \n".join(f"`{c.path}`: {c.old!r} → {c.new!r}" for c in changes[:12])
            more = f"  \n… and {len(changes) - 12} more" if len(changes) > 12 else ""
            gui.add_markdown(f"{len(changes)} change(s):  \n{listed}{more}")
            reason = gui.add_text("Reason", "", multiline=True,
                                  hint="why: what the patient or you noticed")
            activate = gui.add_checkbox("Make it the active version", True)
            message = gui.add_markdown("")
            save = gui.add_button("Save", icon="device-floppy")
            cancel = gui.add_button("Cancel", color="gray")
        cancel.on_click(self.ctx.action(lambda _: modal.close()))

        def do_save(_: object) -> None:
            try:
                self._save(reason.value, activate.value)
            except Exception as exc:
                message.content = f"**Not saved:** {getattr(exc, 'detail', exc)}"
                raise
            modal.close()

        save.on_click(self.ctx.action(do_save))

    def _save(self, reason_text: str, activate: bool) -> None:
        draft = self.draft
        if draft is None:
            return
        reason = _reason.validate_python(reason_text)
        action = "profile.import" if draft.imported else "profile.create"
        with self.ctx.db() as (db, user):
            self.ctx.require_editor(user)
            patient = patients.get_visible(db, user, draft.patient_id)
            out = profiles.create_version(db, patient, draft.base_version, reason, draft.profile,
                                          user, self.ctx.address, action=action)
            if activate and patient.active_version != out.version:
                profiles.set_active(db, patient, out.version, reason, user, self.ctx.address)
            db.commit()
            fresh = PatientOut.model_validate(patient)
        self.ctx.patient = fresh
        self.ctx.notify("Saved", f"Version {out.version} of {fresh.code} is saved"
                        + (" and active." if fresh.active_version == out.version else "."))
        self._reload(out.version)
        self.ctx.profile_changed.emit(out.version)

    def close(self) -> None:
        self.draft = None
