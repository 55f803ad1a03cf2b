"""The device side of the LSL protocol: the simulator or a replayed recording published as a device.

Both run in real time at the device rate, pushing a chunk every ``chunk_ms``, and read the
command stream between chunks. The simulator obeys every command; a replayed recording cannot
change what was recorded, so it answers each command with an error on its status stream.

Replayed recordings are CSV files (see ``read_recording`` for the format).
"""

from __future__ import annotations

import contextlib
import csv
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server.devices.lsl import (
    COMMAND_TYPE,
    DEVICE_TYPE,
    PROTOCOL_VERSION,
    STATUS_TYPE,
    Command,
    ProtocolError,
    check_serial,
    command_stream_name,
    decode_command,
    device_stream_name,
    encode_status,
    start_lsl,
    status_stream_name,
    write_ranges,
)
from server.devices.sim import SimDevice
from sim_device.model import C_MOV, CHANNELS, MODES, MOVEMENTS
from sim_device.settings import DeviceSettings

#: Channels the protocol adds to the model's own.
CODE_CHANNELS = ("mode_code", "movement_code", "latched")
SIM_CHANNELS = CHANNELS + CODE_CHANNELS
#: Units of the simulator's channels, as server.recordings.export writes them ("1" for
#: dimensionless values and codes; sEMG in multiples of its RMS at maximal contraction).
UNITS: dict[str, str] = {
    **dict.fromkeys(SIM_CHANNELS, "1"),
    "t": "s", "theta_deg": "deg", "theta_target_deg": "deg", "omega_dps": "deg/s",
    "emg_raw_b": "MVC", "emg_raw_t": "MVC", "env_b": "MVC", "env_t": "MVC",
    "effort_b": "%", "effort_t": "%", "delta_e": "%", "threshold_b": "%", "threshold_t": "%",
    "pressure_b_v": "V", "pressure_t_v": "V", "theta_h_deg": "deg", "force_cuff_n": "N",
    "omega_cmd_dps": "deg/s",
}
#: How often the command stream is looked for (s): a new session is picked up this fast.
_RESOLVE_EVERY_S = 0.2
#: How long the command listener sleeps when nothing came (s): the command latency it adds.
_LISTEN_IDLE_S = 0.005
#: Fallen this far behind the wall clock (a stalled machine), the device skips ahead rather
#: than bursting: a real device does not buffer the time it could not sample.
_MAX_BACKLOG_S = 0.5


