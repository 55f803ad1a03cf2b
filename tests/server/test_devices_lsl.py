"""The live device over LSL, end to end: publishers in other processes, LslDevice and discover here.

Every process gets LSLAPICFG = the shipped machine-scope configuration, so nothing leaves
loopback. Serials carry this process id: other test runs on the machine cannot collide.
"""

from __future__ import annotations

import argparse
import configparser
import csv
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import server.devices

CONFIG = Path(server.devices.__file__).with_name("lsl_api.cfg")
# Before the first LSL call in this process: liblsl reads its configuration once.
os.environ["LSLAPICFG"] = str(CONFIG)

from server.devices import commands  # noqa: E402
from server.devices.base import DeviceLost  # noqa: E402
from server.devices.lsl import (  # noqa: E402
    CONFIG_PATH,
    DeviceNotFound,
    LslDevice,
    ProtocolError,
    decode_command,
    discover,
    encode_command,
    stream_ranges,
    use_local_lsl_config,
    write_ranges,
)
from server.devices.publish import (  # noqa: E402
    SIM_CHANNELS,
    _RecordingRows,
    default_replay_serial,
    read_recording,
    with_codes,
)
from sim_device.model import CHANNELS, MODES, MOVEMENTS  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PID = os.getpid()
START_TIMEOUT = 30.0  # a loaded 2-core machine imports numpy, scipy and numba slowly


