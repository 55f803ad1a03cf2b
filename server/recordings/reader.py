"""Reading a recording back: its chunks joined into one float32 array, its gaps, its events."""

from __future__ import annotations

import json
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.patients.models import Patient
from server.recordings.models import RecordingChunk, SessionEvent
from server.recordings.writer import GAP_EVENT, PAYLOAD_DTYPE
from server.sessions.models import DeviceSession


class RecordingNotFound(LookupError):
    """No device session with that id."""


class RecordingCorrupt(ValueError):
    """Stored chunks that contradict their session or themselves."""


class RecordingGapError(ValueError):
    """Chunks are missing; ``gaps`` says which (read with ``allow_gaps=True`` to get the
    rest)."""

    def __init__(self, message: str, gaps: tuple[Gap, ...]) -> None:
        super().__init__(message)
        self.gaps = gaps


@dataclass(frozen=True)
class RecordedEvent:
    t: float  # device time, s
    at: datetime  # wall clock, UTC
    kind: str
    data: dict[str, Any]
    user_id: int | None


@dataclass(frozen=True)
class ChunkInfo:
    """Where one stored chunk sits in :attr:`Recording.data` (rows start .. start+samples)."""

    seq: int
    t0: float
    start: int
    samples: int


@dataclass(frozen=True)
class Gap:
    """Chunks first_seq..last_seq are missing. ``after_t`` is where the data before the gap
    ends (None at the start), ``before_t`` where the data after it begins (None at the end),
    ``samples`` how many rows were lost when the writer recorded it (None if unknown)."""

    first_seq: int
    last_seq: int
    after_t: float | None
    before_t: float | None
    samples: int | None

    def describe(self) -> str:
        what = (f"chunk {self.first_seq}" if self.first_seq == self.last_seq
                else f"chunks {self.first_seq}-{self.last_seq}")
        where = []
        if self.after_t is not None:
            where.append(f"after t={self.after_t:.3f} s")
        if self.before_t is not None:
            where.append(f"before t={self.before_t:.3f} s")
        lost = f", {self.samples} samples lost" if self.samples is not None else ""
        return f"{what} missing ({', '.join(where) or 'no data around it'}{lost})"


@dataclass(frozen=True)
class Recording:
    """One stream of a session. ``data`` is float32 (samples, channels), bit-exact what was
    appended (as float32); ``t0`` is the first sample's device time (None when empty)."""

    session_id: int
    stream: str
    patient_code: str
    started_at: datetime
    channels: tuple[str, ...]
    rate_hz: float
    data: np.ndarray
    t0: float | None
    chunks: tuple[ChunkInfo, ...]
    gaps: tuple[Gap, ...]
    events: tuple[RecordedEvent, ...]

    @property
    def n_samples(self) -> int:
        return int(self.data.shape[0])

    @property
    def duration_s(self) -> float:
        """Recorded samples over the rate (gaps not counted)."""
        return self.n_samples / self.rate_hz

    def column(self, name: str) -> np.ndarray:
        try:
            return self.data[:, self.channels.index(name)]
        except ValueError:
            raise KeyError(f"no channel {name!r} in this recording; it has "
                           f"{', '.join(self.channels)}") from None


