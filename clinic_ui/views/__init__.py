"""The dashboard's views and the extension point for more.

A view is built once per verified browser tab by a factory ``(ctx, layout) -> View``: it adds
its tabs (``layout.tab``), a folder above the tabs if it must stay in sight
(``layout.header``) and
scene nodes under its own prefix, and listens to the tab's signals (``ctx.patient_changed``,
``ctx.profile_changed``, ...). A view joins every tab by a line in ``DEFAULT_VIEWS``, or
a deployment passes its own factories to ``clinic_ui.mount(..., views=...)``; nothing else
needs to change.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol, TypeVar

if TYPE_CHECKING:
    from viser import GuiFolderHandle, GuiTabHandle

    from clinic_ui.context import ClientContext

V = TypeVar("V")


class Layout(Protocol):
    """Where a view puts its GUI in the tab's control panel."""

    def tab(self, title: str) -> GuiTabHandle: ...

    def header(self, title: str) -> GuiFolderHandle:
        """A folder above the tabs, always in sight (the profile draft); asking again for
        a title returns the same folder, so a view can add to another's header."""
        ...

    def view(self, kind: type[V]) -> V | None:
        """This tab's view of type ``kind`` (for views that work together, e.g. "Try on
        device" reads the editor's draft); None if the tab has none. Ask when acting, not
        while building: a view built later is not there yet."""
        ...


class View(Protocol):
    def close(self) -> None:
        """The tab is going away (disconnect, logout): stop timers, drop references."""


ViewFactory = Callable[["ClientContext", Layout], View]


#: Every tab's views, in tab order, as "module:factory": adding a view is one line here.
DEFAULT_VIEWS = (
    "clinic_ui.views.patients:PatientsView",
    "clinic_ui.views.tuner:TunerView",
    "clinic_ui.views.versions:VersionsView",
    "clinic_ui.views.session:SessionView",
    "clinic_ui.views.experiments:ExperimentsView",
    "clinic_ui.views.review:ReviewView",
)


def default_views() -> tuple[ViewFactory, ...]:
    """The factories DEFAULT_VIEWS names (imported now: viser only loads with the dashboard)."""
    factories = []
    for name in DEFAULT_VIEWS:
        module, _, attr = name.partition(":")
        factories.append(getattr(importlib.import_module(module), attr))
    return tuple(factories)
