"""The live device over Lab Streaming Layer: exotune's LSL device protocol, discovery, LslDevice.

Protocol (version 1; docs/lsl.md has the same with examples). ``<serial>`` is 1-64 characters
of ``A-Z a-z 0-9 . _ -``, starting with a letter or digit.

Device stream, published by the device
    name ``exotune-device-<serial>``, type ``EXO``, source_id ``<serial>``; numeric channels
    (double64 preferred: float32 cannot hold ``t`` to 1 ms past a few hours), nominal rate
    1000 Hz. The stream's desc names the channels, in order, the usual LSL way:
    ``<channels><channel><label>t</label><unit>s</unit></channel>…</channels>``. Required
    channels: ``t`` (device time, s), ``mode_code`` and ``movement_code`` (indices into
    sim_device.model.MODES and MOVEMENTS). Optional: ``latched`` (+1 bicep, -1 tricep, 0
    none: the muscle that last crossed its threshold) and any of DESIGN.md's numeric telemetry
    fields (sim_device.device.FRAME_NUMERIC) under those names, plus ``dominant`` and
    ``moving``; other channels are passed through.

Command stream, published by exotune
    name ``exotune-command-<serial>``, type ``EXO-CMD``, one string channel, irregular rate.
    Each sample is one JSON object with one command key, and optionally ``"id"`` (a string
    the device echoes in its answers)::

        {"gains": [b, t]}            gains, clamped by the device to [0.2, 20]
        {"mode": m}                  one of MODES
        {"thresholds": [b, t]}       % effort, each in [1, 100]
        {"movement_type": m}         one of MOVEMENTS
        {"k_p": k}                   (deg/s) per %, in (0, 10]
        {"calibrate": {"rest_s": r, "mvc_s": m}, "id": "…"}   seconds per phase, each >= 1

    A command takes effect from the device's next row on; the rows show it (``gain_b``,
    ``mode_code``, …). exotune waits for the device to subscribe before it sends anything,
    so no command is lost to a connection not yet made.

Status stream, published by the device
    name ``exotune-status-<serial>``, type ``EXO-STATUS``, source_id ``<serial>``, one string
    channel, irregular rate, one JSON object per sample::

        {"calibration": {"phase": "rest"|"bicep"|"tricep", "fraction": f}, "id": …}
        {"calibration": {"result": {"env_max_b": …, "env_max_t": …, "theta_i": …,
                                    "width_i": …}}, "id": …}
        {"calibration": {"error": "why"}, "id": …}
        {"error": "why", "command": "<the command's text>", "id": …}

    Progress comes at least every 2 s while calibrating (the simulator: every 0.1 s). A
    device without a status stream can stream and obey commands but not be calibrated.

A device is lost when its stream connection breaks (the process died, the computer went
away): the inlets are opened with ``recover=False``, so liblsl reports it at the next pull.

liblsl reads its configuration once per process, on first use. Importing this module points
``LSLAPICFG`` at the shipped ``lsl_api.cfg`` (machine scope: loopback only) unless the
variable is already set; a lab with devices on other computers sets ``LSLAPICFG`` to its own
configuration before exotune starts.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import threading
import time
import uuid
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core_fuzzy.tuner import clamp_gain
from server.devices.base import CalibrationResult, Device, DeviceLost, Progress
from sim_device.model import MODES, MOVEMENTS

PROTOCOL_VERSION = 1
DEVICE_TYPE = "EXO"
COMMAND_TYPE = "EXO-CMD"
STATUS_TYPE = "EXO-STATUS"
NOMINAL_RATE_HZ = 1000.0
REQUIRED_CHANNELS = ("t", "mode_code", "movement_code")
CALIBRATION_PHASES = ("rest", "bicep", "tricep")
#: The device reports calibration progress at least this often (s).
CALIBRATION_SILENCE_S = 2.0

#: The shipped liblsl configuration (machine scope, loopback only).
CONFIG_PATH = Path(__file__).with_name("lsl_api.cfg")
_SERIAL = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
_CONFIG_LOCK = threading.Lock()
_config_in_use: str | None = None  # the LSLAPICFG liblsl was started with, once it was


class DeviceNotFound(LookupError):
    """No device with the serial answered on LSL."""


class ProtocolError(ValueError):
    """A stream or message does not follow the exotune LSL device protocol."""


def use_local_lsl_config(*, override: bool = False) -> Path:
    """Point ``LSLAPICFG`` at the shipped machine-scope configuration and return the
    configuration in effect.

    An ``LSLAPICFG`` that is already set wins unless ``override``. liblsl reads the file once,
    at its first use in the process, so changing it afterwards is refused rather than
    silently ignored. Child processes inherit the variable."""
    with _CONFIG_LOCK:
        current = os.environ.get("LSLAPICFG")
        if current and not override:
            return Path(current)
        if _config_in_use is not None and _config_in_use != str(CONFIG_PATH):
            raise RuntimeError(f"liblsl already runs with LSLAPICFG={_config_in_use!r} in this "
                               "process; set LSLAPICFG before the first LSL call")
        if not CONFIG_PATH.is_file():
            raise FileNotFoundError(f"the shipped LSL configuration {CONFIG_PATH} is missing; "
                                    "reinstall exotune")
        os.environ["LSLAPICFG"] = str(CONFIG_PATH)
        return CONFIG_PATH


def start_lsl() -> Any:
    """pylsl, after checking that liblsl will read the configuration meant for it.

    liblsl falls back to its network-wide defaults when LSLAPICFG names a missing file, so
    that is an error here, not a log line."""
    global _config_in_use
    with _CONFIG_LOCK:
        if _config_in_use is None:
            path = os.environ.get("LSLAPICFG")
            if path and not os.path.isfile(path):
                raise FileNotFoundError(f"LSLAPICFG={path!r} is not a readable file; liblsl "
                                        "would fall back to network-wide discovery")
            _config_in_use = path or ""
    import pylsl

    return pylsl


use_local_lsl_config()


# --- protocol ------------------------------------------------------------------------------

def check_serial(serial: object) -> str:
    """The serial, if it is one the protocol allows in a stream name."""
    if not isinstance(serial, str) or not _SERIAL.fullmatch(serial):
        raise ValueError(f"device serial must be 1-64 characters of letters, digits, '.', '_' "
                         f"or '-', starting with a letter or digit; got {serial!r}")
    return serial


def device_stream_name(serial: str) -> str:
    return f"exotune-device-{check_serial(serial)}"


def command_stream_name(serial: str) -> str:
    return f"exotune-command-{check_serial(serial)}"


def status_stream_name(serial: str) -> str:
    return f"exotune-status-{check_serial(serial)}"


def _number(name: str, v: object) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ProtocolError(f"{name} must be a finite number, got {v!r}")
    return float(v)


def _pair(name: str, v: object) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) != 2:
        raise ProtocolError(f"{name} must be a list of two numbers [bicep, tricep], got {v!r}")
    return _number(f"{name}[0]", v[0]), _number(f"{name}[1]", v[1])


def _calibration_args(v: object) -> dict[str, float]:
    if not isinstance(v, dict):
        raise ProtocolError(f"calibrate must be an object {{'rest_s': s, 'mvc_s': s}}, "
                            f"got {v!r}")
    unknown = set(v) - {"rest_s", "mvc_s"}
    if unknown:
        raise ProtocolError(f"calibrate takes rest_s and mvc_s, not {', '.join(sorted(unknown))}")
    args = {k: _number(f"calibrate.{k}", v.get(k, 3.0)) for k in ("rest_s", "mvc_s")}
    for k, s in args.items():
        if s < 1.0:
            raise ProtocolError(f"calibrate.{k} must be at least 1 s, got {s}")
    return args


def _choice(name: str, v: object, choices: tuple[str, ...]) -> str:
    if v not in choices:
        raise ProtocolError(f"unknown {name} {v!r}; it is one of {', '.join(choices)}")
    return str(v)


#: command name -> validator of its value (the device checks ranges as it applies it).
_COMMANDS = {
    "gains": lambda v: _pair("gains", v),
    "thresholds": lambda v: _pair("thresholds", v),
    "mode": lambda v: _choice("mode", v, MODES),
    "movement_type": lambda v: _choice("movement type", v, MOVEMENTS),
    "k_p": lambda v: _number("k_p", v),
    "calibrate": _calibration_args,
}


@dataclass(frozen=True)
class Command:
    """One decoded command: its name, validated value and optional id."""

    name: str
    value: Any
    id: str | None = None


def encode_command(name: str, value: Any, command_id: str | None = None) -> str:
    """The JSON text of a command, validated as a device would decode it."""
    if name not in _COMMANDS:
        raise ProtocolError(f"unknown command {name!r}; commands are {', '.join(_COMMANDS)}")
    if isinstance(value, tuple):
        value = list(value)
    message: dict[str, Any] = {name: value}
    if command_id is not None:
        message["id"] = command_id
    text = json.dumps(message, allow_nan=False)
    decode_command(text)
    return text


def decode_command(text: str) -> Command:
    """A command sample's text, validated; ProtocolError says what is wrong with it."""
    try:
        message = json.loads(text)
    except ValueError:
        raise ProtocolError(f"a command must be a JSON object, got {text[:80]!r}") from None
    if not isinstance(message, dict):
        raise ProtocolError(f"a command must be a JSON object, got {text[:80]!r}")
    command_id = message.pop("id", None)
    if command_id is not None and not isinstance(command_id, str):
        raise ProtocolError(f"a command id must be a string, got {command_id!r}")
    if len(message) != 1:
        raise ProtocolError(f"a command has exactly one of {', '.join(_COMMANDS)}, got "
                            f"{', '.join(map(repr, message)) or 'none'}")
    ((name, value),) = message.items()
    if name not in _COMMANDS:
        raise ProtocolError(f"unknown command {name!r}; commands are {', '.join(_COMMANDS)}")
    return Command(name, _COMMANDS[name](value), command_id)


