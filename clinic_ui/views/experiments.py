"""The Experiments tab: the paper protocol for a profile version as a background job with a
progress bar, its two r tables and Fig. 4-style plot, and two versions compared."""

from __future__ import annotations

import io
import logging
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import imageio.v3 as iio
import numpy as np
from fastapi.exceptions import RequestValidationError
from sqlalchemy import select

from clinic_ui import experiment_tables as tables
from clinic_ui.context import ClientContext, Refused
from clinic_ui.views import Layout
from server.experiments import service as experiments
from server.experiments.models import Experiment
from server.patients import service as patients
from server.profiles import service as profiles
from server.users.models import EDITOR_ROLES

log = logging.getLogger(__name__)
NONE = "—"
NOTHING = "nothing"
#: How often the rows of running jobs are read for their progress.
POLL_S = 0.25
#: Past experiments listed at once (newest first).
LISTED = 50
FINAL = ("done", "failed", "interrupted")


@dataclass(frozen=True)
class _Job:
    """A row's state, without its results and figure (polled often)."""

    id: int
    version: int
    status: str
    progress: float
    error: str


def _blank() -> np.ndarray:
    return np.full((1, 1, 4), 255, dtype=np.uint8)


class ExperimentsView:
    def __init__(self, ctx: ClientContext, layout: Layout) -> None:
        self.ctx = ctx
        gui = ctx.client.gui
        editor = ctx.viewer.can_edit
        self.versions: dict[str, int] = {}
        self.listed: dict[str, int] = {}
        #: The version the editor shows (loaded or just saved): the default to run.
        self._viewed: int | None = None
        #: Jobs whose progress the bar shows; a pair when comparing.
        self._watching: tuple[int, ...] = ()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._figure: bytes | None = None
        self._figure_name = ""
        with layout.tab("Experiments"):
            self.intro = gui.add_markdown("Pick a patient above.")
            self.version = gui.add_dropdown("Profile version", (NONE,), disabled=not editor)
            self.n_patients = gui.add_number("Virtual patients", 0, min=0, max=100, step=1,
                                             disabled=not editor,
                                             hint="more virtual patients beyond the nominal "
                                                  "one (a median and IQR per cell)")
            self.seed = gui.add_number("Seed", 0, min=0, max=1_000_000, step=1,
                                       disabled=not editor)
            self.run = gui.add_button("Run the paper protocol", icon="player-play",
                                      disabled=True, visible=editor)
            with gui.add_folder("Compare two versions", expand_by_default=False,
                                visible=editor):
                self.version_a = gui.add_dropdown("Version A", (NONE,))
                self.version_b = gui.add_dropdown("Version B", (NONE,))
                self.run_both = gui.add_button("Run both and compare", icon="arrows-diff",
                                               disabled=True)
            if not editor:
                gui.add_markdown("*You can look at results; running experiments needs the "
                                 f"role {' or '.join(EDITOR_ROLES)}.*")
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.status = gui.add_markdown("")
            self.shown = gui.add_dropdown("Results of", (NONE,))
            self.compare_with = gui.add_dropdown("Compare with", (NOTHING,))
            self.comparison = gui.add_markdown("")
            self.tables = gui.add_markdown("")
            with gui.add_folder("Virtual patients", expand_by_default=False,
                                visible=False) as self.population_folder:
                self.population = gui.add_markdown("")
            self.figure = gui.add_image(_blank(), label="Fig. 4: pads with the fuzzy tuner "
                                        "(blue) and manual gains (red)", format="png",
                                        visible=False)
            self.download = gui.add_button("Download the figure (PNG)", icon="download",
                                           visible=False, color="gray")
        self.run.on_click(ctx.action(lambda _: self._start_one()))
        self.run_both.on_click(ctx.action(lambda _: self._start_pair()))
        self.shown.on_update(ctx.action(lambda _: self._show()))
        self.compare_with.on_update(ctx.action(lambda _: self._show_comparison()))
        self.download.on_click(ctx.action(lambda _: self._download()))
        ctx.patient_changed.connect(lambda _: self._on_patient())
        ctx.profile_changed.connect(self._on_profile)
        ctx.load_version.connect(self._on_load)

    # --- versions and past experiments -----------------------------------------------------

    def _on_patient(self) -> None:
        self._viewed = None
        self._watching = ()
        self.progress.visible = False
        self.status.content = ""
        self._list_versions()
        self._list_experiments()
        self._follow(tuple(self._live_ids()))

    def _on_profile(self, version: int | None) -> None:
        if version is not None:
            self._viewed = version
        self._list_versions()

    def _on_load(self, version: int) -> None:
        self._viewed = version
        self._list_versions()

    def _list_versions(self) -> None:
        patient = self.ctx.patient
        self.versions = {}
        active = None
        if patient is not None:
            with self.ctx.db() as (db, user):
                row = patients.get_visible(db, user, patient.id)
                active = row.active_version
                for v in reversed(profiles.list_versions(db, row)):
                    label = f"v{v.version}" + (" (active)" if v.active else "")
                    self.versions[label] = v.version
        labels = tuple(self.versions) or (NONE,)
        wanted = self._viewed if self._viewed in self.versions.values() else active
        pick = next((k for k, v in self.versions.items() if v == wanted), labels[0])
        self.version.options = self.version_a.options = self.version_b.options = labels
        self.version.value = pick
        # A pair that differs when it can: A the active version (the baseline), B the one
        # in the editor, else the newest other.
        label_of = {v: k for k, v in self.versions.items()}
        a = active if active in label_of else self.versions.get(pick)
        others = [v for v in self.versions.values() if v != a]  # newest first
        b = self._viewed if self._viewed in others else others[0] if others else a
        self.version_a.value = label_of.get(a, labels[0]) if a is not None else labels[0]
        self.version_b.value = label_of.get(b, labels[0]) if b is not None else labels[0]
        has = bool(self.versions)
        self.run.disabled = self.run_both.disabled = not has
        if patient is None:
            self.intro.content = "Pick a patient above."
        elif not has:
            self.intro.content = f"{patient.code} has no profile version to run."
        else:
            self.intro.content = (
                f"The paper's protocol for **{patient.code}**: 3 tasks × 3 threshold "
                "scenarios on the simulator, the fuzzy tuner against manual gains of 10, "
                "scored by each pressure pad's area.")

    def _list_experiments(self, select_ids: Sequence[int] = ()) -> None:
        patient = self.ctx.patient
        self.listed = {}
        if patient is not None:
            with self.ctx.db() as (db, user):
                patients.get_visible(db, user, patient.id)
                rows = db.execute(
                    select(Experiment.id, Experiment.profile_version, Experiment.status,
                           Experiment.patients, Experiment.seed, Experiment.created_at)
                    .where(Experiment.patient_id == patient.id)
                    .order_by(Experiment.id.desc()).limit(LISTED)).all()
            for eid, version, status, n, seed, at in rows:
                extra = f" · +{n} virtual" if n else ""
                label = f"#{eid} · v{version} · {status} · {at:%Y-%m-%d %H:%M}{extra} · " \
                        f"seed {seed}"
                self.listed[label] = eid
        labels = tuple(self.listed) or (NONE,)
        by_id = {v: k for k, v in self.listed.items()}
        # The jobs just started or finished, else what was shown (if still listed).
        if select_ids:
            shown, other = select_ids[0], select_ids[1] if len(select_ids) > 1 else None
        else:
            shown = self.listed.get(self.shown.value)
            other = self.listed.get(self.compare_with.value)
        self.shown.options = labels
        self.compare_with.options = (NOTHING, *self.listed)
        self.shown.value = by_id.get(shown, labels[0]) if shown is not None else labels[0]
        self.compare_with.value = by_id.get(other, NOTHING) if other is not None else NOTHING
        self._show()

    def _live_ids(self) -> list[int]:
        patient = self.ctx.patient
        if patient is None:
            return []
        with self.ctx.db() as (db, user):
            patients.get_visible(db, user, patient.id)
            return list(db.scalars(select(Experiment.id).where(
                Experiment.patient_id == patient.id,
                Experiment.status.in_(experiments.LIVE)).order_by(Experiment.id)))

    # --- running ---------------------------------------------------------------------------

    def _number(self, handle: Any, low: int, high: int, what: str) -> int:
        value = handle.value
        if not isinstance(value, int | float) or value != int(value) or \
                not low <= value <= high:
            raise Refused(f"{what} must be a whole number from {low} to {high}")
        return int(value)

    def _start(self, versions: Sequence[int]) -> tuple[int, ...]:
        patient = self.ctx.patient
        if patient is None:
            raise Refused("pick a patient first")
        n = self._number(self.n_patients, 0, 100, "Virtual patients")
        seed = self._number(self.seed, 0, 1_000_000, "The seed")
        app = self.ctx.state.app_state
        ids = []
        with self.ctx.db() as (db, user):
            self.ctx.require_editor(user)
            for version in versions:
                try:
                    row = experiments.start(db, user, patient.id, version, n, seed,
                                            self.ctx.address, app.experiments,
                                            app.settings.max_experiments)
                except RequestValidationError as exc:
                    # The API's 422 for a patient or version gone meanwhile.
                    raise Refused("; ".join(e["msg"] for e in exc.errors())) from None
                ids.append(row.id)
        return tuple(ids)

    def _start_one(self) -> None:
        version = self.versions.get(self.version.value)
        if version is None:
            raise Refused("this patient has no profile version to run")
        ids = self._start([version])
        self._list_experiments(ids)
        self._follow(ids)

    def _start_pair(self) -> None:
        a, b = self.versions.get(self.version_a.value), self.versions.get(self.version_b.value)
        if a is None or b is None:
            raise Refused("pick two versions")
        if a == b:
            raise Refused("pick two different versions to compare")
        ids = self._start([a, b])
        self._list_experiments(ids)
        self._follow(ids)

    def _follow(self, ids: tuple[int, ...]) -> None:
        """Show the jobs' progress on the bar until all have ended (runs under ctx.lock)."""
        self._watching = ids
        if not ids:
            return
        self.progress.visible = True
        self.progress.color = None
        self.progress.animated = True
        self.progress.value = 0.0
        self._poll()
        if self._watching and (self._thread is None or not self._thread.is_alive()):
            self._thread = threading.Thread(target=self._watch, daemon=True,
                                            name=f"ui-experiments-{self.ctx.client.client_id}")
            self._thread.start()

    def _watch(self) -> None:
        while not self._stop.wait(POLL_S):
            with self.ctx.lock:
                if self.ctx.closed:
                    return
                try:
                    self._poll()
                except Exception:
                    log.exception("following experiments %s failed", self._watching)
                    self._watching = ()
                if not self._watching:
                    self._thread = None
                    return

    def _jobs(self, ids: Sequence[int]) -> list[_Job]:
        patient = self.ctx.patient
        if patient is None:
            return []
        with self.ctx.db() as (db, user):
            patients.get_visible(db, user, patient.id)
            rows = db.execute(select(Experiment.id, Experiment.profile_version,
                                     Experiment.status, Experiment.progress, Experiment.error)
                              .where(Experiment.id.in_(ids),
                                     Experiment.patient_id == patient.id)
                              .order_by(Experiment.id)).all()
        return [_Job(*r) for r in rows]

    def _poll(self) -> None:
        ids = self._watching
        jobs = self._jobs(ids)
        if not jobs:
            self._watching = ()
            self.progress.visible = False
            return
        fraction = sum(1.0 if j.status in FINAL else j.progress for j in jobs) / len(jobs)
        self.progress.value = round(100.0 * min(1.0, max(0.0, fraction)), 1)
        if any(j.status not in FINAL for j in jobs):
            self.status.content = "Running: " + "; ".join(
                f"#{j.id} (v{j.version}) " + (
                    f"{100 * j.progress:.0f} %" if j.status == "running" else
                    "waiting for the worker" if j.status == "queued" else j.status)
                for j in jobs)
            return
        self._watching = ()
        self.progress.animated = False
        failed = [j for j in jobs if j.status != "done"]
        if failed:
            self.progress.color = "red"
            self.status.content = "**Not done:** " + "; ".join(
                f"#{j.id} (v{j.version}) {j.status}: {j.error or 'no reason given'}"
                for j in failed)
        else:
            self.progress.color = "green"
            self.status.content = "Finished: " + "; ".join(f"#{j.id} (v{j.version})"
                                                           for j in jobs)
        self._list_experiments(ids)

    # --- results ---------------------------------------------------------------------------

    def _row(self, experiment_id: int | None) -> Experiment | None:
        patient = self.ctx.patient
        if patient is None or experiment_id is None:
            return None
        with self.ctx.db() as (db, user):
            patients.get_visible(db, user, patient.id)
            row = db.get(Experiment, experiment_id)
            if row is None or row.patient_id != patient.id:
                return None
            db.expunge(row)
            return row

    def _show(self) -> None:
        row = self._row(self.listed.get(self.shown.value))
        self.population_folder.visible = False
        self.figure.visible = self.download.visible = False
        self._figure = None
        if row is None:
            self.tables.content = ("" if self.ctx.patient is None else
                                   "*No experiments for this patient yet.*")
            self.comparison.content = ""
            return
        result = experiments.result_of(row)
        head = (f"**Experiment #{row.id}**: version {row.profile_version}, seed {row.seed}, "
                "the nominal virtual patient"
                + (f" and {row.patients} more" if row.patients else "") + f" · {row.status}")
        if row.status != "done" or result is None:
            why = f": {row.error}" if row.error else ""
            self.tables.content = head + (f" ({100 * row.progress:.0f} %)"
                                          if row.status == "running" else why)
        else:
            self.tables.content = head + "\n\n" + tables.r_tables(result.get("cells") or [])
            population = result.get("population")
            if population:
                self.population_folder.visible = True
                self.population.content = tables.population_table(population)
        if row.figure is not None:
            self._figure = row.figure
            code = self.ctx.patient.code if self.ctx.patient else "patient"
            self._figure_name = f"{code}_experiment{row.id}_v{row.profile_version}_fig4.png"
            self.figure.image = iio.imread(io.BytesIO(row.figure))
            self.figure.visible = self.download.visible = True
        self._show_comparison()

    def _show_comparison(self) -> None:
        a = self._row(self.listed.get(self.shown.value))
        b = self._row(self.listed.get(self.compare_with.value))
        if a is None or b is None:
            self.comparison.content = ""
            return
        if a.id == b.id:
            self.comparison.content = "*Pick another experiment to compare with.*"
            return
        ra, rb = experiments.result_of(a), experiments.result_of(b)
        if a.status != "done" or b.status != "done" or ra is None or rb is None:
            self.comparison.content = "*Both experiments must be done to compare them.*"
            return
        label_a, label_b = f"#{a.id} v{a.profile_version}", f"#{b.id} v{b.profile_version}"
        note = "" if (a.seed, a.patients) == (b.seed, b.patients) else (
            "\n\n*The two ran with different seeds or virtual patients: the difference "
            "mixes the versions with the noise.*")
        self.comparison.content = tables.compare_tables(
            ra.get("cells") or [], rb.get("cells") or [], label_a, label_b) + note

    def _download(self) -> None:
        if self._figure is not None:
            self.ctx.client.send_file_download(self._figure_name, self._figure,
                                               save_immediately=True)

    def close(self) -> None:
        self._stop.set()
        self._watching = ()
        self._figure = None
