"""Versioned tuning profiles: immutable versions, one active per patient."""
