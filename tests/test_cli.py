"""The exotune command line: fuzzy eval/check/convert/plot and the demo."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest

import core_fuzzy as cf
from server.cli import main


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_eval_prints_inputs_and_output_at_full_precision(tmp_path, capsys, f_ed) -> None:
    pts = write(tmp_path, "p.csv", "G_d,I_h\n10,0.5\n1.0,1\n20.0,0.0\n3.3,0.123456789\n")
    code, out, _ = run(capsys, "fuzzy", "eval", "preset:f_Ed", "--points", str(pts))
    assert code == 0
    rows = list(csv.reader(io.StringIO(out)))
    assert rows[0] == ["I_h", "G_d", "delta"]
    for row in rows[1:]:
        i_h, g_d, y = map(float, row)
        assert y == f_ed.evaluate(i_h, g_d)  # bit-exact: repr round-trips
    assert len(rows) == 5


@pytest.mark.parametrize(("text", "needle"), [
    ("I_h\n0.5\n", "missing input column(s) G_d"),
    ("I_h,G_d,foo\n0.5,1,2\n", "unknown column(s) foo"),
    ("I_h,G_d\n0.5,abc\n", "line 2, column G_d: 'abc' is not a number"),
    ("I_h,G_d\n0.5,1\n0.5,nan\n", "line 3, column G_d: 'nan' is not a finite number"),
    ("I_h,G_d\n0.5\n", "line 2: 1 values, expected 2"),
    ("", "empty"),
])
def test_eval_rejects_bad_points_with_line_and_column(tmp_path, capsys, text, needle) -> None:
    pts = write(tmp_path, "p.csv", text)
    code, out, err = run(capsys, "fuzzy", "eval", "preset:f_Ed", "--points", str(pts))
    assert code == 2 and out == ""
    assert needle in err


def test_eval_missing_file_and_unknown_preset(tmp_path, capsys) -> None:
    code, _, err = run(capsys, "fuzzy", "eval", "preset:f_Ed", "--points",
                       str(tmp_path / "nope.csv"))
    assert code == 2 and "cannot read" in err
    code, _, err = run(capsys, "fuzzy", "eval", "preset:f_X", "--points", str(tmp_path))
    assert code == 2 and "unknown preset 'f_X'" in err


def test_check_presets_exit_zero(capsys) -> None:
    code, out, _ = run(capsys, "fuzzy", "check", "preset:f_Eo")
    assert code == 0 and "f_Eo: 0 error(s), 3 warning(s)" in out


def test_check_exits_one_on_errors_and_prints_json(tmp_path, capsys) -> None:
    spec = cf.preset("f_Ed")
    bad = spec.model_copy(update={"rules": [*spec.rules, spec.rules[0].model_copy(
        update={"then": "decrease"})]})
    path = write(tmp_path, "bad.json", bad.model_dump_json(by_alias=True))
    code, out, _ = run(capsys, "fuzzy", "check", str(path))
    assert code == 1 and "error: consistency [rule 7]" in out
    code, out, _ = run(capsys, "fuzzy", "check", str(path), "--json")
    assert code == 1
    findings = json.loads(out)
    assert findings[0]["severity"] == "error" and findings[0]["rule"] == 7


@pytest.mark.parametrize("ext", ["fis", "fcl", "fll", "json"])
def test_convert_round_trips_the_evaluation(tmp_path, capsys, ext, f_eo) -> None:
    target = tmp_path / f"f_Eo.{ext}"
    code, _, err = run(capsys, "fuzzy", "convert", "preset:f_Eo", str(target))
    assert code == 0, err
    back = cf.load(target)
    I, D = np.meshgrid(np.linspace(0, 1, 21), np.linspace(-100, 100, 41))
    assert np.max(np.abs(back.evaluate_batch(I, D) - f_eo.evaluate_batch(I, D))) <= 1e-12


def test_convert_rejects_unknown_extension(tmp_path, capsys) -> None:
    code, _, err = run(capsys, "fuzzy", "convert", "preset:f_Eo", str(tmp_path / "x.xlsx"))
    assert code == 2 and "xlsx" in err


def test_plot_writes_pngs(tmp_path, capsys) -> None:
    code, _, _ = run(capsys, "fuzzy", "plot", "preset:f_Ed", "--out", str(tmp_path))
    assert code == 0
    for name in ("f_Ed_memberships.png", "f_Ed_surface.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_demo_runs_and_tunes(tmp_path, capsys) -> None:
    code, out, _ = run(capsys, "demo", "--out", str(tmp_path))
    assert code == 0
    assert "f_Ed(I_h, G_d): 6 rules, 0 error(s)" in out
    assert (tmp_path / "f_Eo_surface.png").exists()
    # The scripted flexion raises the bicep gain to the top of the range.
    assert "20.00" in out
