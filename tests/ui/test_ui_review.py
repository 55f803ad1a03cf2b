"""Session review: the replay's timing at 1x and 4x, its frames and events, without a
browser; then in headless Debian Chromium a recorded session replayed through the arm and
the plots, and exported as EDF+ and CSV."""

from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest
import uikit
from sqlalchemy import select

from clinic_ui.replay import FRAME_RATE_HZ, Player, Replay
from server.recordings.reader import ChunkInfo, RecordedEvent, Recording, read_recording
from server.sessions import service as session_service
from server.sessions.models import DeviceSession
from server.sessions.schemas import SessionStart, SimDeviceIn
from server.users.models import User
from sim_device import model as M

TIMEOUT_MS = 20_000
browser_only = pytest.mark.skipif(not uikit.chromium_available(),
                                  reason=f"no Chromium at {uikit.CHROMIUM} "
                                         "(scripts/ci_chromium.sh installs it)")
AT = datetime(2026, 1, 5, 9, 30, tzinfo=UTC)


def _event(t: float, kind: str, **data: Any) -> RecordedEvent:
    return RecordedEvent(t, AT, kind, data, 7)


def _recording(seconds: float = 10.0, rate: float = 1000.0, t0: float = 1.0,
               events: tuple[RecordedEvent, ...] = ()) -> Recording:
    """A simulated device's channels: t from t0 at ``rate``, the elbow angle rising 1°/s."""
    n = round(seconds * rate)
    data = np.zeros((n, len(M.CHANNELS)), dtype=np.float32)
    t = t0 + np.arange(1, n + 1) / rate
    data[:, M.C_T] = t
    data[:, M.C_THETA] = t - t0
    data[:, M.C_G_B] = data[:, M.C_G_T] = 10.0
    chunks = tuple(ChunkInfo(k, t0 + k, k * round(rate), round(rate))
                   for k in range(math.ceil(seconds)))
    return Recording(session_id=3, stream="device", patient_code="P-1", started_at=AT,
                     channels=M.CHANNELS, rate_hz=rate, data=data, t0=float(t[0]),
                     chunks=chunks, gaps=(), events=events)


def test_replay_keeps_the_live_frame_rate_and_device_times():
    replay = Replay.of(_recording(10.0))
    assert len(replay.t) == 10.0 * FRAME_RATE_HZ
    assert replay.duration == pytest.approx(10.0 - 0.01, abs=1e-4)
    np.testing.assert_allclose(np.diff(replay.t), 0.01, atol=1e-4)
    frame = replay.frame(0)
    assert frame["t"] == pytest.approx(1.01, abs=1e-5) and frame["replay"] is True
    assert frame["theta_deg"] == pytest.approx(0.01, abs=1e-5) and frame["gain_b"] == 10.0


def test_replay_at_1x_and_4x_runs_at_that_many_times_the_clock():
    slow, fast = Replay.of(_recording()), Replay.of(_recording())
    slow.play(100.0, 1.0)
    fast.play(100.0, 4.0)
    slow_frames, _ = slow.advance(102.0)
    fast_frames, _ = fast.advance(102.0)
    assert slow.position == pytest.approx(2.0) and fast.position == pytest.approx(8.0)
    # 100 frames per second of recording, whatever the speed: 4x hands over 4x as many.
    assert len(slow_frames) == pytest.approx(200, abs=1)
    assert len(fast_frames) == pytest.approx(800, abs=1)
    assert slow_frames[-1]["t"] <= slow.start_t + 2.0 < slow_frames[-1]["t"] + 0.011
    # Nothing is handed over twice, nothing skipped.
    more, _ = slow.advance(102.5)
    assert more[0]["t"] == pytest.approx(slow_frames[-1]["t"] + 0.01, abs=1e-5)


