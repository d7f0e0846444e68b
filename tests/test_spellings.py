"""The old option spellings are rewritten before parsing; today's flags are left alone."""

from __future__ import annotations

from fgloc.cli.spellings import modern


def test_today_s_simulated_flag_is_not_taken_for_the_old_count() -> None:
    assert modern(["bench", "protocol", "--simulated", "--sizes", "10"]) == [
        "bench",
        "protocol",
        "--simulated",
        "--sizes",
        "10",
    ]
    assert modern(["bench", "protocol", "--no-simulated"]) == [
        "bench",
        "protocol",
        "--no-simulated",
    ]


def test_old_spellings_become_today_s_with_their_units() -> None:
    assert modern(["bench", "protocol", "--simulated", "3"]) == [
        "bench",
        "protocol",
        "--seeds",
        "1-3",
    ]
    assert modern(["bench", "trackio", "--seed", "2", "--batch-hours", "0.5"]) == [
        "bench",
        "trackio",
        "--seeds",
        "2",
        "--batch-s",
        "1800.0",
    ]
    assert modern(["track", "x", "--duration=5", "--", "--duration", "4"]) == [
        "track",
        "x",
        "--duration-s",
        "5",
        "--",
        "--duration",
        "4",
    ]
