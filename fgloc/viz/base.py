"""The visualiser interface the pipeline talks to, and the do-nothing default."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from enum import StrEnum
from typing import TYPE_CHECKING, Protocol

from fgloc.core.records import Truth

if TYPE_CHECKING:
    from fgloc.core.results import RoundResult

Vec3 = tuple[float, float, float]


class RerunMode(StrEnum):
    """Where a run is shown (`fgloc.viz.rerun_viz.RerunVisualiser`), for the CLI's options."""

    none = "none"
    spawn = "spawn"
    save = "save"
    connect = "connect"
    serve = "serve"


class Visualiser(Protocol):
    def setup(self, anchors: Mapping[str, Vec3], truth: Sequence[Truth]) -> None:
        """Called once before the first round: static layout and (optional) ground truth."""

    def update(self, result: RoundResult) -> None:
        """Called after every round with what the estimator produced."""

    def finish(self) -> None:
        """Called once after a complete run (flush files, keep a server alive)."""

    def close(self) -> None:
        """Called always, last, also after an interrupted or failed run: release what it
        started (a viewer server). Idempotent."""


class NullVisualiser:
    """Shows nothing: the default when no viewer is asked for."""

    def setup(self, anchors: Mapping[str, Vec3], truth: Sequence[Truth]) -> None:
        return None

    def update(self, result: RoundResult) -> None:
        return None

    def finish(self) -> None:
        return None

    def close(self) -> None:
        return None