def encode_status(message: Mapping[str, Any]) -> str:
    return json.dumps(dict(message), allow_nan=False)


def stream_channels(info: Any) -> tuple[str, ...]:
    """Channel labels from a full stream info's desc, checked against the protocol."""
    labels = info.get_channel_labels() or []
    n = info.channel_count()
    name = info.name()
    if len(labels) != n or any(not label for label in labels):
        raise ProtocolError(f"stream {name!r} labels {len([x for x in labels if x])} of its {n} "
                            "channels; every channel needs a <label> in desc/channels")
    dupes = sorted({x for x in labels if labels.count(x) > 1})
    if dupes:
        raise ProtocolError(f"stream {name!r} has duplicate channel labels: {', '.join(dupes)}")
    return tuple(labels)


def _full_scale(stream: str, label: str, lo: object, hi: object) -> tuple[float, float]:
    try:
        lo_f, hi_f = float(lo), float(hi)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        lo_f = hi_f = math.nan
    if not (math.isfinite(lo_f) and math.isfinite(hi_f) and lo_f < hi_f):
        raise ProtocolError(f"stream {stream!r} channel {label!r} declares a full scale of "
                            f"<min>{lo}</min> <max>{hi}</max>; both must be finite numbers "
                            "with min < max (or neither given)")
    return lo_f, hi_f


