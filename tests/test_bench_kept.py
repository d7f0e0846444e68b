"""`fgloc bench kept`'s measures on estimates whose errors are known, and its refusals."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from fgloc.bench.kept import KeptRow, format_kept, window_errors
from fgloc.cli.main import app
from fgloc.core.errors import ConfigError
from fgloc.core.records import Estimate, Truth

pytestmark = pytest.mark.unit


def _static(node: str, xy: tuple[float, float], group: str = "hop1-static") -> list[Truth]:
    return [Truth(t, node, (xy[0], xy[1], 1.0), group=group) for t in (0.0, 100.0)]


def test_window_errors_are_the_median_and_the_mean_error_s_length_of_the_static_nodes() -> None:
    truth = [
        *_static("s1", (0.0, 0.0)),
        *_static("s2", (10.0, 0.0)),
        *_static("w1", (5.0, 5.0), "hop1-walking"),
    ]
    est = [
        Estimate(50.0, "s1", (0.3, 0.4, 1.0)),  # 0.5 m off, along (0.3, 0.4)
        Estimate(51.0, "s2", (10.3, -0.4, 1.0)),  # 0.5 m off, along (0.3, -0.4)
        Estimate(52.0, "s1", (1.0, 0.0, 1.0)),  # 1 m off
        Estimate(50.0, "w1", (50.0, 5.0, 1.0)),  # not static: not counted
        Estimate(70.0, "s1", (9.0, 0.0, 1.0)),  # outside the window
    ]
    median, common = window_errors(est, truth, 0.0, (40.0, 60.0))
    assert median == pytest.approx(0.5)
    assert common == pytest.approx(np.hypot(1.6 / 3, 0.0))
    assert np.isnan(window_errors(est, truth, 0.0, (80.0, 90.0))[0])


def test_a_late_error_over_the_early_one_is_marked() -> None:
    rows = [KeptRow("typical", 1, 0.4, 0.3, 0.1, 0.1), KeptRow("harsh", 1, 0.4, 0.6, 0.2, 0.5)]
    lines = format_kept(rows, 600.0).splitlines()
    assert "0.75 " in next(line for line in lines if line.startswith("typical"))
    assert "1.50*" in next(line for line in lines if line.startswith("harsh"))


def test_a_log_too_short_for_a_last_minute_after_the_early_window_is_refused() -> None:
    result = CliRunner().invoke(app, ["bench", "kept", "--duration-s", "100"])
    assert isinstance(result.exception, ConfigError)
    assert "the last minute must follow 60 s" in str(result.exception)