def test_speed_change_pause_stop_and_the_end():
    events = (_event(0.0, "start", settings={"mode": "dual", "movement_type": "both"},
                     tuner=True),
              _event(3.5, "marker", label="elbow pain", note=""),
              _event(4.5, "estop"), _event(6.5, "resume", mode="dual"),
              _event(11.02, "stop", reason="stopped"))
    replay = Replay.of(_recording(10.0, events=events))  # device time 1.01 to 11.0
    replay.play(0.0, 1.0)
    frames, got = replay.advance(1.0)
    assert [label for _, label in got] == ["session started"]
    replay.set_speed(4.0, 1.0)  # 1 s at 1x, then 1 s at 4x: 5 s in
    frames, got = replay.advance(2.0)
    assert replay.position == pytest.approx(5.0)
    assert [label for _, label in got] == ["marker: elbow pain", "E-STOP"]
    # The frames carry the mode the events set: standby between the e-stop and the resume.
    by_t = {round(f["t"], 2): f for f in frames}
    assert by_t[5.5]["mode"] == "standby" and by_t[5.5]["status"] == "standby"
    assert by_t[4.0]["mode"] == "dual" and by_t[4.0]["tuner"] is True
    replay.pause(2.0)
    assert replay.advance(50.0) == ([], [])  # paused: the clock runs, the replay does not
    assert replay.position == pytest.approx(5.0)
    replay.play(50.0)
    frames, got = replay.advance(51.0)  # still 4x: 4 s more
    assert replay.position == pytest.approx(9.0)
    assert [label for _, label in got] == ["resumed (dual)"]
    frames, got = replay.advance(60.0)
    assert not replay.playing and replay.finished
    assert replay.position == pytest.approx(replay.duration)
    assert [label for _, label in got] == ["session stopped"]  # after the last sample
    replay.rewind()
    assert replay.position == 0.0 and not replay.finished
    frames, got = replay.advance(61.0)
    assert frames == [] and got == []  # rewound and paused until played again


class _Sink:
    def __init__(self) -> None:
        self.batches: list[list[dict[str, Any]]] = []
        self.events: list[tuple[float, str]] = []
        self.lock = threading.Lock()

    def push(self, frames: list[dict[str, Any]]) -> None:
        with self.lock:
            self.batches.append(frames)

    def add_event(self, t: float, label: str) -> None:
        with self.lock:
            self.events.append((t, label))

    def played(self) -> float:
        with self.lock:
            return self.batches[-1][-1]["t"] - self.batches[0][0]["t"] if self.batches else 0.0


@pytest.mark.parametrize("speed", [1.0, 4.0])
def test_the_player_thread_plays_at_1x_and_4x_in_ticks(speed):
    sink = _Sink()
    player = Player(Replay.of(_recording(30.0)), sink)
    try:
        t0 = time.monotonic()
        player.play(speed)
        time.sleep(0.6)
        player.pause()
        wall = time.monotonic() - t0
        # The position comes from the clock: speed x (pause - play), however late the
        # ticks ran (a loaded machine delays them, not the replay's time).
        position = player.replay.position
        assert speed * 0.6 - 1e-6 <= position <= speed * wall + 1e-6, (position, wall)
        # Every frame up to there was handed over, once, in ticks no more often than 25/s.
        frames = [f for b in sink.batches for f in b]
        assert len(frames) == pytest.approx(position * FRAME_RATE_HZ, abs=1.01)
        assert len({f["t"] for f in frames}) == len(frames)
        assert sink.played() == pytest.approx(position, abs=0.011)
        assert 2 <= len(sink.batches) <= wall / 0.04 + 2
        # Paused: nothing more arrives.
        n = len(sink.batches)
        time.sleep(0.15)
        assert len(sink.batches) == n
    finally:
        player.close()


def test_the_player_stops_at_the_end_and_plays_again_from_the_start():
    sink = _Sink()
    player = Player(Replay.of(_recording(0.4)), sink)
    try:
        player.play(4.0)
        deadline = time.monotonic() + 5
        while player.replay.playing:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert player.replay.finished
        first = sum(len(b) for b in sink.batches)
        assert first == 40  # every frame of the 0.4 s, once
        player.play(4.0)  # a finished replay starts over
        deadline = time.monotonic() + 5
        while player.replay.playing:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert sum(len(b) for b in sink.batches) == 2 * first
    finally:
        player.close()


# --- in the browser -------------------------------------------------------------------------

#: Long enough that a 1x replay is still playing while the browser is looked at.
RECORD_S = 8.0