def write_ranges(info: Any, channels: Sequence[str],
                 ranges: Mapping[str, tuple[float, float]]) -> None:
    """Each channel's full scale as ``<min>``/``<max>`` in its desc/channels/channel element
    (after its label and unit): the sensor watchdog calls a channel that stays there
    saturated."""
    unknown = sorted(set(ranges) - set(channels))
    if unknown:
        raise ValueError(f"full scales given for channels the stream has not: "
                         f"{', '.join(unknown)}")
    ch = info.desc().child("channels").child("channel")
    for name in channels:
        if ch.empty():
            raise ProtocolError("desc/channels must list every channel before full scales")
        if name in ranges:
            lo, hi = _full_scale(info.name(), name, *ranges[name])
            ch.append_child_value("min", repr(lo))
            ch.append_child_value("max", repr(hi))
        ch = ch.next_sibling()


def stream_ranges(info: Any) -> dict[str, tuple[float, float]]:
    """The full scales a full stream info declares, by channel label (channels without
    ``<min>``/``<max>`` have none); a malformed one is a ProtocolError naming it."""
    out: dict[str, tuple[float, float]] = {}
    ch = info.desc().child("channels").child("channel")
    while not ch.empty():
        lo, hi = ch.child_value("min"), ch.child_value("max")
        if lo or hi:
            label = ch.child_value("label")
            out[label] = _full_scale(info.name(), label, lo, hi)
        ch = ch.next_sibling()
    return out


