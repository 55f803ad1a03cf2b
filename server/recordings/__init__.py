"""Session recordings: 1-second float32 chunks and events, read back and exported."""