class DeviceOutlet:
    """A device's LSL streams: telemetry and status out, commands in (from any commander).

    Refuses to start when a device with the same serial is already published, since
    ``LslDevice`` could not tell the two apart."""

    def __init__(self, serial: str, channels: Sequence[str], rate_hz: float, *,
                 units: dict[str, str] | None = None,
                 ranges: Mapping[str, tuple[float, float]] | None = None, model: str = "",
                 properties: dict[str, str] | None = None, chunk_rows: int = 10,
                 check_unique: bool = True) -> None:
        self.serial = check_serial(serial)
        self.channels = tuple(channels)
        if "t" not in self.channels:
            raise ProtocolError("a device must stream a 't' channel (device time, s)")
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        self.rate_hz = float(rate_hz)
        lsl = self._lsl = start_lsl()
        name = device_stream_name(serial)
        if check_unique:
            other = lsl.resolve_bypred(f"name='{name}' and type='{DEVICE_TYPE}'", minimum=1,
                                       timeout=0.5)
            if other:
                raise ValueError(f"an LSL device with serial {serial!r} is already published "
                                 f"(on {other[0].hostname()}); pick another --serial")
        info = lsl.StreamInfo(name, DEVICE_TYPE, len(self.channels), self.rate_hz,
                              lsl.cf_double64, self.serial)
        info.set_channel_labels(list(self.channels))
        units = units or {}
        info.set_channel_units([units.get(c, "") for c in self.channels])
        write_ranges(info, self.channels, ranges or {})
        acq = info.desc().append_child("acquisition")
        acq.append_child_value("manufacturer", "exotune")
        acq.append_child_value("model", model)
        acq.append_child_value("serial", self.serial)
        ex = info.desc().append_child("exotune")
        ex.append_child_value("protocol", str(PROTOCOL_VERSION))
        ex.append_child_value("modes", ",".join(MODES))
        ex.append_child_value("movements", ",".join(MOVEMENTS))
        for key, value in (properties or {}).items():
            ex.append_child_value(key, value)
        # The outlet keeps 10 s per consumer: enough for a network hiccup, not minutes of
        # stale telemetry for a consumer that stopped reading.
        self._data = lsl.StreamOutlet(info, chunk_size=chunk_rows, max_buffered=10)
        status = lsl.StreamInfo(status_stream_name(serial), STATUS_TYPE, 1, lsl.IRREGULAR_RATE,
                                lsl.cf_string, self.serial)
        self._status = lsl.StreamOutlet(status)
        self._resolver = lsl.ContinuousResolver(
            pred=f"name='{command_stream_name(serial)}' and type='{COMMAND_TYPE}'",
            forget_after=2.0)
        self._received: queue.SimpleQueue[tuple[str, Command]] = queue.SimpleQueue()
        self._commanders = 0
        self._closing = threading.Event()
        # Command streams are found, opened and read in a thread of their own: opening one
        # can wait up to a second, and the telemetry loop must not.
        self._listener = threading.Thread(target=self._listen, name=f"commands-{serial}",
                                          daemon=True)
        self._listener.start()

    def push(self, rows: np.ndarray) -> None:
        if rows.shape[0]:
            self._data.push_chunk(np.ascontiguousarray(rows, dtype=np.float64))

    def status(self, message: dict[str, Any]) -> None:
        self._status.push_sample([encode_status(message)])

    def commands(self) -> list[tuple[str, Command]]:
        """Commands received since the last call, as (text, command), in arrival order;
        malformed ones were answered on the status stream and are left out."""
        out = []
        while True:
            try:
                out.append(self._received.get_nowait())
            except queue.Empty:
                return out

    @property
    def commanders(self) -> int:
        """Command streams currently subscribed to."""
        return self._commanders

    def _listen(self) -> None:
        lsl = self._lsl
        inlets: dict[str, Any] = {}
        dead: set[str] = set()  # uids of command streams that went: never reopened
        resolved_at = 0.0
        try:
            while not self._closing.is_set():
                if time.monotonic() - resolved_at >= _RESOLVE_EVERY_S:
                    resolved_at = time.monotonic()
                    for info in self._resolver.results():
                        uid = info.uid()
                        if uid in inlets or uid in dead:
                            continue
                        inlet = lsl.StreamInlet(info, max_buflen=60, recover=False)
                        try:
                            inlet.open_stream(1.0)
                        except (lsl.util.TimeoutError, lsl.util.LostError):
                            dead.add(uid)
                            continue
                        inlets[uid] = inlet
                    self._commanders = len(inlets)
                got = False
                for uid, inlet in list(inlets.items()):
                    try:
                        texts, _ = inlet.pull_chunk(timeout=0.0, max_samples=256)
                    except lsl.util.LostError:
                        del inlets[uid]
                        dead.add(uid)
                        self._commanders = len(inlets)
                        continue
                    for (text,) in texts:
                        got = True
                        try:
                            self._received.put((text, decode_command(text)))
                        except ProtocolError as exc:
                            self.status({"error": str(exc), "command": text})
                if not got:
                    self._closing.wait(_LISTEN_IDLE_S)
        finally:
            for inlet in inlets.values():
                with contextlib.suppress(Exception):
                    inlet.close_stream()

    def close(self) -> None:
        self._closing.set()
        self._listener.join(timeout=5.0)
        self._resolver = None
        self._data = None
        self._status = None

    def __enter__(self) -> DeviceOutlet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_duration(duration_s: float | None) -> None:
    if duration_s is not None and (isinstance(duration_s, bool) or not isinstance(
            duration_s, (int, float)) or not (math.isfinite(duration_s) and duration_s > 0)):
        raise ValueError(f"duration must be a positive number of seconds, got {duration_s!r}")