def _record(app: Any, patient_id: int) -> int:
    """A simulated session started and stopped through the session manager and service as
    the clinician, with a marker and a gain change half-way: its id."""
    mgr = app.state.session_manager
    with app.state.sessions() as db:
        user = db.scalar(select(User).where(User.email == "ot@ui.test"))
        row = mgr.start(db, user, SessionStart(patient_id=patient_id, device=SimDeviceIn(
            kind="sim", task="vertical", scenario="normal")), "127.0.0.1")
        sid = row.id
    time.sleep(RECORD_S / 2)
    with app.state.sessions() as db:
        user = db.scalar(select(User).where(User.email == "ot@ui.test"))
        row = db.get(DeviceSession, sid)
        session_service.add_marker(mgr, row, user, "elbow pain")
        session_service.change_settings(db, mgr, row, user, {"gain_bicep": 12.5},
                                        "felt sluggish", "127.0.0.1")
    time.sleep(RECORD_S / 2)
    with app.state.sessions() as db:
        user = db.scalar(select(User).where(User.email == "ot@ui.test"))
        mgr.stop(db, db.get(DeviceSession, sid), user, "127.0.0.1")
    return sid


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, uikit.World, int]]:
    with uikit.serve(tmp_path_factory.mktemp("ui-review")) as (running, world):
        yield running, world, _record(running.app, world.patient_a)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=uikit.CHROMIUM, args=uikit.CHROMIUM_ARGS,
                              timeout=TIMEOUT_MS)
        yield b
        b.close()


@pytest.fixture
def page(browser: Any) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1400, "height": 1000},
                                  accept_downloads=True)
    page = context.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    yield page
    context.close()


def _open(page: Any, url: str, email: str) -> None:
    uikit.login(page, url, email)
    uikit.choose(page, page.locator("body"), "Patient", "P-A1")
    page.get_by_text("Active profile").wait_for()
    page.get_by_role("tab", name="Review").click()
    page.get_by_text("Device sessions of").wait_for()


READOUT = re.compile(r"^t [\d.]+ s · elbow")
ELBOW = re.compile(r"elbow (-?[\d.]+)°")
POSITION = re.compile(r"^Replay of session #\d+: ([\d.]+) s of ([\d.]+) s · (\dx) · (\w+)")


def _press(page: Any, name: str) -> None:
    # force: Playwright's stability check waits for two equal animation frames, which come
    # slowly while software WebGL draws the arm; a replay would run on meanwhile.
    page.get_by_role("button", name=name, exact=True).click(force=True)


def _wait_for_elbow(page: Any, condition: str, before: float) -> None:
    """Until the readout's elbow angle ``a`` meets ``condition`` (JavaScript)."""
    page.wait_for_function(
        "([re, before]) => [...document.querySelectorAll('p')].some(p => {"
        "  const m = p.innerText.match(new RegExp(re));"
        f"  if (!m) return false; const a = Number(m[1]); return {condition}; }})",
        arg=[ELBOW.pattern, before], polling=50)


def _position(page: Any) -> tuple[float, float, str, str]:
    text = page.get_by_text(POSITION).inner_text()
    m = POSITION.match(text)
    assert m, text
    return float(m[1]), float(m[2]), m[3], m[4]


