"""The paper protocol as a background job: progress, results, figure, permissions, restart."""

from __future__ import annotations

import time
from datetime import UTC, datetime

from srvkit import API, TestClient, names_field

from server.experiments.models import Experiment

E = f"{API}/experiments"


def test_the_protocol_runs_in_the_background_with_progress_and_results(client, world,
                                                                       engine) -> None:
    r = client.post(E, headers=world.clin_a.headers, json={"patient_id": world.patient_a,
                                                          "patients": 1, "seed": 3})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["status"] == "queued" and job["profile_version"] == 1 and job["result"] is None
    seen = []
    t0 = time.monotonic()
    while True:
        job = client.get(f"{E}/{job['id']}", headers=world.view_a.headers).json()
        seen.append(job["progress"])
        if job["status"] in ("done", "failed"):
            break
        assert time.monotonic() - t0 < 120, job
        time.sleep(0.1)
    assert job["status"] == "done", job["error"]
    assert seen == sorted(seen) and job["progress"] == 1.0
    assert any(0 < p < 1 for p in seen)  # progress moved through the run
    result = job["result"]
    assert len(result["cells"]) == 18  # 2 muscles x 3 tasks x 3 scenarios
    assert {c["muscle"] for c in result["cells"]} == {"bicep", "tricep"}
    assert all(-1 <= c["r"] <= 1 for c in result["cells"] if c["r"] is not None)
    assert "| scenario | vertical | horizontal | push |" in result["tables_md"]
    assert result["population"]["n"] == 1 and len(result["population"]["summary"]) == 18
    png = client.get(job["figure_url"], headers=world.view_a.headers)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content.startswith(b"\x89PNG\r\n\x1a\n") and len(png.content) > 10_000
    listed = client.get(E, headers=world.view_a.headers, params={
        "patient_id": world.patient_a}).json()
    assert [j["id"] for j in listed] == [job["id"]]
    assert client.get(E, headers=world.clin_b.headers).json() == []
    assert client.get(f"{E}/{job['id']}", headers=world.clin_b.headers).status_code == 404


def test_bad_requests_change_nothing(client, world, engine) -> None:
    h = world.clin_a.headers
    for body, field in (({"patient_id": world.patient_b}, "patient_id"),
                        ({"patient_id": world.patient_a, "profile_version": 5},
                         "profile_version"),
                        ({"patient_id": world.patient_a, "patients": 101}, "patients"),
                        ({"patient_id": world.patient_a, "patients": True}, "patients"),
                        ({"patient_id": world.patient_a, "seed": -1}, "seed"),
                        ({"patient_id": world.patient_a, "speed": 2}, "speed")):
        r = client.post(E, headers=h, json=body)
        assert r.status_code == 422 and names_field(r, "body", field), (body, r.text)
    assert client.post(E, headers=world.view_a.headers,
                       json={"patient_id": world.patient_a}).status_code == 403
    assert client.get(E, headers=world.admin.headers).json() == []


def test_a_figure_before_the_end_is_a_conflict(client, world, engine) -> None:
    with engine.begin() as conn:
        conn.execute(Experiment.__table__.insert().values(
            patient_id=world.patient_a, profile_version=1, patients=0, seed=0,
            status="running", progress=0.5, error="", created_at=datetime.now(UTC)))
    r = client.get(f"{E}/1/figure.png", headers=world.clin_a.headers)
    assert r.status_code == 409 and "running" in r.json()["detail"]


def test_jobs_a_dead_process_left_read_interrupted(make_app, world, engine) -> None:
    with engine.begin() as conn:
        conn.execute(Experiment.__table__.insert().values(
            patient_id=world.patient_a, profile_version=1, patients=0, seed=0,
            status="running", progress=0.3, error="", created_at=datetime.now(UTC)))
    with TestClient(make_app()) as c:
        job = c.get(f"{E}/1", headers=world.clin_a.headers).json()
    assert job["status"] == "interrupted" and "stopped" in job["error"]
    assert job["finished_at"] is not None


def test_the_queue_is_bounded(client, world, engine, app) -> None:
    limit = app.state.settings.max_experiments
    with engine.begin() as conn:
        for _ in range(limit):
            conn.execute(Experiment.__table__.insert().values(
                patient_id=world.patient_a, profile_version=1, patients=0, seed=0,
                status="queued", progress=0.0, error="", created_at=datetime.now(UTC)))
    r = client.post(E, headers=world.clin_a.headers, json={"patient_id": world.patient_a})
    assert r.status_code == 409 and "EXOTUNE_MAX_EXPERIMENTS" in r.json()["detail"]
    assert len(client.get(E, headers=world.admin.headers).json()) == limit