def _run(out: DeviceOutlet, produce: Callable[[int], np.ndarray | None],
         handle: Callable[[Command], None], duration_s: float | None,
         stop_event: threading.Event | None, chunk_rows: int) -> int:
    """Stream in real time until the duration, the stop event or the source ends; the number
    of rows published."""
    stop = stop_event if stop_event is not None else threading.Event()
    rate = out.rate_hz
    total = None if duration_s is None else max(1, round(duration_s * rate))
    sent = 0
    base = time.monotonic()  # wall time at which row 0 was due
    while not stop.is_set() and (total is None or sent < total):
        for text, command in out.commands():
            try:
                handle(command)
            except (ValueError, TypeError, RuntimeError) as exc:
                out.status({"error": str(exc), "command": text, "id": command.id})
            if command.name == "calibrate":
                base = time.monotonic() - sent / rate  # it blocked: resume, do not catch up
        due = int((time.monotonic() - base) * rate) - sent
        if due > _MAX_BACKLOG_S * rate:
            base = time.monotonic() - sent / rate
            due = chunk_rows
        if total is not None:
            due = min(due, total - sent)
        if due >= chunk_rows or (total is not None and 0 < due == total - sent):
            rows = produce(due)
            if rows is None:
                break
            out.push(rows)
            sent += rows.shape[0]
        wait = base + (sent + chunk_rows) / rate - time.monotonic()
        if wait > 0:
            stop.wait(wait)
    return sent


def _chunk_rows(chunk_ms: float, rate_hz: float) -> int:
    if not (isinstance(chunk_ms, (int, float)) and 1 <= chunk_ms <= 100):
        raise ValueError(f"chunk_ms must be between 1 and 100 ms, got {chunk_ms!r}")
    return max(1, round(chunk_ms * rate_hz / 1000.0))


# --- the simulator as a device ---------------------------------------------------------------

def with_codes(rows: np.ndarray, mode: str, movement: str, latched_before: str | None
               ) -> np.ndarray:
    """Model rows with the protocol's mode_code, movement_code and latched columns.

    The model latches the direction it moves in, so latched is the last non-zero ``moving``
    up to each row, or what was latched before the chunk."""
    n = rows.shape[0]
    moving = rows[:, C_MOV]
    last = np.maximum.accumulate(np.where(moving != 0.0, np.arange(n), -1)) if n else \
        np.empty(0, dtype=int)
    before = 1.0 if latched_before == "bicep" else -1.0 if latched_before == "tricep" else 0.0
    latched = np.where(last >= 0, moving[np.maximum(last, 0)], before)
    codes = np.column_stack([np.full(n, float(MODES.index(mode))),
                             np.full(n, float(MOVEMENTS.index(movement))), latched])
    return np.hstack([rows, codes])


def _apply(device: SimDevice, out: DeviceOutlet, command: Command) -> None:
    name, v = command.name, command.value
    if name == "gains":
        device.set_gains(*v)
    elif name == "thresholds":
        device.set_thresholds(*v)
    elif name == "mode":
        device.set_mode(v)
    elif name == "movement_type":
        device.set_movement_type(v)
    elif name == "k_p":
        device.set_kp(v)
    elif name == "calibrate":
        def progress(phase: str, fraction: float) -> None:
            out.status({"calibration": {"phase": phase, "fraction": fraction},
                        "id": command.id})

        try:
            result = device.calibrate(progress, **v)
        except ValueError as exc:
            out.status({"calibration": {"error": str(exc)}, "id": command.id})
            return
        out.status({"calibration": {"result": asdict(result)}, "id": command.id})


