"""The editor's logic without a browser: rule tables laid out as the paper's, cell edits,
membership edits, findings and the saved diff."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from clinic_ui import rule_table
from clinic_ui.draft import Draft
from clinic_ui.surfaces import surface
from clinic_ui.views.findings import findings_markdown
from core_fuzzy.presets import TABLE_I, TABLE_II, f_Ed, f_Eo
from sim_device.settings import TuningProfile


def test_tables_are_laid_out_as_in_the_paper():
    ed, eo = rule_table.table_of(f_Ed()), rule_table.table_of(f_Eo())
    assert ed.rows == ("movement", "still") == eo.rows
    assert ed.cols == ("resistant", "normal", "sensitive")
    assert eo.cols == ("dominant", "co_contraction", "opposing")
    for table, spec, paper in ((ed, f_Ed(), TABLE_I), (eo, f_Eo(), TABLE_II)):
        assert not table.others
        for row, cols in paper.items():
            for col, out in cols.items():
                assert table.outputs(spec, row, col) == [out]


def test_changing_removing_and_adding_a_cell():
    spec = f_Ed()
    changed = rule_table.with_cell(spec, "still", "resistant", "increase")
    assert rule_table.table_of(changed).outputs(changed, "still", "resistant") == ["increase"]
    assert len(changed.rules) == len(spec.rules)
    assert rule_table.changed_cells(spec, changed) == {("still", "resistant")}
    removed = rule_table.with_cell(spec, "still", "resistant", None)
    assert len(removed.rules) == 5
    assert rule_table.table_of(removed).outputs(removed, "still", "resistant") == []
    added = rule_table.with_cell(removed, "still", "resistant", "no_change")
    assert rule_table.table_of(added).outputs(added, "still", "resistant") == ["no_change"]
    md = rule_table.markdown(changed, {("still", "resistant")})
    assert "**increase**" in md and "| **still** |" in md


def test_draft_edits_findings_and_changes():
    draft = Draft.load(1, 1, 1, TuningProfile())
    assert not draft.dirty and draft.changes == []
    before = {f.message for f in draft.findings()}
    draft.set_controller("f_Ed", rule_table.with_cell(draft.controller("f_Ed"), "still",
                                                      "resistant", "increase"))
    after = draft.findings()
    assert any(f.check == "unused-term" and f.controller == "f_Ed" and f.term == "no_change"
               for f in after)
    assert {f.message for f in after} != before
    assert [c.path for c in draft.changes] == ["controllers.f_Ed.rules[3].then"]
    draft.set_mf_param("f_Ed", "G_d", "normal", "sigma", 2.5)
    assert draft.controller("f_Ed").input("G_d").term("normal").mf.sigma == 2.5
    with pytest.raises(ValidationError):
        draft.set_mf_param("f_Ed", "G_d", "normal", "sigma", -1.0)
    assert draft.controller("f_Ed").input("G_d").term("normal").mf.sigma == 2.5
    draft.set_output_value("f_Eo", "decrease", -2.0)
    assert len(draft.changes) == 3


def test_surface_follows_the_rules():
    before = surface(f_Ed())
    after = surface(rule_table.with_cell(f_Ed(), "still", "resistant", "increase"))
    assert after.z_mean > before.z_mean
    assert before.mesh.vertices.shape == (41 * 41, 3)
    assert before.summary() != after.summary()


def test_findings_keep_errors_in_sight_and_fold_warnings():
    draft = Draft.load(1, 1, 1, TuningProfile())
    head, folded = findings_markdown(draft.findings())
    assert "warning" in head and "⚠️" not in head and "⚠️" in folded
    assert findings_markdown([]) == (
        "**Checks:** no findings: complete, consistent and continuous.", "")
