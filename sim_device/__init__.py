"""sim_device: the MyoPro 2 + human + sensor simulator (issue 3; empty for now)."""