def publish_sim(serial: str, task: str = "vertical", scenario: str = "normal", seed: int = 0,
                duration_s: float | None = None, stop_event: threading.Event | None = None,
                *, settings: DeviceSettings | None = None, chunk_ms: float = 10,
                on_ready: Callable[[DeviceOutlet], None] | None = None) -> int:
    """Publish a SimDevice (task, scenario, virtual patient ``seed``) as LSL device
    ``serial`` in real time until ``duration_s`` has been streamed (None: until
    ``stop_event`` is set); returns the number of rows published. Blocks: run it in a
    thread or a process of its own."""
    _check_duration(duration_s)
    device = SimDevice(task, scenario, seed, settings, realtime_calibration=True)
    chunk = _chunk_rows(chunk_ms, device.rate_hz)
    props = {"task": device.task_name, "scenario": str(scenario), "virtual_patient": str(seed)}
    with DeviceOutlet(serial, SIM_CHANNELS, device.rate_hz, units=UNITS,
                      ranges=device.sensor_ranges, model="simulated MyoPro 2",
                      properties=props, chunk_rows=chunk) as out:
        if on_ready is not None:
            on_ready(out)

        def produce(n: int) -> np.ndarray:
            latched = device.latched
            return with_codes(device.read(n), device.mode, device.movement_type, latched)

        return _run(out, produce, lambda c: _apply(device, out, c), duration_s, stop_event,
                    chunk)


# --- a recording as a device -----------------------------------------------------------------

#: Text columns of an exported recording and how they become numbers.
_TEXT_CODES: dict[str, dict[str, float]] = {
    "mode": {m: float(i) for i, m in enumerate(MODES)},
    "movement_type": {m: float(i) for i, m in enumerate(MOVEMENTS)},
    "dominant": {"bicep": 1.0, "tricep": -1.0, "": 0.0, "none": 0.0, "None": 0.0},
}
_CODE_OF_TEXT = {"mode": "mode_code", "movement_type": "movement_code"}
#: Text columns of the telemetry frame that have no numeric form.
_TEXT_ONLY = frozenset({"status", "faults"})


@dataclass(frozen=True)
class Recording:
    """A recording CSV's layout: which columns are streamed, their units, the rate."""

    path: Path
    columns: tuple[str, ...]  # the file's columns
    channels: tuple[str, ...]  # what the device streams
    units: dict[str, str]
    rate_hz: float
    rows: int
    header_lines: int  # non-comment lines before the first sample (names, maybe units)
    t_first: float
    t_last: float
    metadata: dict[str, str]


def _split_unit(name: str) -> tuple[str, str]:
    """'theta_deg [deg]' -> ('theta_deg', 'deg'); a name without brackets has no unit."""
    name = name.strip()
    if name.endswith("]") and "[" in name:
        base, _, unit = name[:-1].partition("[")
        return base.strip(), unit.strip()
    return name, ""


