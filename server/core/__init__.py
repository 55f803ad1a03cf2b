"""Cross-cutting server plumbing: settings, database, security, dependencies."""
