"""The dashboard's views and the extension point for more.

A view is built once per verified browser tab by a factory ``(ctx, layout) -> View``: it adds
its tabs (``layout.tab``), a folder above the tabs if it must stay in sight
(``layout.header``) and
scene nodes under its own prefix, and listens to the tab's signals (``ctx.patient_changed``,
``ctx.profile_changed``, ...). The session views (session control, 3D arm, live plots,
inference trace, experiments, review) join by adding their factories to the tuple given to
``clinic_ui.mount(..., views=...)``; nothing else needs to change.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from viser import GuiFolderHandle, GuiTabHandle

    from clinic_ui.context import ClientContext


class Layout(Protocol):
    """Where a view puts its GUI in the tab's control panel."""

    def tab(self, title: str) -> GuiTabHandle: ...

    def header(self, title: str) -> GuiFolderHandle:
        """A folder above the tabs, always in sight (the profile draft; later the E-STOP)."""
        ...


class View(Protocol):
    def close(self) -> None:
        """The tab is going away (disconnect, logout): stop timers, drop references."""


ViewFactory = Callable[["ClientContext", Layout], View]


def default_views() -> tuple[ViewFactory, ...]:
    """The views that need no device session: patient, rule and MF editors, versions."""
    from clinic_ui.views.experiments import ExperimentsView
    from clinic_ui.views.patients import PatientsView
    from clinic_ui.views.tuner import TunerView
    from clinic_ui.views.versions import VersionsView

    return (PatientsView, TunerView, VersionsView, ExperimentsView)