def _number_or_none(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def _lines(path: Path) -> Iterator[list[str]]:
    """The CSV rows of the file that are not comments or blank."""
    with path.open(newline="") as f:
        for row in csv.reader(line for line in f if not line.startswith("#")):
            if row and any(cell.strip() for cell in row):
                yield row


def read_recording(path: str | Path) -> Recording:
    """The layout of a recording CSV, checked (the whole file is read once).

    Format: server.recordings.export's CSV, or any CSV laid out like it. Lines starting
    with ``#`` are comments: the export's ``# meta,rate_hz,1000.0`` and ``# channel,<name>,
    <unit>,<description>`` records give the rate and units, and so do ``# rate_hz: 1000``
    style comments (``# key: value``, kept as metadata). The first other line names the columns,
    optionally with units as ``name [unit]``; an optional second header line holds the
    units (recognised by a ``t`` cell that is not a number); then one row per sample. ``t``
    (s) is required and must not go back. Text columns ``mode``, ``movement_type`` and
    ``dominant`` become the protocol's codes; other text columns (``status``, ``faults``)
    are not streamed. Without mode or movement columns the replayed device reports the
    ``replay`` defaults; ``latched`` comes from ``moving`` when it is not recorded."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"recording {path} does not exist or is not a file")
    try:
        return _read_recording(path)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"recording {path} is not a CSV text file: {exc}") from None


#: First fields of the header records of server.recordings.export's CSV.
_EXPORT_RECORDS = frozenset({"exotune-recording", "meta", "channel", "gap", "event"})


def _comments(path: Path) -> tuple[dict[str, str], dict[str, str]]:
    """(metadata, units) from the comment lines: the export's ``# meta,key,value`` and
    ``# channel,name,unit,description`` records, or ``# key: value`` lines."""
    metadata: dict[str, str] = {}
    units: dict[str, str] = {}
    with path.open(newline="") as f:
        for line in f:
            if not line.startswith("#"):
                continue
            text = line[1:].strip()
            try:
                record = next(csv.reader([text]), [])
            except csv.Error:  # free text, not a record
                record = []
            if record and record[0] in _EXPORT_RECORDS:
                if record[0] == "meta" and len(record) == 3:
                    metadata[record[1]] = record[2]
                elif record[0] == "channel" and len(record) >= 3 and record[2]:
                    units[record[1]] = record[2]
            elif ":" in text:
                key, _, value = text.partition(":")
                metadata[key.strip()] = value.strip()
    return metadata, units


def _read_recording(path: Path) -> Recording:
    metadata, units = _comments(path)
    rows = _lines(path)
    header = next(rows, None)
    if header is None:
        raise ValueError(f"recording {path} has no header line")
    names_units = [_split_unit(h) for h in header]
    columns = tuple(n for n, _ in names_units)
    units.update({n: u for n, u in names_units if u})
    if "t" not in columns:
        raise ValueError(f"recording {path} has no 't' column (device time, s); its columns "
                         f"are {', '.join(columns[:10])}")
    dupes = sorted({c for c in columns if columns.count(c) > 1})
    if dupes:
        raise ValueError(f"recording {path} repeats columns {', '.join(dupes)}")
    ti = columns.index("t")
    header_lines = 1
    first: list[str] = []
    times: list[float] = []  # the first 1000, for the rate
    count = 0
    t_first = t_last = math.nan
    for k, row in enumerate(rows):
        if len(row) != len(columns):
            raise ValueError(f"recording {path}: line {header_lines + count + 1} (not counting "
                             f"comments) has {len(row)} cells, the header names "
                             f"{len(columns)}")
        t = _number_or_none(row[ti])
        if k == 0 and t is None:
            units.update({c: u.strip() for c, u in zip(columns, row, strict=True)
                          if u.strip()})
            header_lines = 2
            continue
        if t is None or not math.isfinite(t):
            raise ValueError(f"recording {path}: sample {count + 1} has t={row[ti]!r}, not a "
                             "number")
        # Equal times are allowed: float32 exports cannot tell 1 ms apart after ~2 hours.
        if count and t < t_last:
            raise ValueError(f"recording {path}: t goes back at sample {count + 1} "
                             f"({t_last} then {t})")
        if count == 0:
            first, t_first = row, t
        if len(times) < 1000:
            times.append(t)
        t_last = t
        count += 1
    if count == 0:
        raise ValueError(f"recording {path} has no samples")
    channels = []
    for c, cell in zip(columns, first, strict=True):
        if c in _CODE_OF_TEXT:
            if _CODE_OF_TEXT[c] not in columns:
                channels.append(_CODE_OF_TEXT[c])
        elif c not in _TEXT_ONLY and (c in _TEXT_CODES or _number_or_none(cell) is not None
                                      or cell.strip() == ""):
            channels.append(c)
    channels += [code for code in CODE_CHANNELS if code not in channels]
    if "rate_hz" in metadata:
        rate = _number_or_none(metadata["rate_hz"])
        if rate is None or not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"recording {path}: rate_hz {metadata['rate_hz']!r} is not a "
                             "positive number")
    elif len(times) > 1 and float(np.median(np.diff(times))) > 0:
        rate = 1.0 / float(np.median(np.diff(times)))
    else:
        rate = 1000.0
    return Recording(path, columns, tuple(channels), units, float(rate), count, header_lines,
                     t_first, t_last, metadata)