# --- discovery -----------------------------------------------------------------------------

@dataclass(frozen=True)
class DeviceInfo:
    """A device found on LSL, as ``GET /api/v1/devices`` lists it."""

    serial: str
    name: str
    channels: tuple[str, ...]
    rate_hz: float
    hostname: str

    def as_dict(self) -> dict[str, Any]:
        return {"serial": self.serial, "name": self.name, "channels": list(self.channels),
                "rate_hz": self.rate_hz, "hostname": self.hostname}


_DEVICE_PREFIX = "exotune-device-"


def discover(timeout: float = 1.0) -> list[DeviceInfo]:
    """Every exotune device visible on LSL within ``timeout`` seconds, sorted by serial.

    A device whose channel list cannot be read in time, or does not follow the protocol, is
    listed with no channels rather than hidden: it is there, and ``LslDevice`` will say what
    is wrong with it."""
    timeout = _timeout(timeout)
    lsl = start_lsl()
    # resolve_streams waits the whole time (a predicate resolve stops at its first answer).
    found = lsl.resolve_streams(wait_time=timeout)
    devices: dict[str, DeviceInfo] = {}
    for info in found:
        serial = info.name()[len(_DEVICE_PREFIX):]
        if (info.type() != DEVICE_TYPE or not info.name().startswith(_DEVICE_PREFIX)
                or not _SERIAL.fullmatch(serial)):
            continue
        channels: tuple[str, ...] = ()
        with contextlib.suppress(lsl.util.TimeoutError, lsl.util.LostError, ProtocolError):
            inlet = lsl.StreamInlet(info, max_buflen=1, recover=False)
            try:
                channels = stream_channels(inlet.info(min(timeout, 1.0)))
            finally:
                del inlet
        known = devices.get(serial)
        if known is None or len(channels) > len(known.channels):
            devices[serial] = DeviceInfo(serial, info.name(), channels,
                                         float(info.nominal_srate()), info.hostname())
    return [devices[s] for s in sorted(devices)]


def _timeout(timeout: object) -> float:
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or \
            not (math.isfinite(timeout) and timeout > 0):
        raise ValueError(f"timeout must be a positive number of seconds, got {timeout!r}")
    return float(timeout)


# --- the device ----------------------------------------------------------------------------

#: Rows pulled per liblsl call; read() drains in as many calls as it takes.
_PULL_ROWS = 4096
#: A command's mode or movement type is reported until the rows confirm or contradict it.
_PENDING_S = 1.0


