"""An unsaved edit of a patient's profile: what it was loaded from, what changed, findings.

Pure logic over ``TuningProfile`` (no viser): the tuner view drives it, tests check it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from core_fuzzy.spec import ControllerSpec
from server.profiles import service as profiles
from server.profiles.schemas import Change, FindingOut
from sim_device.settings import TuningProfile

CONTROLLERS = ("f_Ed", "f_Eo")


@dataclass
class Draft:
    patient_id: int
    #: The version whose content was loaded into the editor.
    loaded_version: int | None
    #: The patient's latest version when it was loaded: the base a save must name, so a
    #: version saved meanwhile by someone else gives the API's 409.
    base_version: int | None
    original: TuningProfile
    profile: TuningProfile
    #: Where imported controllers came from (the save is then audited as an import).
    imported: list[str] = field(default_factory=list)

    @classmethod
    def load(cls, patient_id: int, loaded: int | None, latest: int | None,
             profile: TuningProfile) -> Draft:
        return cls(patient_id, loaded, latest, profile, profile)

    def controller(self, name: str) -> ControllerSpec:
        return getattr(self.profile.controllers, name)

    def original_controller(self, name: str) -> ControllerSpec:
        return getattr(self.original.controllers, name)

    def set_controller(self, name: str, spec: ControllerSpec) -> None:
        if name not in CONTROLLERS:
            raise KeyError(name)
        data = self.profile.model_dump(by_alias=True)
        data["controllers"][name] = spec.model_dump(by_alias=True)
        self.profile = TuningProfile.model_validate(data)

    def set_mf_param(self, controller: str, variable: str, term: str, param: str,
                     value: float) -> None:
        data = self.controller(controller).model_dump(by_alias=True)
        var = next(v for v in data["inputs"] if v["name"] == variable)
        mf = next(t for t in var["terms"] if t["name"] == term)["mf"]
        if param not in mf or param == "kind":
            raise KeyError(f"{term} has no parameter {param!r}")
        mf[param] = float(value)
        self.set_controller(controller, ControllerSpec.model_validate(data))

    def set_output_value(self, controller: str, term: str, value: float) -> None:
        data = self.controller(controller).model_dump(by_alias=True)
        consequent = next(t for t in data["output"]["terms"] if t["name"] == term)["consequent"]
        if consequent["kind"] != "constant":
            raise KeyError(f"output term {term} is not a constant")
        consequent["value"] = float(value)
        self.set_controller(controller, ControllerSpec.model_validate(data))

    def import_controller(self, controller: str, spec: ControllerSpec, source: str) -> None:
        self.set_controller(controller, spec)
        self.imported.append(f"{controller} from {source}")

    @property
    def changes(self) -> list[Change]:
        return profiles.diff(_dump(self.original), _dump(self.profile))

    @property
    def dirty(self) -> bool:
        return self.profile != self.original

    def findings(self) -> list[FindingOut]:
        """The checks every save runs (``server.profiles.service.findings``)."""
        return profiles.findings(self.profile)

    def for_trial(self) -> TuningProfile:
        """The profile "Try on device" runs, unsaved: only one the checks a save runs find
        no error in (raises ``CheckError`` with the errors otherwise)."""
        errors = [f for f in self.findings() if f.severity == "error"]
        if errors:
            raise profiles.CheckError(errors)
        return self.profile

    def trial_note(self) -> str:
        """What a tried profile is, in words: the version it was loaded from and the edits."""
        n = len(self.changes)
        base = f"version {self.loaded_version}" if self.loaded_version else "a new profile"
        edits = f" with {n} unsaved change{'s' * (n != 1)}" if n else " as it is"
        return f"the editor's profile ({base}{edits})"


def _dump(profile: TuningProfile) -> Any:
    return profile.model_dump(mode="json", by_alias=True)