def read_recording(db: Session, session_id: int, stream: str = "device", *,
                   allow_gaps: bool = False) -> Recording:
    """The recording of ``stream`` in session ``session_id``.

    Raises RecordingNotFound for an unknown session, RecordingCorrupt for chunks that do not
    fit the session, and RecordingGapError when chunks are missing (unless ``allow_gaps``:
    then the chunks there are, joined, with ``gaps`` listing the holes).
    """
    row = db.execute(select(DeviceSession, Patient.code)
                     .join(Patient, Patient.id == DeviceSession.patient_id)
                     .where(DeviceSession.id == session_id)).first()
    if row is None:
        raise RecordingNotFound(f"no device session {session_id}")
    session, code = row
    channels = _channels(session)
    rate = float(session.rate_hz)
    per_chunk = round(rate)
    c = len(channels)
    metas = db.execute(
        select(RecordingChunk.seq, RecordingChunk.t0, RecordingChunk.samples,
               RecordingChunk.channels, func.length(RecordingChunk.payload))
        .where(RecordingChunk.session_id == session_id, RecordingChunk.stream == stream)
        .order_by(RecordingChunk.seq)).all()
    infos: list[ChunkInfo] = []
    start = 0
    for seq, t0, samples, nch, nbytes in metas:
        where = f"session {session_id} stream {stream!r} chunk {seq}"
        if nch != c:
            raise RecordingCorrupt(f"{where} has {nch} channels; the session records {c}")
        if not 1 <= samples <= per_chunk:
            raise RecordingCorrupt(f"{where} has {samples} samples; a chunk holds 1 to "
                                   f"{per_chunk} at {rate:g} Hz")
        if nbytes != samples * c * PAYLOAD_DTYPE.itemsize:
            raise RecordingCorrupt(f"{where} has a {nbytes}-byte payload; {samples} samples x "
                                   f"{c} channels of float32 need "
                                   f"{samples * c * PAYLOAD_DTYPE.itemsize}")
        infos.append(ChunkInfo(seq, t0, start, samples))
        start += samples
    events = _events(db, session_id)
    gaps = _gaps(infos, events, stream, rate)
    if gaps and not allow_gaps:
        raise RecordingGapError(
            f"the recording of session {session_id} (stream {stream!r}) has gaps: "
            + "; ".join(g.describe() for g in gaps), gaps)
    data = np.empty((start, c), dtype=np.float32)
    if infos:
        # bounded by the last seq seen: a session still recording adds chunks meanwhile
        result = db.execute(
            select(RecordingChunk.seq, RecordingChunk.payload)
            .where(RecordingChunk.session_id == session_id, RecordingChunk.stream == stream,
                   RecordingChunk.seq <= infos[-1].seq)
            .order_by(RecordingChunk.seq)).yield_per(64)
        for info, (seq, payload) in zip(infos, result, strict=True):
            assert seq == info.seq  # chunks are never changed or deleted
            data[info.start:info.start + info.samples] = np.frombuffer(
                payload, dtype=PAYLOAD_DTYPE).reshape(info.samples, c)
    return Recording(session_id=session_id, stream=stream, patient_code=code,
                     started_at=session.started_at, channels=channels, rate_hz=rate,
                     data=data, t0=infos[0].t0 if infos else None, chunks=tuple(infos),
                     gaps=gaps, events=events)


def _channels(session: DeviceSession) -> tuple[str, ...]:
    try:
        names = json.loads(session.channels)
    except ValueError:
        names = None
    if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)):
        raise RecordingCorrupt(f"device session {session.id} has no valid channel list "
                               f"(a JSON list of names): {session.channels[:80]!r}")
    return tuple(names)


def _events(db: Session, session_id: int) -> tuple[RecordedEvent, ...]:
    rows = db.scalars(select(SessionEvent).where(SessionEvent.session_id == session_id)
                      .order_by(SessionEvent.t, SessionEvent.id))
    out = []
    for e in rows:
        try:
            data = json.loads(e.data)
        except ValueError:
            data = {"unparsed": e.data}  # written by hand or by an older writer: keep it
        if not isinstance(data, dict):
            data = {"value": data}
        out.append(RecordedEvent(e.t, e.at, e.kind, data, e.user_id))
    return tuple(out)


def _gaps(infos: list[ChunkInfo], events: tuple[RecordedEvent, ...], stream: str,
          rate: float) -> tuple[Gap, ...]:
    """Holes in the seq numbers, plus the dropped chunks the writer recorded as events
    (the only trace of chunks dropped at the very end)."""
    present = {i.seq for i in infos}
    missing: set[int] = set()
    lost: dict[int, int] = {}  # first seq of a recorded drop -> samples lost
    recorded: set[int] = set()
    for e in events:
        d = e.data
        if e.kind != GAP_EVENT or d.get("stream") != stream:
            continue
        try:
            first, last, samples = int(d["first_seq"]), int(d["last_seq"]), int(d["samples"])
        except (KeyError, TypeError, ValueError):
            continue
        seqs = set(range(first, last + 1))
        missing |= seqs
        recorded |= seqs
        lost[first] = samples
    expected = 0
    for i in infos:
        missing |= set(range(expected, i.seq))
        expected = i.seq + 1
    missing -= present
    gaps = []
    for first, last in _runs(sorted(missing)):
        before = [i for i in infos if i.seq < first]
        after = [i for i in infos if i.seq > last]
        known = set(range(first, last + 1)) <= recorded
        samples = sum(n for s, n in lost.items() if first <= s <= last) if known else None
        gaps.append(Gap(first, last,
                        before[-1].t0 + before[-1].samples / rate if before else None,
                        after[0].t0 if after else None, samples))
    return tuple(gaps)


def _runs(values: list[int]) -> list[tuple[int, int]]:
    runs: list[tuple[int, int]] = []
    for v in values:
        if runs and v == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], v)
        else:
            runs.append((v, v))
    return runs
