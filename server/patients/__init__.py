"""Patients, known by a pseudonymous code and cared for by one care team."""
