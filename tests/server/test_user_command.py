"""`exotune user create`: the account, its care team (created when missing), the audit entries;
clear errors and nothing written when the input is wrong."""

from __future__ import annotations

import pytest
from srvkit import API, SECRET, TestClient, audit_rows, counts, login

from server.cli import main

PW = "a long password for the cli"


@pytest.fixture
def env(db_url, monkeypatch):
    monkeypatch.setenv("EXOTUNE_DATABASE_URL", db_url)
    monkeypatch.setenv("EXOTUNE_SECRET_KEY", SECRET)
    monkeypatch.setenv("NEW_USER_PW", PW)
    return monkeypatch


def create(*extra: str) -> int:
    return main(["user", "create", "--email", "ot.lee@clinic.example", "--role", "clinician",
                 "--password-env", "NEW_USER_PW", *extra])


def test_user_create_makes_the_account_and_the_team(env, app, capsys) -> None:
    assert create("--team", "Upper-limb clinic", "--name", "Sam Lee") == 0
    out = capsys.readouterr().out
    assert "created clinician ot.lee@clinic.example" in out and PW not in out
    with TestClient(app) as client:
        r = login(client, "ot.lee@clinic.example", PW)
        assert r.status_code == 200
        h = {"Authorization": f"Bearer {r.json()['access_token']}"}
        me = client.get(f"{API}/auth/me", headers=h).json()
        assert (me["role"], me["full_name"], me["is_active"]) == ("clinician", "Sam Lee", True)
        teams = client.get(f"{API}/care-teams", headers=h).json()
        assert [(t["name"], t["member_ids"]) for t in teams] == [("Upper-limb clinic",
                                                                  [me["id"]])]
    entries = [e for e in audit_rows(app.state.engine) if not e["action"].startswith("auth.")]
    assert [(e["action"], e["actor_email"]) for e in entries] == [
        ("user.create", "system"), ("team.create", "system"), ("team.member_add", "system")]


def test_user_create_joins_an_existing_team(env, app, world) -> None:
    before = counts(app.state.engine)
    assert create("--team", "Team A") == 0
    after = counts(app.state.engine)
    assert after["care_teams"] == before["care_teams"]
    assert after["care_team_members"] == before["care_team_members"] + 1
    with TestClient(app) as client:
        team = next(t for t in client.get(f"{API}/care-teams", headers=world.admin.headers)
                    .json() if t["name"] == "Team A")
    assert len(team["member_ids"]) == 3


def test_user_create_without_a_team(env, app) -> None:
    assert main(["user", "create", "--email", "ro@clinic.example", "--role", "viewer",
                 "--password-env", "NEW_USER_PW"]) == 0
    c = counts(app.state.engine)
    assert (c["users"], c["care_teams"], c["care_team_members"]) == (1, 0, 0)


@pytest.mark.parametrize(("setup", "args", "message"), [
    (lambda env: env.delenv("NEW_USER_PW"), (), "NEW_USER_PW"),
    (lambda env: env.setenv("NEW_USER_PW", ""), (), "NEW_USER_PW"),
    (lambda env: env.setenv("NEW_USER_PW", "short"), (), "password"),
    (lambda env: None, ("--email", "not-an-email"), "email"),
])
def test_user_create_refuses_bad_input_and_writes_nothing(env, app, capsys, setup, args,
                                                          message) -> None:
    setup(env)
    before = counts(app.state.engine)
    argv = ["user", "create", "--email", "x@clinic.example", "--role", "viewer",
            "--password-env", "NEW_USER_PW", "--team", "T"]
    argv += list(args)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and message in err
    assert "Traceback" not in err
    assert counts(app.state.engine) == before


def test_user_create_refuses_an_unknown_role(env, app) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["user", "create", "--email", "x@clinic.example", "--role", "root",
              "--password-env", "NEW_USER_PW"])
    assert exc.value.code == 2
    assert counts(app.state.engine)["users"] == 0


def test_user_create_refuses_an_existing_email_with_a_message(env, app, world,
                                                              capsys) -> None:
    before = counts(app.state.engine)
    code = main(["user", "create", "--email", world.clin_a.email.upper(), "--role", "viewer",
                 "--password-env", "NEW_USER_PW"])
    assert code == 2
    assert "exists" in capsys.readouterr().err
    assert counts(app.state.engine) == before
