"""Simulators that write measurement logs and their truth in the fgloc log format."""
