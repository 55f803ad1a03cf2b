"""server: the FastAPI backend (auth, patients, profiles, audit) and the exotune command."""
