"""server: the exotune command line today; the FastAPI backend arrives with issue 4."""
