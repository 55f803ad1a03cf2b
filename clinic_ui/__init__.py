"""clinic_ui: the viser clinician dashboard behind exotune's login (the only viser importer)."""

from clinic_ui.mount import mount

__all__ = ["mount"]
