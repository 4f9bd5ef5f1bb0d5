"""Profilers: where the time of one exported model goes (per stage, and the kernel ceiling)."""