@browser_only
def test_a_recorded_session_replays_at_1x_and_4x_and_exports_edf(served, page, tmp_path):
    running, _, sid = served
    _open(page, running.url, "ot@ui.test")
    picked = uikit.dropdown_value(page.locator("body"), "Recorded session")
    assert picked.startswith(f"#{sid} · stopped"), picked
    page.get_by_text(f"Session #{sid}", exact=False).wait_for()
    page.get_by_text("End reason: stopped by ot@ui.test").wait_for()

    # 1x: the readout (from the frames the arm is posed by), the arm and the plots move.
    # The first play builds the plots and the arm, which the browser takes a while to draw:
    # stop it and play again from the start.
    _press(page, "1x")
    page.get_by_text("· 1x · playing").wait_for()
    page.get_by_text(READOUT).wait_for()
    _press(page, "Stop")
    page.get_by_text("0.0 s of", exact=False).wait_for()
    _press(page, "1x")
    page.get_by_text("· 1x · playing").wait_for()
    # Paused while the elbow flexes, then again once it has turned 10° more: two poses.
    _wait_for_elbow(page, "a > 40", 0.0)
    _press(page, "Pause")
    page.get_by_text("· 1x · paused").wait_for()
    first, duration, _, _ = _position(page)
    assert 0.5 < first < duration
    plot_box = page.locator(".uplot").first.bounding_box()
    # Regions of the page, not elements: viser redraws a plot's elements as data arrive.
    scene_box = {"x": 0, "y": 150, "width": 900, "height": 800}  # the 3D view
    before = (page.get_by_text(READOUT).inner_text(), page.screenshot(clip=plot_box),
              page.screenshot(clip=scene_box))
    page.wait_for_timeout(500)
    assert _position(page)[0] == first  # paused stays put
    _press(page, "1x")
    page.get_by_text("· 1x · playing").wait_for()
    _wait_for_elbow(page, "Math.abs(a - before) > 10",
                    float(ELBOW.search(before[0])[1]))
    _press(page, "Pause")
    page.get_by_text("· 1x · paused").wait_for()
    second = _position(page)[0]
    assert second > first
    after = (page.get_by_text(READOUT).inner_text(), page.screenshot(clip=plot_box),
             page.screenshot(clip=scene_box))
    assert after[0] != before[0]
    assert after[1] != before[1]  # the plots moved on
    assert after[2] != before[2]  # the arm turned in the 3D view
    _press(page, "Stop")
    page.get_by_text("0.0 s of", exact=False).wait_for()

    # 4x from the start: done in about a quarter of the recording's length.
    t0 = time.monotonic()
    _press(page, "4x")
    page.get_by_text("· 4x · playing").wait_for()
    page.get_by_text("· 4x · finished").wait_for()
    took = time.monotonic() - t0
    assert took < 0.75 * duration, (took, duration)
    assert _position(page)[0] == pytest.approx(duration, abs=0.01)
    # The recording's events became plot events, in the live plots' words, with who.
    events = page.get_by_text("Events (dotted lines on the plots)", exact=False)
    events.wait_for()
    listed = events.inner_text()
    assert "marker: elbow pain · ot@ui.test" in listed
    assert re.search(r"gains [\d.]+/0\.2 → 12\.5/0\.2 · ot@ui\.test", listed), listed
    assert "session stopped" in listed

    # EDF+ to the browser, read back with edfio.
    import edfio

    page.get_by_text("Export the recording", exact=True).click()
    with page.expect_download() as download:
        page.get_by_role("button", name="Download EDF+").click()
    name = download.value.suggested_filename
    assert re.fullmatch(rf"P-A1_session{sid}_\d{{8}}T\d{{6}}Z\.edf", name), name
    path = tmp_path / name
    download.value.save_as(path)
    edf = edfio.read_edf(path)
    labels = [s.label for s in edf.signals]
    assert "Elbow angle" in labels and "Pressure biceps" in labels
    angle = edf.signals[labels.index("Elbow angle")]
    assert angle.sampling_frequency == 1000.0
    assert len(angle.data) >= duration * 1000
    texts = [a.text for a in edf.annotations]
    assert any(t.startswith("marker ") and "elbow pain" in t for t in texts), texts
    with page.expect_download() as download:
        page.get_by_role("button", name="Download CSV").click()
    csv_path = tmp_path / download.value.suggested_filename
    download.value.save_as(csv_path)
    from server.recordings.export import read_csv

    table = read_csv(csv_path)
    assert table.meta["session_id"] == str(sid)
    with running.app.state.sessions() as db:
        recorded = read_recording(db, sid)
    assert table.data.shape[0] == recorded.n_samples
    np.testing.assert_array_equal(table.data, recorded.data)  # exact float32, as stored


@browser_only
def test_a_viewer_replays_and_exports(served, page):
    running, _, sid = served
    _open(page, running.url, "viewer@ui.test")
    assert uikit.dropdown_value(page.locator("body"), "Recorded session").startswith(f"#{sid} · ")
    _press(page, "4x")
    page.get_by_text("· 4x · finished").wait_for()
    page.get_by_text("Export the recording", exact=True).click()
    with page.expect_download() as download:
        page.get_by_role("button", name="Download EDF+").click()
    assert download.value.suggested_filename.startswith(f"P-A1_session{sid}_")
