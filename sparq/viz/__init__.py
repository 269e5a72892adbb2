"""Plots of scenes, plans and failures (a stage after ``failures``: the dataset report and the training plots draw with it)."""

from sparq.viz.plot import CLASS_COLORS, box_corners, plot_scene, save_figure

__all__ = ["plot_scene", "box_corners", "save_figure", "CLASS_COLORS"]
