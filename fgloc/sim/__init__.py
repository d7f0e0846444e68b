"""Simulators that write measurement logs and their truth in the fgloc log format."""

MAX_DURATION_S = 86_400.0  # a simulated day: every record is held in memory, so more is a typo
MAX_RATE_HZ = 1_000.0  # rounds, fixes and truth samples per second at most
MAX_NODES = 10_000  # simulated nodes of one group at most
