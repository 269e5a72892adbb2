"""Plots of scenes, plans and failures (imports only ``sparq.scene``; nothing imports it)."""

from sparq.viz.plot import CLASS_COLORS, CLASS_NAMES, box_corners, plot_scene

__all__ = ["plot_scene", "box_corners", "CLASS_COLORS", "CLASS_NAMES"]
