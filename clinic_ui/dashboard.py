"""The viser app: one server on 127.0.0.1, and per browser tab a workspace built only after
the tab's ticket names a live login of an active user."""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence

import viser

from clinic_ui import tickets
from clinic_ui.context import ClientContext, Viewer
from clinic_ui.state import UiState
from clinic_ui.views import ViewFactory
from clinic_ui.viser_hook import check_viser_version, close, request_header
from clinic_ui.workspace import Workspace
from server.users.models import User

log = logging.getLogger(__name__)
BRAND = (38, 128, 194)
#: Close code for a connection whose identity was not verified (policy violation).
CLOSE_UNVERIFIED = 1008


class Dashboard:
    """Starts and stops viser, and owns the workspaces of the connected tabs."""

    def __init__(self, state: UiState, views: Sequence[ViewFactory]) -> None:
        self.state = state
        self.views = tuple(views)
        self.server: viser.ViserServer | None = None
        self._workspaces: dict[int, Workspace] = {}
        self._lock = threading.Lock()

    def start(self) -> int:
        """Start viser on a free loopback port; returns the port."""
        check_viser_version()
        server = viser.ViserServer(host="127.0.0.1", port=0, label="exotune", verbose=False)
        # Server-wide state reaches every connection, verified or not: only looks, no data.
        server.gui.configure_theme(dark_mode=False, show_logo=False, show_share_button=False,
                                   brand_color=BRAND, control_width="large")
        server.scene.set_up_direction("+z")
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)
        self.server = server
        return server.get_port()

    def stop(self) -> None:
        with self._lock:
            workspaces = list(self._workspaces.values())
            self._workspaces.clear()
        for workspace in workspaces:
            workspace.close()
        if self.server is not None:
            self.server.stop()
            self.server = None

    def viewer_of(self, client: viser.ClientHandle) -> Viewer | None:
        """Who ``client`` is: from the proxy's ticket on its websocket request, the login it
        names and the user row; None for anything short of all three."""
        assert self.server is not None
        ticket = self.state.tickets.redeem(request_header(self.server, client, tickets.HEADER))
        if ticket is None:
            return None
        login = self.state.logins.get(ticket.sid)
        if login is None or login.user_id != ticket.user_id:
            return None
        with self.state.sessions() as db:
            user = db.get(User, ticket.user_id)
            if user is None or not user.is_active:
                return None
            return Viewer(user.id, user.email, user.full_name, user.role, login.sid,
                          login.address)

    def _connect(self, client: viser.ClientHandle) -> None:
        viewer = self.viewer_of(client)
        if viewer is None:
            # Reached viser without the proxy (or with a spent ticket): refused. Closing, not
            # only building nothing: an open connection would go on receiving whatever viser
            # sends every client, and another process on this machine could hold it open.
            client.gui.add_markdown("Open exotune through its login page.")
            assert self.server is not None
            if not close(self.server, client, CLOSE_UNVERIFIED,
                         "open exotune through its login page"):
                log.warning("could not close the unverified viser client %s", client.client_id)
            return
        ctx = ClientContext(client, viewer, self.state)
        self._set_camera(client)
        try:
            workspace = Workspace(ctx, self.views)
        except Exception:
            log.exception("building the dashboard for %s failed", viewer.email)
            client.gui.add_markdown("The dashboard could not be built; the error was logged.")
            return
        with self._lock:
            self._workspaces[client.client_id] = workspace

    @staticmethod
    def _set_camera(client: viser.ClientHandle) -> None:
        client.camera.up_direction = (0.0, 0.0, 1.0)
        client.camera.position = (-1.0, -1.5, 1.9)
        client.camera.look_at = (-0.2, 0.5, 0.15)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            workspace = self._workspaces.pop(client.client_id, None)
        if workspace is not None:
            workspace.close()

    def workspaces(self) -> list[Workspace]:
        with self._lock:
            return list(self._workspaces.values())
