"""The insert-only audit log."""
