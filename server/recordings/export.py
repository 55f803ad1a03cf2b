"""Exporting a recording: streamed CSV with units and events (and its reader), and EDF+."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from edfio import Edf, EdfAnnotation, EdfSignal
from edfio import Patient as EdfPatient
from edfio import Recording as EdfRecordingField

from server.recordings.reader import Gap, RecordedEvent, Recording
from server.recordings.writer import GAP_EVENT

#: Unit and meaning of every channel the simulated device records (sim_device.model.CHANNELS).
#: sEMG in the simulator is normalised: 1 "MVC" is the RMS amplitude of the raw signal at
#: maximal voluntary contraction (the envelope of a full contraction is ~0.8 MVC).
CHANNEL_INFO: dict[str, tuple[str, str]] = {
    "t": ("s", "device time"),
    "theta_deg": ("deg", "elbow angle of the orthosis, 0 = extended, flexion positive"),
    "theta_target_deg": ("deg", "the wearer's reference elbow angle (simulation only)"),
    "omega_dps": ("deg/s", "elbow angular velocity of the orthosis"),
    "emg_raw_b": ("MVC", "raw sEMG, biceps"),
    "emg_raw_t": ("MVC", "raw sEMG, triceps"),
    "env_b": ("MVC", "sEMG envelope (rectified, low-passed), biceps, before the gain"),
    "env_t": ("MVC", "sEMG envelope (rectified, low-passed), triceps, before the gain"),
    "effort_b": ("%", "effort 100 (G/10) env/env_max clipped to 0-100, biceps"),
    "effort_t": ("%", "effort 100 (G/10) env/env_max clipped to 0-100, triceps"),
    "delta_e": ("%", "effort difference, dominant minus opposing"),
    "dominant": ("1", "dominant muscle: +1 biceps, -1 triceps, 0 none (standby)"),
    "i_h": ("1", "estimated human intention, 0-1"),
    "gain_b": ("1", "device gain, biceps (0.2-20; 10 = x1)"),
    "gain_t": ("1", "device gain, triceps (0.2-20; 10 = x1)"),
    "threshold_b": ("%", "effort-difference threshold, biceps"),
    "threshold_t": ("%", "effort-difference threshold, triceps"),
    "pressure_b_v": ("V", "cuff pressure pad on the biceps side, DAQ voltage"),
    "pressure_t_v": ("V", "cuff pressure pad on the triceps side, DAQ voltage"),
    "moving": ("1", "device motion: +1 flexing, -1 extending, 0 holding"),
    "theta_h_deg": ("deg", "forearm elbow angle (simulation truth)"),
    "force_cuff_n": ("N", "cuff force between shell and forearm (simulation truth)"),
    "act_b": ("1", "muscle activation, biceps, 0-1 (simulation truth)"),
    "act_t": ("1", "muscle activation, triceps, 0-1 (simulation truth)"),
    "intent_true": ("1", "planned movement intention, 0/1 (simulation truth)"),
    "omega_cmd_dps": ("deg/s", "the device's commanded elbow speed"),
}
UNITS: dict[str, str] = {name: unit for name, (unit, _) in CHANNEL_INFO.items()}

CSV_FORMAT = "exotune-recording"
CSV_VERSION = 1
_META_KEYS = ("session_id", "stream", "patient_code", "started_at", "rate_hz", "samples", "t0")


#: An email address in free text (an event's reason, a marker's note).
_EMAIL = re.compile(r"[^\s@<>()\[\]\"',;:]+@[^\s@<>()\[\]\"',;:]+\.[A-Za-z]{2,}")


def _without_emails(value: object) -> object:
    """``value`` (an event's data) with email addresses replaced: an export names the patient by
    code and people by user id (each event has one), never by address. Events are written by
    the session code and by people (reasons, marker notes), so this is the one place that can
    promise it."""
    if isinstance(value, str):
        return _EMAIL.sub("[email]", value)
    if isinstance(value, dict):
        return {k: _without_emails(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_without_emails(v) for v in value]
    return value


def _unit(name: str, units: Mapping[str, str] | None) -> str:
    if units is not None and name in units:
        return units[name]
    return UNITS.get(name, "")


# --- CSV ------------------------------------------------------------------------------------


def _record(*fields: object) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(fields)
    line = buf.getvalue()
    if line.count("\n") != 1:
        raise ValueError(f"a CSV header field holds a line break: {fields!r}")
    return "# " + line


def _opt(x: float | int | None) -> str:
    return "" if x is None else repr(x)


def csv_header(recording: Recording, units: Mapping[str, str] | None = None) -> str:
    """The header block and the column-name line of :func:`iter_csv`."""
    for name in recording.channels:
        if not name.isprintable() or any(ch in name for ch in ',"'):
            raise ValueError(f"channel name {name!r} cannot be a CSV column name")
    parts = [_record(CSV_FORMAT, CSV_VERSION)]
    meta = {"session_id": recording.session_id, "stream": recording.stream,
            "patient_code": recording.patient_code,
            "started_at": recording.started_at.isoformat(), "rate_hz": repr(recording.rate_hz),
            "samples": recording.n_samples, "t0": _opt(recording.t0)}
    parts += [_record("meta", k, meta[k]) for k in _META_KEYS]
    parts += [_record("channel", n, _unit(n, units), CHANNEL_INFO.get(n, ("", ""))[1])
              for n in recording.channels]
    parts += [_record("gap", g.first_seq, g.last_seq, _opt(g.after_t), _opt(g.before_t),
                      _opt(g.samples)) for g in recording.gaps]
    parts += [_record("event", repr(e.t), e.at.isoformat(), e.kind, _opt(e.user_id),
                      json.dumps(_without_emails(e.data), sort_keys=True))
              for e in recording.events]
    parts.append(",".join(recording.channels) + "\n")
    return "".join(parts)


def iter_csv(recording: Recording, *, units: Mapping[str, str] | None = None,
             rows_per_block: int = 2000) -> Iterator[str]:
    """The recording as CSV text, in pieces (for a StreamingResponse): the header block, then
    blocks of ``rows_per_block`` sample rows. ``units`` overrides :data:`UNITS` by name.

    Layout (UTF-8, ``\\n`` line ends). Lines starting with ``# `` form the header block; the
    rest of each such line is one CSV record whose first field says what it is::

        # exotune-recording,1                    format name and version (first line)
        # meta,<key>,<value>                     session_id, stream, patient_code,
                                                 started_at, rate_hz, samples, t0
        # channel,<name>,<unit>,<description>    one per column, in column order
        # gap,<first_seq>,<last_seq>,<after_t>,<before_t>,<samples>   ("" = unknown)
        # event,<t>,<at>,<kind>,<user_id>,<data> t device s, at UTC ISO 8601, data JSON
        t,theta_deg,...                          the column names
        0.001,12.5,...                           one row per sample

    Tools that skip ``#`` comments (``pandas.read_csv(path, comment="#")``) read the table as
    is. Samples are printed with 9 significant digits, which identify every float32 exactly
    (and the decimal lies so near the float32 that parsing it through float64 cannot round
    the other way), so :func:`read_csv` gives back the very float32 values recorded.
    """
    if rows_per_block < 1:
        raise ValueError(f"rows_per_block must be >= 1, got {rows_per_block!r}")
    yield csv_header(recording, units)
    # %.9g of the exact float64 image of each float32 (tolist) is the fastest exact form
    row = ",".join(["%.9g"] * len(recording.channels)) + "\n"
    data = recording.data
    for start in range(0, data.shape[0], rows_per_block):
        block = data[start:start + rows_per_block].tolist()
        yield "".join([row % tuple(r) for r in block])


@dataclass(frozen=True)
class CsvRecording:
    """What :func:`read_csv` found. ``data`` is float32 (samples, channels)."""

    meta: dict[str, str]
    channels: tuple[str, ...]
    units: dict[str, str]
    descriptions: dict[str, str]
    data: np.ndarray
    gaps: tuple[Gap, ...]
    events: tuple[RecordedEvent, ...]

    @property
    def rate_hz(self) -> float:
        return float(self.meta["rate_hz"])

    def column(self, name: str) -> np.ndarray:
        try:
            return self.data[:, self.channels.index(name)]
        except ValueError:
            raise KeyError(f"no channel {name!r} in this CSV") from None


def _lines(source: str | os.PathLike[str] | Iterable[str]) -> list[str]:
    if isinstance(source, os.PathLike):
        return Path(source).read_text(encoding="utf-8").splitlines()
    if isinstance(source, str):
        if source.startswith("# " + CSV_FORMAT):
            return source.splitlines()
        return Path(source).read_text(encoding="utf-8").splitlines()
    return "".join(source).splitlines()


def read_csv(source: str | os.PathLike[str] | Iterable[str]) -> CsvRecording:
    """Read a CSV written by :func:`iter_csv`: a path, the text itself (a str starting with
    the format line) or the text in pieces. Raises ValueError naming the line at fault."""
    lines = _lines(source)
    if not lines or next(csv.reader([lines[0][2:]])) != [CSV_FORMAT, str(CSV_VERSION)]:
        head = lines[0][:60] if lines else ""
        raise ValueError(f"line 1: not an {CSV_FORMAT} version {CSV_VERSION} CSV "
                         f"(starts {head!r})")
    meta: dict[str, str] = {}
    channels: list[str] = []
    units: dict[str, str] = {}
    descriptions: dict[str, str] = {}
    gaps: list[Gap] = []
    events: list[RecordedEvent] = []
    i = 1
    while i < len(lines) and lines[i].startswith("#"):
        lineno = i + 1
        if not lines[i].startswith("# "):
            raise ValueError(f"line {lineno}: a header line starts with '# ', got "
                             f"{lines[i][:40]!r}")
        rec = next(csv.reader([lines[i][2:]]))
        tag = rec[0] if rec else ""
        try:
            if tag == "meta" and len(rec) == 3:
                meta[rec[1]] = rec[2]
            elif tag == "channel" and len(rec) == 4:
                channels.append(rec[1])
                units[rec[1]] = rec[2]
                descriptions[rec[1]] = rec[3]
            elif tag == "gap" and len(rec) == 6:
                gaps.append(Gap(int(rec[1]), int(rec[2]), _opt_float(rec[3]),
                                _opt_float(rec[4]), int(rec[5]) if rec[5] else None))
            elif tag == "event" and len(rec) == 6:
                data = json.loads(rec[5])
                if not isinstance(data, dict):
                    raise ValueError("event data is not a JSON object")
                events.append(RecordedEvent(float(rec[1]), datetime.fromisoformat(rec[2]),
                                            rec[3], data, int(rec[4]) if rec[4] else None))
            else:
                raise ValueError(f"unknown header record {tag!r} with {len(rec)} fields")
        except ValueError as e:
            raise ValueError(f"line {lineno}: {e}") from None
        i += 1
    missing = [k for k in _META_KEYS if k not in meta]
    if missing:
        raise ValueError(f"header: missing meta {', '.join(missing)}")
    if i >= len(lines):
        raise ValueError(f"line {i + 1}: the column-name line is missing")
    names = lines[i].split(",")
    if names != channels:
        raise ValueError(f"line {i + 1}: the columns {names[:4]}... do not match the channel "
                         f"lines {channels[:4]}...")
    body = lines[i + 1:]
    data = _parse_rows(body, len(channels), first_line=i + 2)
    if data.shape[0] != int(meta["samples"]):
        raise ValueError(f"the header says {meta['samples']} samples, the file has "
                         f"{data.shape[0]} rows (truncated?)")
    return CsvRecording(meta, tuple(channels), units, descriptions, data, tuple(gaps),
                        tuple(events))


def _opt_float(s: str) -> float | None:
    return float(s) if s else None


def _parse_rows(body: list[str], n: int, first_line: int) -> np.ndarray:
    if not body:
        return np.empty((0, n), dtype=np.float32)
    try:
        # parsed as float64 (correctly rounded), then cast: exact for 9-digit float32 images
        values = np.loadtxt(body, delimiter=",", dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        for k, line in enumerate(body):
            fields = line.split(",")
            if len(fields) != n:
                raise ValueError(f"line {first_line + k}: {len(fields)} values, expected "
                                 f"{n}") from None
            for f in fields:
                try:
                    float(f)
                except ValueError:
                    raise ValueError(f"line {first_line + k}: {f!r} is not a number") \
                        from None
        raise
    if values.shape[1] != n:
        raise ValueError(f"line {first_line}: {values.shape[1]} values, expected {n}")
    return values.astype(np.float32)


# --- EDF+ ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class EdfChannelSpec:
    """How a channel appears in EDF: label (<= 16 characters), and the physical range used
    when the data cannot set one (constant or all non-finite)."""

    label: str
    low: float
    high: float
    transducer: str = ""


#: Signals written to EDF by default, in this order (those the recording has). Gains are
#: signals too (the tuner moves them every 0.1 s, far too often for annotations); the changes
#: a clinician makes arrive as session events and become annotations. Ranges come from the
#: data (a fixed range would waste the 16 bits on a device whose sEMG is in volts).
EDF_SPECS: dict[str, EdfChannelSpec] = {
    "emg_raw_b": EdfChannelSpec("EMG biceps", -5.0, 5.0, "sEMG electrodes"),
    "emg_raw_t": EdfChannelSpec("EMG triceps", -5.0, 5.0, "sEMG electrodes"),
    "env_b": EdfChannelSpec("EMG env biceps", 0.0, 2.0, "sEMG envelope"),
    "env_t": EdfChannelSpec("EMG env triceps", 0.0, 2.0, "sEMG envelope"),
    "effort_b": EdfChannelSpec("Effort biceps", 0.0, 100.0),
    "effort_t": EdfChannelSpec("Effort triceps", 0.0, 100.0),
    "pressure_b_v": EdfChannelSpec("Pressure biceps", 0.0, 5.0, "FSR pad, voltage divider"),
    "pressure_t_v": EdfChannelSpec("Pressure triceps", 0.0, 5.0, "FSR pad, voltage divider"),
    "theta_deg": EdfChannelSpec("Elbow angle", -10.0, 140.0, "joint encoder"),
    "theta_target_deg": EdfChannelSpec("Elbow target", -10.0, 140.0),
    "omega_dps": EdfChannelSpec("Elbow velocity", -250.0, 250.0, "joint encoder"),
    "gain_b": EdfChannelSpec("Gain biceps", 0.0, 20.0),
    "gain_t": EdfChannelSpec("Gain triceps", 0.0, 20.0),
    "i_h": EdfChannelSpec("Intention", 0.0, 1.0),
}
EDF_CHANNELS: tuple[str, ...] = tuple(EDF_SPECS)
# Symmetric (65534 steps, -32768 unused) so a range's midpoint is exact: gain 10 in 0..20.
_DIGITAL = (-32767, 32767)
_LABEL_MAX = 16


@dataclass(frozen=True)
class EdfSignalPlan:
    """One EDF signal: its physical range as written in the header, and what 16 bits
    resolve within it."""

    channel: str
    label: str
    unit: str
    physical_min: float
    physical_max: float

    @property
    def step(self) -> float:
        """The quantisation step (physical units per digital count)."""
        return (self.physical_max - self.physical_min) / (_DIGITAL[1] - _DIGITAL[0])

    @property
    def max_error(self) -> float:
        """The largest quantisation error of a sample (half a step)."""
        return self.step / 2


def _nice(x: float, up: bool) -> float:
    """x rounded outward to two significant digits (short header fields)."""
    if x == 0:
        return 0.0
    if abs(x) < 1e-4:  # str() would write an exponent, which EDF header numbers do not have
        return (1e-4 if x > 0 else 0.0) if up else (0.0 if x > 0 else -1e-4)
    e = math.floor(math.log10(abs(x))) - 1
    m = math.ceil(x / 10.0 ** e) if up else math.floor(x / 10.0 ** e)
    return float(f"{m}e{e}")


def _header_range(low: float, high: float, what: str) -> tuple[float, float]:
    """The range as edfio writes it into the 8-character header fields (it may round a
    bound outward), so the plan states what a reader will see."""
    try:
        sig = EdfSignal(np.array([low, high]), 1.0, physical_range=(low, high))
    except ValueError as e:
        raise ValueError(f"{what}: range {low}..{high} does not fit EDF's 8-character "
                         f"header fields ({e})") from None
    return sig.physical_min, sig.physical_max


def plan_edf(recording: Recording, channels: Sequence[str] | None = None,
             units: Mapping[str, str] | None = None) -> tuple[EdfSignalPlan, ...]:
    """The EDF signals :func:`export_edf` writes: ``channels`` (default: those of
    :data:`EDF_CHANNELS` the recording has), with ranges and quantisation."""
    if channels is None:
        names = [c for c in EDF_CHANNELS if c in recording.channels]
    else:
        names = list(channels)
        unknown = [c for c in names if c not in recording.channels]
        if unknown:
            raise ValueError(f"no channel {', '.join(map(repr, unknown))} in the recording; "
                             f"it has {', '.join(recording.channels)}")
        if "t" in names:
            raise ValueError("'t' is EDF's time axis, not a signal")
        if len(set(names)) != len(names):
            raise ValueError(f"channels repeat: {names}")
    if not names:
        raise ValueError("no channel to write to EDF")
    plans = []
    labels: set[str] = set()
    for name in names:
        spec = EDF_SPECS.get(name, EdfChannelSpec(name[:_LABEL_MAX], -1.0, 1.0))
        col = recording.column(name)
        finite = col[np.isfinite(col)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 0.0)
        if hi > lo:
            low, high = _nice(lo, up=False), _nice(hi, up=True)
        elif finite.size and not spec.low <= lo <= spec.high:
            low, high = _nice(lo - max(1.0, abs(lo) / 10), False), \
                _nice(lo + max(1.0, abs(lo) / 10), True)
        else:
            low, high = spec.low, spec.high
        pmin, pmax = _header_range(low, high, f"channel {name!r}")
        unit = _unit(name, units)
        if len(unit) > 8:
            raise ValueError(f"unit {unit!r} of {name!r} is longer than EDF's 8 characters")
        if spec.label in labels:
            raise ValueError(f"two channels would share the EDF label {spec.label!r}")
        labels.add(spec.label)
        plans.append(EdfSignalPlan(name, spec.label, unit, pmin, pmax))
    return tuple(plans)


def _edf_code(code: str) -> str:
    """An EDF+ header subfield: printable ASCII without spaces (EDF+ says: use '_')."""
    out = re.sub(r"[^\x21-\x7e]", "_", code)
    return out or "X"


def _timeline(recording: Recording) -> tuple[np.ndarray, list[tuple[int, int, str]]]:
    """Row index of each recorded sample on the EDF time axis, and the runs of rows with no
    data (start, length, why): the rows of missing chunks are left empty so the samples after
    a gap keep their time."""
    rate = recording.rate_hz
    index = np.empty(recording.n_samples, dtype=np.int64)
    empty: list[tuple[int, int, str]] = []
    pos = 0
    prev = None
    gaps = {g.first_seq: g for g in recording.gaps}
    for info in recording.chunks:
        if prev is not None and info.seq != prev.seq + 1:
            gap = gaps.get(prev.seq + 1)
            if gap is not None and gap.samples is not None:
                missing = gap.samples
            else:
                missing = round((info.t0 - (prev.t0 + prev.samples / rate)) * rate)
            missing = max(0, missing)
            why = "recording gap: " + (gap.describe() if gap is not None else
                                       f"chunks {prev.seq + 1}-{info.seq - 1} missing")
            empty.append((pos, missing, why))
            pos += missing
        index[info.start:info.start + info.samples] = np.arange(pos, pos + info.samples)
        pos += info.samples
        prev = info
    for gap in recording.gaps:  # lost before the first or after the last stored chunk
        if gap.after_t is None:
            empty.append((0, 0, "recording gap: " + gap.describe()))
        elif gap.before_t is None:
            empty.append((pos, 0, "recording gap: " + gap.describe()))
    return index, empty


def _runs_of(mask: np.ndarray, merge: int) -> list[tuple[int, int]]:
    """(start, length) of the True runs of ``mask``, joining runs less than ``merge`` apart
    (so a flickering signal gives one annotation a second, not one a sample)."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) > merge)
    starts = np.concatenate(([idx[0]], idx[breaks + 1]))
    ends = np.concatenate((idx[breaks], [idx[-1]]))
    return [(int(s), int(e - s + 1)) for s, e in zip(starts, ends, strict=True)]


def _event_text(e: RecordedEvent) -> str:
    text = e.kind
    if e.data:
        text += " " + json.dumps(_without_emails(e.data), sort_keys=True,
                                 separators=(",", ":"))
    if e.user_id is not None:
        text += f" user={e.user_id}"
    return text


def export_edf(recording: Recording, *, channels: Sequence[str] | None = None,
               units: Mapping[str, str] | None = None) -> bytes:
    """The recording as an EDF+ file (bytes), 16-bit, in 1-second data records.

    Signals: ``channels`` (default: those of :data:`EDF_CHANNELS` the recording has), each
    range the data's, rounded outward to two significant digits, so nothing clips and the
    quantisation step, (max - min) / 65534, is as fine as 16 bits allow (see
    :func:`plan_edf`). The patient field holds
    the patient code only; start date/time is the session's start (UTC). Annotations: the
    session events (onset: device time after the first sample), recording gaps (their rows
    left empty so later samples keep their time), runs of non-finite samples, and the
    padding after the last sample up to a whole record. Empty rows hold the physical
    minimum.
    """
    if recording.n_samples == 0 or recording.t0 is None:
        raise ValueError(f"session {recording.session_id} (stream {recording.stream!r}) has no "
                         "recorded samples to export")
    rate = recording.rate_hz
    per_record = round(rate)
    plans = plan_edf(recording, channels, units)
    index, empty = _timeline(recording)
    n_real = int(index[-1]) + 1
    total = math.ceil(n_real / per_record) * per_record
    if total > n_real:
        empty.append((n_real, total - n_real, "no data: the recording ends"))
    annotations: list[EdfAnnotation] = []
    duration = total / rate
    for start, length, why in empty:
        annotations.append(EdfAnnotation(start / rate, length / rate if length else None, why))
    signals = []
    for plan in plans:
        col = np.full(total, plan.physical_min)
        values = recording.column(plan.channel).astype(np.float64)
        bad = ~np.isfinite(values)
        values[bad] = plan.physical_min
        col[index] = values
        if bad.any():
            where = np.zeros(total, dtype=bool)
            where[index[bad]] = True
            for start, length in _runs_of(where, per_record):
                annotations.append(EdfAnnotation(
                    start / rate, length / rate,
                    f"{plan.label}: non-finite values (written as the physical minimum)"))
        spec = EDF_SPECS.get(plan.channel)
        signals.append(EdfSignal(
            col, rate, label=plan.label, physical_dimension=plan.unit,
            physical_range=(plan.physical_min, plan.physical_max), digital_range=_DIGITAL,
            transducer_type=spec.transducer if spec else ""))
    for e in recording.events:
        if e.kind == GAP_EVENT:  # already an annotation, placed on the time axis
            continue
        onset = min(max(e.t - recording.t0, 0.0), duration)
        annotations.append(EdfAnnotation(onset, None, _event_text(e)))
    start = recording.started_at.astimezone(UTC)
    edf = Edf(signals,
              patient=EdfPatient(code=_edf_code(recording.patient_code)),
              recording=EdfRecordingField(
                  startdate=start.date(),
                  hospital_administration_code=_edf_code(
                      f"exotune-session-{recording.session_id}"),
                  equipment_code="exotune",
                  additional=(_edf_code(f"stream-{recording.stream}"), "times-UTC")),
              starttime=start.time().replace(tzinfo=None),
              data_record_duration=1.0,
              annotations=annotations)
    return edf.to_bytes()


def export_filename(recording: Recording, suffix: str) -> str:
    """A download name (``suffix`` "csv" or "edf") carrying the patient code, session and
    start, nothing else."""
    stamp = recording.started_at.astimezone(UTC).strftime("%Y%m%dT%H%M%SZ")
    return f"{_edf_code(recording.patient_code)}_session{recording.session_id}_{stamp}.{suffix}"

