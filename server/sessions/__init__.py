"""Real-time device sessions: the manager, the REST and WebSocket endpoints."""