class Publisher:
    """A device publisher in its own process, its output collected by a thread."""

    def __init__(self, *args: str) -> None:
        env = {**os.environ, "LSLAPICFG": str(CONFIG), "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "server.devices.commands", "device", *args], cwd=ROOT,
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.output.append(line)
            self.lines.put(line)

    def wait_for(self, text: str, timeout: float = START_TIMEOUT) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.proc.poll() is not None and self.lines.empty():
                    break
                continue
            if text in line:
                return line
        raise AssertionError(f"publisher never printed {text!r}; output:\n"
                             + "".join(self.output))

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode


@contextmanager
def publishing(*args: str, ready: str = "publishing") -> Iterator[Publisher]:
    pub = Publisher(*args)
    try:
        pub.wait_for(ready)
        yield pub
    finally:
        pub.stop()


def sim_args(serial: str, *extra: str) -> tuple[str, ...]:
    return ("sim", "--lsl", "--serial", serial, "--duration", "120", *extra)


@pytest.fixture(scope="module")
def sim_serial() -> Iterator[str]:
    serial = f"test-{PID}-sim"
    with publishing(*sim_args(serial, "--task", "vertical", "--scenario", "normal")):
        yield serial


@pytest.fixture
def device(sim_serial: str) -> Iterator[LslDevice]:
    d = LslDevice(sim_serial, timeout=10.0)
    try:
        yield d
    finally:
        d.close()


def col(d: LslDevice, name: str) -> int:
    return d.channels.index(name)


def read_until(d: LslDevice, ok, timeout: float = 2.0) -> np.ndarray:
    """Read like a session loop (every 10 ms) until the last row satisfies ``ok``."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        rows = d.read(10)
        if len(rows):
            last = rows[-1]
            if ok(last):
                return last
        time.sleep(0.01)
    raise AssertionError(f"condition not met within {timeout} s; last row {last}")


# --- configuration ---------------------------------------------------------------------------

def test_shipped_config_keeps_discovery_on_this_machine():
    assert CONFIG_PATH == CONFIG and CONFIG.is_file()
    cfg = configparser.ConfigParser(comment_prefixes=(";",))
    cfg.read(CONFIG)
    assert cfg["multicast"]["ResolveScope"] == "machine"
    assert cfg["multicast"]["MachineAddresses"] == "{127.0.0.1}"
    assert cfg["multicast"]["ListenAddress"] == "127.0.0.1"
    assert "ResolveScope" not in cfg["lab"] if cfg.has_section("lab") else True


def test_use_local_config_respects_a_set_variable(monkeypatch):
    assert use_local_lsl_config() == CONFIG
    monkeypatch.setenv("LSLAPICFG", "/etc/lab/lsl_api.cfg")
    assert use_local_lsl_config() == Path("/etc/lab/lsl_api.cfg")
    assert use_local_lsl_config(override=True) == CONFIG
    assert os.environ["LSLAPICFG"] == str(CONFIG)


def test_config_is_set_on_import_and_a_missing_file_is_refused():
    code = ("import os; import server.devices.lsl as l; print(os.environ['LSLAPICFG']); "
            "os.environ['LSLAPICFG'] = '/nonexistent/lsl_api.cfg'\n"
            "try:\n    l.discover(0.1)\nexcept FileNotFoundError as e:\n    print('refused', e)")
    env = {k: v for k, v in os.environ.items() if k != "LSLAPICFG"}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, text=True,
                         capture_output=True, timeout=60)
    lines = out.stdout.splitlines()
    assert lines[0] == str(CONFIG), out.stderr
    assert lines[1].startswith("refused LSLAPICFG='/nonexistent/lsl_api.cfg'"), out.stdout


# --- protocol, without streams ---------------------------------------------------------------

def test_commands_encode_and_decode():
    for name, value in [("gains", [3.0, 12.0]), ("mode", "bicep"), ("thresholds", [10, 40]),
                        ("movement_type", "constant"), ("k_p", 1.5),
                        ("calibrate", {"rest_s": 2.0, "mvc_s": 3.0})]:
        c = decode_command(encode_command(name, value, "abc"))
        assert (c.name, c.id) == (name, "abc")
    assert decode_command('{"gains": [1, 2]}').value == (1.0, 2.0)
    assert decode_command('{"calibrate": {}}').value == {"rest_s": 3.0, "mvc_s": 3.0}


@pytest.mark.parametrize(("text", "match"), [
    ("nonsense", "must be a JSON object"),
    ("[1, 2]", "must be a JSON object"),
    ('{"gains": [1]}', "gains must be a list of two numbers"),
    ('{"gains": [1, NaN]}', r"gains\[1\] must be a finite number"),
    ('{"mode": "turbo"}', "unknown mode 'turbo'; it is one of standby"),
    ('{"movement_type": 3}', "unknown movement type 3"),
    ('{"fly": 1}', "unknown command 'fly'"),
    ('{"mode": "dual", "gains": [1, 2]}', "exactly one of"),
    ('{"calibrate": {"rest_s": 0.5}}', r"calibrate.rest_s must be at least 1 s"),
    ('{"calibrate": {"sleep_s": 2}}', "calibrate takes rest_s and mvc_s, not sleep_s"),
    ('{"mode": "dual", "id": 5}', "command id must be a string"),
])
def test_malformed_commands_are_named(text, match):
    with pytest.raises(ProtocolError, match=match):
        decode_command(text)


def test_with_codes_adds_mode_movement_and_latched():
    rows = np.zeros((5, len(CHANNELS)))
    rows[:, CHANNELS.index("moving")] = [0, 1, 0, -1, 0]
    out = with_codes(rows, "tricep", "exponential", "tricep")
    assert out.shape == (5, len(SIM_CHANNELS))
    assert (out[:, -3] == MODES.index("tricep")).all()
    assert (out[:, -2] == MOVEMENTS.index("exponential")).all()
    assert out[:, -1].tolist() == [-1, 1, 1, -1, -1]
    assert with_codes(rows[:0], "dual", "constant", None).shape == (0, len(SIM_CHANNELS))


def test_bad_serials_and_timeouts_are_refused_before_any_network_call():
    with pytest.raises(ValueError, match="device serial must be"):
        LslDevice("has space")
    with pytest.raises(ValueError, match="device serial must be"):
        LslDevice("quote'd")
    with pytest.raises(ValueError, match="timeout must be a positive number"):
        LslDevice("ok", timeout=0)
    with pytest.raises(ValueError, match="timeout must be a positive number"):
        discover(float("nan"))


# --- recordings ------------------------------------------------------------------------------

def write_recording(path: Path, rows: int = 600) -> np.ndarray:
    """A recording as an export would write it: comments, names, units, text columns."""
    from server.devices.sim import SimDevice

    data = SimDevice(realtime_calibration=False).read(rows)
    with path.open("w", newline="") as f:
        f.write("# exotune recording\n# rate_hz: 1000\n")
        w = csv.writer(f)
        names = ["t", "mode", "movement_type", "status", *CHANNELS[1:], "faults"]
        w.writerow(names)
        w.writerow(["s", "", "", "", *(["a.u."] * (len(CHANNELS) - 1)), ""])
        for r in data:
            w.writerow([f"{r[0]:.6f}", "dual", "constant", "holding",
                        *(f"{v:.9g}" for v in r[1:]), ""])
    return data


def test_read_recording_understands_the_export_layout(tmp_path):
    path = tmp_path / "session 12.csv"
    write_recording(path, rows=50)
    rec = read_recording(path)
    assert rec.rows == 50 and rec.rate_hz == 1000.0 and rec.header_lines == 2
    assert rec.channels[0] == "t" and "status" not in rec.channels
    assert "faults" not in rec.channels and "mode" not in rec.channels
    assert {"mode_code", "movement_code", "latched"} <= set(rec.channels)
    assert rec.units["t"] == "s" and rec.metadata["rate_hz"] == "1000"
    assert default_replay_serial(path) == "replay-session-12"


@pytest.mark.parametrize(("content", "match"), [
    ("", "no header line"),
    ("# only a comment\n", "no header line"),
    ("x,y\n1,2\n", "no 't' column"),
    ("t,t\n1,2\n", "repeats columns t"),
    ("t,a\n0.0,1\n0.001\n", "has 1 cells, the header names 2"),
    ("t,a\n0.0,1\n-0.5,2\n", "t goes back at sample 2"),
    ("t,a\n0.0,1\nnope,2\n", "sample 2 has t='nope'"),
    ("t,a\n", "has no samples"),
])
def test_bad_recordings_are_refused_by_what_is_wrong(tmp_path, content, match):
    path = tmp_path / "r.csv"
    path.write_text(content)
    with pytest.raises(ValueError, match=match):
        read_recording(path)


def write_export(path: Path, rows: int = 400) -> np.ndarray:
    """A recording CSV exactly as server.recordings.export writes it."""
    export = pytest.importorskip("server.recordings.export")
    from server.devices.sim import SimDevice
    from server.recordings.reader import ChunkInfo, Recording

    data = SimDevice(realtime_calibration=False).read(rows).astype(np.float32)
    rec = Recording(session_id=1, stream="device", patient_code="P-1",
                    started_at=datetime.now(UTC), channels=CHANNELS, rate_hz=1000.0,
                    data=data, t0=float(data[0, 0]), chunks=(ChunkInfo(0, float(data[0, 0]),
                                                                       0, rows),),
                    gaps=(), events=())
    path.write_text("".join(export.iter_csv(rec)))
    return data


def test_read_recording_understands_the_server_export(tmp_path):
    path = tmp_path / "export.csv"
    write_export(path, rows=120)
    rec = read_recording(path)
    assert rec.rows == 120 and rec.rate_hz == 1000.0 and rec.header_lines == 1
    assert rec.channels == (*CHANNELS, "mode_code", "movement_code", "latched")
    assert rec.units["emg_raw_b"] == "MVC" and rec.units["t"] == "s"
    assert rec.metadata["patient_code"] == "P-1"


def test_recording_rows_convert_text_and_loop(tmp_path):
    path = tmp_path / "tiny.csv"
    path.write_text("# made by hand\nt [s],mode,movement_type,moving,dominant,status\n"
                    "0.0,bicep,constant,0,bicep,holding\n0.5,tricep,exponential,-1,,x\n"
                    "1.0,dual,constant,0,tricep,y\n")
    rec = read_recording(path)
    assert rec.rate_hz == 2.0 and rec.units == {"t": "s"}
    assert rec.channels == ("t", "mode_code", "movement_code", "moving", "dominant",
                            "latched")
    rows = _RecordingRows(rec, loop=True, mode="dual", movement="proportional").take(7)
    assert rows[:, 0].tolist() == [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    assert rows[:3, 1].tolist() == [1.0, 2.0, 3.0]  # MODES codes
    assert rows[:3, 2].tolist() == [0.0, 2.0, 0.0]  # MOVEMENTS codes
    assert rows[:3, 4].tolist() == [1.0, 0.0, -1.0]
    assert rows[:, 5].tolist() == [0.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0]
    once = _RecordingRows(rec, loop=False, mode="dual", movement="proportional")
    assert once.take(10).shape == (3, 6) and once.take(10) is None


def test_missing_recording_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"recording .*nothing.csv does not exist"):
        read_recording(tmp_path / "nothing.csv")


# --- end to end ------------------------------------------------------------------------------

def test_missing_serial_is_a_clear_error():
    start = time.monotonic()
    with pytest.raises(DeviceNotFound, match=rf"no LSL device with serial 'nobody-{PID}'"):
        LslDevice(f"nobody-{PID}", timeout=0.5)
    assert time.monotonic() - start < 3.0


@contextmanager
def raw_outlet(serial: str, labels: list[str]) -> Iterator[None]:
    """A device stream that breaks the protocol, published from this process."""
    import pylsl

    info = pylsl.StreamInfo(f"exotune-device-{serial}", "EXO", len(labels), 1000.0,
                            pylsl.cf_float32, serial)
    info.set_channel_labels(labels)
    outlet = pylsl.StreamOutlet(info)
    stop = threading.Event()

    def pump() -> None:
        while not stop.wait(0.01):
            outlet.push_chunk(np.zeros((10, len(labels)), dtype=np.float32))

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(5)


def test_a_stream_without_the_required_channels_is_refused():
    serial = f"test-{PID}-nocodes"
    with raw_outlet(serial, ["t", "theta_deg"]), pytest.raises(
            ProtocolError, match=rf"device '{serial}' streams no mode_code, movement_code"):
        LslDevice(serial, timeout=5.0)


def test_a_device_that_does_not_listen_for_commands_is_refused():
    serial = f"test-{PID}-deaf"
    start = time.monotonic()
    with raw_outlet(serial, ["t", "mode_code", "movement_code"]), pytest.raises(
            ProtocolError, match=rf"'{serial}' streams but did not subscribe to "
                                 rf"'exotune-command-{serial}'"):
        LslDevice(serial, timeout=1.5)
    assert time.monotonic() - start < 5.0


def test_discovery_finds_the_publisher(sim_serial):
    found = {d.serial: d for d in discover(1.0)}
    assert sim_serial in found
    info = found[sim_serial]
    assert info.name == f"exotune-device-{sim_serial}"
    assert info.channels == SIM_CHANNELS and info.rate_hz == 1000.0 and info.hostname
    assert info.as_dict()["channels"] == list(SIM_CHANNELS)


def test_list_command_prints_the_devices(sim_serial, capsys):
    parser = argparse.ArgumentParser()
    commands.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["device", "list", "--json", "--timeout", "1"])
    assert args.handler(args) == 0
    listed = json.loads(capsys.readouterr().out)
    assert sim_serial in [d["serial"] for d in listed]


def test_cli_requires_lsl_and_checks_its_arguments(capsys):
    parser = argparse.ArgumentParser()
    commands.register(parser.add_subparsers(dest="command"))
    for argv, match in [(["device", "sim", "--serial", "x"], "required: --lsl"),
                        (["device", "sim", "--lsl"], "required: --serial"),
                        (["device", "sim", "--lsl", "--serial", "x", "--scenario", "brave"],
                         "invalid choice: 'brave'"),
                        (["device", "sim", "--lsl", "--serial", "x", "--seed", "-2"],
                         "must be >= 0"),
                        (["device", "replay", "f.csv", "--lsl", "--duration", "0"],
                         "must be a positive number")]:
        with pytest.raises(SystemExit):
            parser.parse_args(argv)
        assert match in capsys.readouterr().err


def test_reads_rows_at_the_device_rate(device):
    assert device.kind == "lsl" and device.rate_hz == 1000.0
    assert device.channels == SIM_CHANNELS
    assert device.mode == "dual" and device.movement_type == "proportional"
    device.read(0)  # what was buffered while connecting
    t = col(device, "t")
    got, slowest = [], 0.0
    start = time.monotonic()
    while time.monotonic() - start < 2.0:
        before = time.monotonic()
        rows = device.read(10)
        slowest = max(slowest, time.monotonic() - before)
        got.append(rows)
        time.sleep(0.01)
    rows = np.concatenate([*got, device.read(10)])
    elapsed = time.monotonic() - start
    rate = len(rows) / elapsed
    print(f"\nLSL read rate: {rate:.0f} rows/s over {elapsed:.2f} s; slowest read "
          f"{slowest * 1e3:.1f} ms")
    assert 900 <= rate <= 1100, rate
    assert slowest < 0.05  # read never waits for data
    assert np.allclose(np.diff(rows[:, t]), 0.001, atol=1e-9)  # no row lost or repeated
    assert np.isfinite(rows).all()


def test_commands_change_the_publisher(device):
    device.read(0)
    g_b, g_t = col(device, "gain_b"), col(device, "gain_t")
    th_b, th_t = col(device, "threshold_b"), col(device, "threshold_t")
    mode, move = col(device, "mode_code"), col(device, "movement_code")
    try:
        sent = time.monotonic()
        device.set_gains(3.5, 12.0)
        device.set_thresholds(15.0, 25.0)
        device.set_mode("bicep")
        device.set_movement_type("constant")
        device.set_kp(2.0)
        assert device.mode == "bicep"  # commanded, until the rows confirm it
        read_until(device, lambda r: (r[g_b], r[g_t], r[th_b], r[th_t], r[mode], r[move])
                   == (3.5, 12.0, 15.0, 25.0, 1.0, 0.0))
        latency = time.monotonic() - sent
        print(f"\ncommand to row: {latency * 1e3:.0f} ms")
        assert latency < 0.5
        assert device.mode == "bicep" and device.movement_type == "constant"
        device.set_gains(50.0, 0.01)  # clamped to the device range
        read_until(device, lambda r: (r[g_b], r[g_t]) == (20.0, 0.2))
        with pytest.raises(ValueError, match="unknown mode 'turbo'"):
            device.set_mode("turbo")
        with pytest.raises(ValueError, match="bicep gain must be a finite number"):
            device.set_gains(float("nan"), 1.0)
        with pytest.raises(ValueError, match="tricep threshold must be in"):
            device.set_thresholds(20.0, 120.0)
        assert not device.errors
    finally:
        device.set_gains(10.0, 10.0)
        device.set_thresholds(20.0, 20.0)
        device.set_mode("dual")
        device.set_movement_type("proportional")
        read_until(device, lambda r: r[mode] == 3.0 and r[g_b] == 10.0)


def test_calibration_over_lsl(device):
    device.read(0)
    seen: list[tuple[str, float]] = []
    start = time.monotonic()
    cal = device.calibrate(lambda p, f: seen.append((p, f)), rest_s=1.0, mvc_s=1.0)
    took = time.monotonic() - start
    print(f"\ncalibration over LSL: {took:.2f} s for 3 s of phases")
    assert 2.8 <= took < 6.0
    assert cal.env_max_b > 0 and cal.env_max_t > 0 and cal.width_i > 0
    phases = [p for p, _ in seen]
    assert phases == sorted(phases, key=["rest", "bicep", "tricep"].index)
    assert {p for p, f in seen if f == 1.0} == {"rest", "bicep", "tricep"}
    assert len(seen) >= 25  # every 0.1 s
    row = read_until(device, lambda r: True, timeout=1.0)  # streaming again
    assert row[col(device, "mode_code")] == MODES.index("dual")
    assert device.mode == "dual"


def test_killed_publisher_raises_device_lost_quickly():
    serial = f"test-{PID}-kill"
    with publishing(*sim_args(serial)) as pub:
        d = LslDevice(serial, timeout=10.0)
        try:
            read_until(d, lambda r: True)
            pub.proc.send_signal(signal.SIGKILL)
            killed = time.monotonic()
            lost_after, message = None, ""
            while time.monotonic() - killed < 5.0:
                try:
                    d.read(10)
                except DeviceLost as exc:
                    lost_after, message = time.monotonic() - killed, str(exc)
                    break
                time.sleep(0.005)
            print(f"\nDeviceLost {lost_after and lost_after * 1e3:.0f} ms after kill -9")
            assert lost_after is not None, "no DeviceLost within 5 s of kill -9"
            assert lost_after <= 1.0
            assert serial in message
            with pytest.raises(DeviceLost):
                d.read(10)
            with pytest.raises(DeviceLost):
                d.set_mode("standby")
        finally:
            d.close()
        assert pub.proc.wait(5) == -signal.SIGKILL


def test_second_publisher_with_the_same_serial_is_refused(sim_serial):
    other = Publisher(*sim_args(sim_serial))
    try:
        assert other.proc.wait(START_TIMEOUT) == 2
    finally:
        other.stop()
    assert "already published" in "".join(other.output)


def test_replay_over_lsl(tmp_path):
    path = tmp_path / "rec.csv"
    data = write_export(path, rows=400)
    serial = f"test-{PID}-replay"
    with publishing("replay", str(path), "--lsl", "--serial", serial, "--loop") as pub:
        d = LslDevice(serial, timeout=10.0)
        try:
            assert d.rate_hz == 1000.0
            assert d.channels == (*CHANNELS, "mode_code", "movement_code", "latched")
            assert d.mode == "dual" and d.movement_type == "proportional"
            rows = [d.read(0)]
            deadline = time.monotonic() + 3.0
            while sum(map(len, rows)) < 900 and time.monotonic() < deadline:
                time.sleep(0.02)
                rows.append(d.read(10))
            got = np.concatenate(rows)
            assert len(got) >= 900  # more than two times round the 400-row recording
            t = got[:, 0]
            assert (np.diff(t) > 0).all()  # looping keeps time increasing
            theta = d.channels.index("theta_deg")
            start = int(np.argmin(np.abs(t - data[0, 0])))
            assert np.allclose(got[start:start + 400, theta], data[:, 1], rtol=1e-6)
            d.set_gains(5.0, 5.0)
            deadline = time.monotonic() + 2.0
            while not d.errors and time.monotonic() < deadline:
                d.read(10)
                time.sleep(0.01)
            assert "cannot apply gains" in d.errors[0]
            with pytest.raises(RuntimeError, match="cannot be calibrated"):
                d.calibrate(rest_s=1.0, mvc_s=1.0)
        finally:
            d.close()
        assert pub.stop() == 0
    assert "stopped after" in "".join(pub.output)


def test_replay_ends_by_itself_without_loop(tmp_path):
    path = tmp_path / "short.csv"
    write_recording(path, rows=300)
    serial = f"test-{PID}-once"
    with publishing("replay", str(path), "--lsl", "--serial", serial) as pub:
        assert pub.proc.wait(START_TIMEOUT) == 0
    assert "stopped after 300 rows" in "".join(pub.output)


# --- full scales (the sensor watchdog's saturation) -----------------------------------------


def _info(labels: list[str]) -> Any:
    import pylsl

    info = pylsl.StreamInfo(f"exotune-device-test-{PID}-fs", "EXO", len(labels), 1000.0,
                            pylsl.cf_double64, f"test-{PID}-fs")
    info.set_channel_labels(labels)
    return info


def test_full_scales_round_trip_through_the_stream_desc() -> None:
    info = _info(["t", "emg_raw_b", "pressure_b_v"])
    write_ranges(info, ("t", "emg_raw_b", "pressure_b_v"),
                 {"emg_raw_b": (-5.0, 5.0), "pressure_b_v": (-10.0, 10.0)})
    assert stream_ranges(info) == {"emg_raw_b": (-5.0, 5.0), "pressure_b_v": (-10.0, 10.0)}
    with pytest.raises(ValueError, match="channels the stream has not: theta_deg"):
        write_ranges(_info(["t"]), ("t",), {"theta_deg": (0.0, 1.0)})


@pytest.mark.parametrize(("lo", "hi"), [("1", ""), ("", "2"), ("a", "2"), ("3", "3"),
                                        ("5", "-5"), ("nan", "1"), ("-inf", "1")])
def test_a_malformed_full_scale_is_refused_by_channel(lo: str, hi: str) -> None:
    info = _info(["t", "emg_raw_b"])
    ch = info.desc().child("channels").child("channel").next_sibling()
    if lo:
        ch.append_child_value("min", lo)
    if hi:
        ch.append_child_value("max", hi)
    with pytest.raises(ProtocolError, match=r"channel 'emg_raw_b' declares a full scale"):
        stream_ranges(info)


def test_the_simulated_device_declares_its_daq_range_over_lsl(device: LslDevice) -> None:
    from sim_device.params import ModelParams

    r = ModelParams().daq_range_v
    assert device.sensor_ranges == {"pressure_b_v": (-r, r), "pressure_t_v": (-r, r)}