class _RecordingRows:
    """Rows of a recording as the replayed device streams them, read lazily; looped, ``t``
    is shifted by the recording's length each time round so it keeps increasing."""

    def __init__(self, rec: Recording, loop: bool, mode: str, movement: str) -> None:
        self.rec = rec
        self.loop = loop
        defaults = {"mode_code": float(MODES.index(mode)),
                    "movement_code": float(MOVEMENTS.index(movement))}
        col = {c: i for i, c in enumerate(rec.columns)}
        text_of = {code: text for text, code in _CODE_OF_TEXT.items() if text in col}
        #: per streamed channel: (file column or None, text codes or None, default)
        self._plan: list[tuple[int | None, dict[str, float] | None, float]] = []
        for ch in rec.channels:
            if ch in col:
                self._plan.append((col[ch], _TEXT_CODES.get(ch), 0.0))
            elif ch in text_of:
                self._plan.append((col[text_of[ch]], _TEXT_CODES[text_of[ch]], 0.0))
            else:
                self._plan.append((None, None, defaults.get(ch, 0.0)))
        self._derive_latched = "latched" not in col and "moving" in col
        self._ti = rec.channels.index("t")
        self._li = rec.channels.index("latched")
        self._mi = rec.channels.index("moving") if "moving" in rec.channels else -1
        self._offset = 0.0
        self._latched = 0.0
        self._rows = self._open()

    def _open(self) -> Iterator[list[str]]:
        rows = _lines(self.rec.path)
        for _ in range(self.rec.header_lines):
            next(rows)
        return rows

    def _convert(self, row: list[str]) -> list[float]:
        out = []
        for index, codes, default in self._plan:
            if index is None:
                out.append(default)
                continue
            cell = row[index].strip()
            v = _number_or_none(cell)
            if v is None:
                # Text where a number belongs streams as NaN: the session's watchdog flags it.
                v = codes.get(cell, math.nan) if codes is not None else math.nan
            out.append(v)
        return out

    def take(self, n: int) -> np.ndarray | None:
        """Up to n rows; None once a recording that does not loop is done."""
        got: list[list[float]] = []
        while len(got) < n:
            row = next(self._rows, None)
            if row is None:
                if not self.loop:
                    break
                self._offset += self.rec.t_last - self.rec.t_first + 1.0 / self.rec.rate_hz
                self._rows = self._open()
                continue
            values = self._convert(row)
            values[self._ti] += self._offset
            got.append(values)
        if not got:
            return None
        out = np.asarray(got, dtype=np.float64)
        if self._derive_latched:
            for r in out:
                if r[self._mi] > 0:
                    self._latched = 1.0
                elif r[self._mi] < 0:
                    self._latched = -1.0
                r[self._li] = self._latched
        return out


def replay(recording_path: str | Path, serial: str | None = None, *, loop: bool = False,
           duration_s: float | None = None, stop_event: threading.Event | None = None,
           mode: str = "dual", movement_type: str = "proportional", chunk_ms: float = 10,
           on_ready: Callable[[DeviceOutlet], None] | None = None) -> int:
    """Publish a recording CSV as LSL device ``serial`` (default ``replay-<file stem>``) in
    real time at its recorded rate, once or (``loop``) until ``duration_s`` or
    ``stop_event``; returns the number of rows published. ``mode`` and ``movement_type``
    are reported when the recording lacks them. Commands are answered with an error: a
    recording cannot change."""
    _check_duration(duration_s)
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; modes are {', '.join(MODES)}")
    if movement_type not in MOVEMENTS:
        raise ValueError(f"unknown movement type {movement_type!r}; types are "
                         f"{', '.join(MOVEMENTS)}")
    rec = read_recording(recording_path)
    if serial is None:
        serial = default_replay_serial(rec.path)
    source = _RecordingRows(rec, loop, mode, movement_type)
    chunk = _chunk_rows(chunk_ms, rec.rate_hz)
    with DeviceOutlet(serial, rec.channels, rec.rate_hz, units=rec.units,
                      model="recording replay", properties={"recording": rec.path.name},
                      chunk_rows=chunk) as out:
        if on_ready is not None:
            on_ready(out)

        def refuse(command: Command) -> None:
            if command.name == "calibrate":
                out.status({"calibration": {"error": "a replayed recording cannot be "
                                                     "calibrated"}, "id": command.id})
                return
            raise RuntimeError(f"a replayed recording cannot apply {command.name}")

        return _run(out, source.take, refuse, duration_s, stop_event, chunk)


def default_replay_serial(path: Path) -> str:
    """``replay-<stem>`` with the characters a serial cannot hold replaced by '-'."""
    stem = "".join(c if c.isascii() and (c.isalnum() or c in "._-") else "-" for c in path.stem)
    return check_serial(f"replay-{stem}"[:64])
