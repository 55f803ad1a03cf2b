"""clinic_ui: the viser clinician dashboard (issue 6; empty for now)."""
