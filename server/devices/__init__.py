"""Devices a session drives: one interface, a simulated device and a live device over LSL."""
