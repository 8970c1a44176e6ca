"""Finish: a RenderResult becomes an annotated, composited, augmented sample."""
