"""Users, roles and care teams."""