class LslDevice(Device):
    """A device publishing the exotune LSL protocol, found by its serial.

    The constructor resolves the device's stream (DeviceNotFound, naming the serial, if it
    does not answer within ``timeout``; the steps after it get what remains of ``timeout``,
    at least a second each), checks its channels (ProtocolError), opens it, and
    publishes the command stream, waiting until the device subscribes (ProtocolError if it
    does not: a device that cannot be put in standby must not be driven). ``read`` never
    blocks; it raises DeviceLost once the device's stream has broken off."""

    kind = "lsl"

    def __init__(self, serial: str, timeout: float = 5.0, *, buffer_s: float = 30.0) -> None:
        self.serial = check_serial(serial)
        self.timeout = _timeout(timeout)
        lsl = self._lsl = start_lsl()
        deadline = time.monotonic() + self.timeout
        name = device_stream_name(serial)
        found = lsl.resolve_bypred(f"name='{name}' and type='{DEVICE_TYPE}'", minimum=1,
                                   timeout=self.timeout)
        if not found:
            raise DeviceNotFound(
                f"no LSL device with serial {serial!r} (stream {name!r} of type "
                f"{DEVICE_TYPE!r}) answered within {self.timeout:g} s; is it publishing "
                f"where this machine can see it? (LSLAPICFG={os.environ.get('LSLAPICFG')})")
        # Two outlets of one name: a restarted device whose old outlet is still announced.
        info = max(found, key=lambda i: i.created_at())
        self.hostname = info.hostname()
        self._closed = False
        self._lost: str | None = None
        self._lock = threading.Lock()
        self._mode: str | None = None
        self._movement: str | None = None
        self._latched: str | None = None
        self._pending_mode: tuple[str, float] | None = None
        self._pending_movement: tuple[str, float] | None = None
        self._last_rows_at = time.monotonic()
        self.errors: deque[str] = deque(maxlen=100)
        self._calibration_messages: deque[dict[str, Any]] = deque(maxlen=1000)
        self._status: Any = None
        self._outlet: Any = None
        self._inlet = lsl.StreamInlet(info, max_buflen=max(1, math.ceil(buffer_s)),
                                      recover=False)
        try:
            full = self._inlet.info(self._left(deadline))
            self.channels = stream_channels(full)
            #: full scales the sensor watchdog calls saturation, as the stream declares them
            self.sensor_ranges = stream_ranges(full)
            missing = [c for c in REQUIRED_CHANNELS if c not in self.channels]
            if missing:
                raise ProtocolError(f"device {serial!r} streams no {', '.join(missing)} "
                                    "channel; the protocol requires "
                                    f"{', '.join(REQUIRED_CHANNELS)}")
            if full.channel_format() == lsl.cf_string:
                raise ProtocolError(f"device {serial!r} streams strings; it must stream numbers")
            rate = float(full.nominal_srate())
            if not rate > 0:
                raise ProtocolError(f"device {serial!r} declares no nominal rate; the protocol "
                                    f"wants {NOMINAL_RATE_HZ:g} Hz")
            self.rate_hz = rate
            self._col = {c: i for i, c in enumerate(self.channels)}
            self._inlet.open_stream(self._left(deadline))
            self._status = self._open_status(lsl, deadline)
            self._outlet = self._publish_commands(lsl, deadline)
            # The first row tells mode and movement type, so the properties are true from
            # the start; read() returns it like any other.
            sample, stamp = self._inlet.pull_sample(timeout=self._left(deadline))
            if stamp is None:
                raise DeviceNotFound(f"LSL device {serial!r} sent no rows within "
                                     f"{self.timeout:g} s")
            self._first: np.ndarray | None = np.asarray([sample], dtype=np.float64)
            self._observe(self._first[0])
        except lsl.util.TimeoutError:
            self.close()
            raise DeviceNotFound(f"LSL device {serial!r} was found but did not answer within "
                                 f"{self.timeout:g} s") from None
        except lsl.util.LostError:
            self.close()
            raise DeviceLost(f"LSL device {serial!r} went away while connecting") from None
        except BaseException:
            self.close()
            raise

    def _left(self, deadline: float) -> float:
        """What remains of the timeout for the next step, but at least a second (or the
        whole timeout if shorter): a slow resolve must not starve the connection steps."""
        return max(min(1.0, self.timeout), deadline - time.monotonic())

    def _open_status(self, lsl: Any, deadline: float) -> Any:
        found = lsl.resolve_bypred(f"name='{status_stream_name(self.serial)}' and "
                                   f"type='{STATUS_TYPE}'", minimum=1,
                                   timeout=min(1.0, self._left(deadline)))
        if not found:
            return None
        status = lsl.StreamInlet(max(found, key=lambda i: i.created_at()), max_buflen=10,
                                 recover=False)
        status.open_stream(self._left(deadline))
        return status

    def _publish_commands(self, lsl: Any, deadline: float) -> Any:
        name = command_stream_name(self.serial)
        info = lsl.StreamInfo(name, COMMAND_TYPE, 1, lsl.IRREGULAR_RATE, lsl.cf_string,
                              f"{name}-{uuid.uuid4().hex[:8]}")
        info.desc().append_child_value("protocol", str(PROTOCOL_VERSION))
        outlet = lsl.StreamOutlet(info)
        if not outlet.wait_for_consumers(self._left(deadline)):
            del outlet
            raise ProtocolError(f"LSL device {self.serial!r} streams but did not subscribe to "
                                f"{name!r} within {self.timeout:g} s, so it cannot be "
                                "commanded (not even to standby)")
        return outlet

    # --- reading -----------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"LSL device {self.serial!r} is closed")
        if self._lost is not None:
            raise DeviceLost(self._lost)

    def _lose(self, why: str) -> DeviceLost:
        self._lost = f"LSL device {self.serial!r} is gone: {why}"
        return DeviceLost(self._lost)

    def read(self, n: int) -> np.ndarray:
        """The rows that arrived since the last call (any number, possibly none); ``n`` is
        what the session expects and is only checked."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n must be an integer >= 0, got {n!r}")
        self._check_open()
        chunks = []
        if self._first is not None:
            chunks.append(self._first)
            self._first = None
        try:
            while True:
                data, stamps = self._inlet.pull_chunk(timeout=0.0, max_samples=_PULL_ROWS,
                                                      as_numpy=True)
                if len(stamps):
                    chunks.append(np.asarray(data, dtype=np.float64))
                if len(stamps) < _PULL_ROWS:
                    break
        except self._lsl.util.LostError:
            raise self._lose("its stream broke off") from None
        self._poll_status()
        if not chunks:
            return np.empty((0, len(self.channels)))
        rows = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
        self._last_rows_at = time.monotonic()
        self._observe(rows[-1])
        return rows

    @property
    def seconds_since_rows(self) -> float:
        """Wall time since ``read`` last returned rows (s)."""
        return time.monotonic() - self._last_rows_at

    def _observe(self, row: np.ndarray) -> None:
        def code(name: str, names: tuple[str, ...]) -> str | None:
            v = row[self._col[name]]
            if math.isfinite(v) and v == int(v) and 0 <= v < len(names):
                return names[int(v)]
            return None

        mode = code("mode_code", MODES)
        movement = code("movement_code", MOVEMENTS)
        now = time.monotonic()
        with self._lock:
            if mode is not None:
                self._mode = mode
                self._pending_mode = self._still_pending(self._pending_mode, mode, now)
            if movement is not None:
                self._movement = movement
                self._pending_movement = self._still_pending(self._pending_movement,
                                                             movement, now)
            if "latched" in self._col:
                v = row[self._col["latched"]]
                self._latched = "bicep" if v > 0 else "tricep" if v < 0 else None

    @staticmethod
    def _still_pending(pending: tuple[str, float] | None, seen: str,
                       now: float) -> tuple[str, float] | None:
        if pending is None or pending[0] == seen or now - pending[1] > _PENDING_S:
            return None
        return pending

    def _poll_status(self) -> list[dict[str, Any]]:
        """Drain the status stream: command errors go to ``errors``, calibration messages
        are returned (and kept for ``calibrate``)."""
        if self._status is None:
            return []
        try:
            texts, _ = self._status.pull_chunk(timeout=0.0, max_samples=256)
        except self._lsl.util.LostError:
            raise self._lose("its status stream broke off") from None
        out = []
        for (text,) in texts:
            try:
                message = json.loads(text)
            except ValueError:
                self.errors.append(f"unreadable status message {text[:80]!r}")
                continue
            if not isinstance(message, dict):
                continue
            if "calibration" in message:
                out.append(message)
            elif "error" in message:
                self._rejected(message)
        self._calibration_messages.extend(out)
        return out

    def _rejected(self, message: dict[str, Any]) -> None:
        error = str(message.get("error"))
        self.errors.append(error)
        try:
            command = decode_command(str(message.get("command", "")))
        except ProtocolError:
            return
        with self._lock:
            if command.name == "mode":
                self._pending_mode = None
            elif command.name == "movement_type":
                self._pending_movement = None

    # --- commands ----------------------------------------------------------------------------

    def _send(self, name: str, value: Any, command_id: str | None = None) -> None:
        text = encode_command(name, value, command_id)
        self._check_open()
        if not self._outlet.have_consumers():
            raise self._lose("it stopped listening to its command stream")
        self._outlet.push_sample([text])

    def set_gains(self, gain_bicep: float, gain_tricep: float) -> None:
        self._send("gains", [clamp_gain(_number("bicep gain", gain_bicep)),
                             clamp_gain(_number("tricep gain", gain_tricep))])

    def set_mode(self, mode: str) -> None:
        self._send("mode", _choice("mode", mode, MODES))
        with self._lock:
            self._pending_mode = (mode, time.monotonic())

    def set_thresholds(self, bicep: float, tricep: float) -> None:
        for name, v in (("bicep", bicep), ("tricep", tricep)):
            if not 1.0 <= _number(f"{name} threshold", v) <= 100.0:
                raise ValueError(f"{name} threshold must be in [1, 100] %, got {v!r}")
        self._send("thresholds", [float(bicep), float(tricep)])

    def set_movement_type(self, movement: str) -> None:
        self._send("movement_type", _choice("movement type", movement, MOVEMENTS))
        with self._lock:
            self._pending_movement = (movement, time.monotonic())

    def set_kp(self, k_p: float) -> None:
        """The speed factor of proportional and exponential movement, (deg/s) per %."""
        if not 0.0 < _number("k_p", k_p) <= 10.0:
            raise ValueError(f"k_p must be in (0, 10] (deg/s) per %, got {k_p!r}")
        self._send("k_p", float(k_p))

    def _state(self, pending: tuple[str, float] | None, seen: str | None, what: str) -> str:
        with self._lock:
            if pending is not None:
                return pending[0]
            if seen is None:
                raise RuntimeError(f"LSL device {self.serial!r} has not reported its {what} "
                                   "yet; read() first")
            return seen

    @property
    def mode(self) -> str:
        """The mode the rows report, or the one just commanded until they confirm it."""
        return self._state(self._pending_mode, self._mode, "mode")

    @property
    def movement_type(self) -> str:
        return self._state(self._pending_movement, self._movement, "movement type")

    @property
    def latched(self) -> str | None:
        return self._latched

    # --- calibration -------------------------------------------------------------------------

    def calibrate(self, progress: Progress | None = None, *, rest_s: float = 3.0,
                  mvc_s: float = 3.0) -> CalibrationResult:
        """Ask the device to calibrate and follow its status stream until it is done.

        Raises DeviceLost if the device goes, TimeoutError if it falls silent for
        CALIBRATION_SILENCE_S plus ``timeout``, RuntimeError if it reports a failure."""
        if self._status is None:
            raise ProtocolError(f"LSL device {self.serial!r} publishes no "
                                f"{status_stream_name(self.serial)!r} stream, so it cannot "
                                "report a calibration")
        command_id = uuid.uuid4().hex
        self._calibration_messages.clear()
        self._send("calibrate", {"rest_s": rest_s, "mvc_s": mvc_s}, command_id)
        silence = CALIBRATION_SILENCE_S + self.timeout
        last_heard = time.monotonic()
        give_up = last_heard + rest_s + 2 * mvc_s + 10 * silence
        while True:
            self._check_open()
            self._poll_status()
            while self._calibration_messages:
                message = self._calibration_messages.popleft()
                if message.get("id") not in (None, command_id):
                    continue
                last_heard = time.monotonic()
                result = self._calibration_step(message["calibration"], progress)
                if result is not None:
                    return result
            now = time.monotonic()
            if now - last_heard > silence or now > give_up:
                raise TimeoutError(f"LSL device {self.serial!r} stopped reporting its "
                                   f"calibration (nothing for {now - last_heard:.1f} s)")
            time.sleep(0.02)

    def _calibration_step(self, body: object, progress: Progress | None
                          ) -> CalibrationResult | None:
        if not isinstance(body, dict):
            raise ProtocolError(f"calibration status must be an object, got {body!r}")
        if "error" in body:
            raise RuntimeError(f"LSL device {self.serial!r} could not calibrate: "
                               f"{body['error']}")
        if "result" in body:
            r = body["result"]
            try:
                return CalibrationResult(*(_number(k, r[k]) for k in
                                           ("env_max_b", "env_max_t", "theta_i", "width_i")))
            except (KeyError, TypeError):
                raise ProtocolError(f"calibration result lacks env_max_b, env_max_t, theta_i "
                                    f"or width_i: {r!r}") from None
        phase, fraction = body.get("phase"), body.get("fraction")
        if phase in CALIBRATION_PHASES and progress is not None:
            progress(str(phase), min(1.0, max(0.0, _number("fraction", fraction))))
        return None

    # --- lifetime ----------------------------------------------------------------------------

    def close(self) -> None:
        """Close the streams (the device sees its command stream go)."""
        self._closed = True
        for attr in ("_inlet", "_status"):
            inlet = getattr(self, attr, None)
            if inlet is not None:
                with contextlib.suppress(Exception):
                    inlet.close_stream()
            setattr(self, attr, None)
        self._outlet = None

    def __enter__(self) -> LslDevice:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
