"""Visualisation behind one small interface; the estimator never imports Rerun."""

from fgloc.viz.base import NullVisualiser, Visualiser

__all__ = ["NullVisualiser", "Visualiser"]
