"""Running the paper protocol for an experiment row, in a child process.

The protocol is CPU-bound for seconds to minutes; in the server's own process it would
compete with the real-time device loops for the interpreter lock. The child opens its own
database connection, reports progress into the row, and writes the results (tables, cells,
population summary, the Fig. 4-style PNG) when done, or the error."""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing as mp
import os
import tempfile
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

from sqlalchemy import update

import server.models  # noqa: F401 - every table, so the foreign keys resolve in the child
from server.core.db import make_engine, make_sessionmaker, utcnow
from server.experiments.models import Experiment

log = logging.getLogger(__name__)

#: Progress steps of one patient's protocol (tasks x scenarios); a population adds one per
#: virtual patient.
CELLS = 9


def run(url: str, experiment_id: int, niceness: int = 10) -> None:
    """The child's work: everything it needs is in the row."""
    with contextlib.suppress(OSError):
        os.nice(niceness)  # the device loops of the parent come first
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    try:
        with sessions() as db:
            row = db.get(Experiment, experiment_id)
            if row is None:
                return
            spec, patients, seed = _spec(db, row), row.patients, row.seed
            row.status = "running"
            db.commit()
        total = CELLS + patients
        done = 0

        def step() -> None:
            nonlocal done
            done += 1
            with sessions() as db:
                db.execute(update(Experiment).where(Experiment.id == experiment_id)
                           .values(progress=min(1.0, done / total)))
                db.commit()

        result, figure = _protocol(spec, patients, seed, step)
        with sessions() as db:
            db.execute(update(Experiment).where(Experiment.id == experiment_id).values(
                status="done", progress=1.0, finished_at=utcnow(),
                result=json.dumps(result, allow_nan=False), figure=figure))
            db.commit()
    except Exception as exc:
        log.exception("experiment %s failed", experiment_id)
        with sessions() as db:
            db.execute(update(Experiment).where(Experiment.id == experiment_id).values(
                status="failed", finished_at=utcnow(), error=f"{type(exc).__name__}: {exc}"))
            db.commit()
    finally:
        engine.dispose()


def _spec(db: Any, row: Experiment) -> str:
    from server.profiles.models import ProfileVersion

    version = db.query(ProfileVersion).filter_by(patient_id=row.patient_id,
                                                 version=row.profile_version).one()
    return version.spec


def _clean(value: Any) -> Any:
    """NaN and infinities (an undefined ratio) as null: results are strict JSON."""
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def _protocol(spec: str, patients: int, seed: int,
              step: Any) -> tuple[dict[str, Any], bytes]:
    from sim_device.experiment import run_patient, run_population, summarize
    from sim_device.params import ModelParams
    from sim_device.report import write_figure, write_population, write_tables
    from sim_device.settings import TuningProfile

    profile = TuningProfile.model_validate_json(spec)
    cells, trials = run_patient(ModelParams(), profile, seed, progress=step, keep=True)
    result: dict[str, Any] = {"cells": cells, "seed": seed}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        write_tables(out, cells)
        result["tables_md"] = (out / "tables.md").read_text()
        figure = write_figure(out, trials).read_bytes()
        if patients:
            population = run_population(patients, profile, seed, workers=1, progress=step)
            summary = summarize(population)
            write_population(out, summary, population)
            result["population"] = {"n": patients, "summary": summary,
                                    "table_md": (out / "population.md").read_text()}
    return _clean(result), figure


class ExperimentRunner:
    """One child process at a time runs queued experiments, oldest first."""

    def __init__(self, url: str) -> None:
        self.url = url
        self._pool: ProcessPoolExecutor | None = None
        self.futures: dict[int, Future[None]] = {}

    def submit(self, experiment_id: int) -> Future[None]:
        if self._pool is None:
            # spawn, not fork: the server has threads (device loops, the writer) whose locks
            # a forked child would inherit mid-use
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"))
        fut = self._pool.submit(run, self.url, experiment_id)
        self.futures[experiment_id] = fut
        return fut

    def shutdown(self) -> None:
        """Stop at once: a running job is killed (its row reads interrupted on the next
        start), queued ones are dropped."""
        if self._pool is None:
            return
        # The executor has no public way to end a running task; its processes are the way.
        for proc in list(getattr(self._pool, "_processes", {}).values()):
            proc.terminate()
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._pool = None
