"""plot_scene draws every layer it promises."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sparq.scene import PEDESTRIAN, VEHICLE  # noqa: E402
from sparq.scenes.handmade import make_scene, straight_road  # noqa: E402
from sparq.viz import CLASS_COLORS, plot_scene  # noqa: E402


def test_plot_scene_with_overlays(tmp_path):
    sc = make_scene(straight_road(2, breaks=[25.0]), (0, 0, 0, 10),
                    agents=[((30, 0, 0, 0), VEHICLE), ((40, -4, 1.57, 1.2, 0.6, 0.6), PEDESTRIAN)],
                    red_lanes=[0, 1])
    t = np.linspace(0, 5, 51)
    plans = np.zeros((3, 51, 6))
    plans[:, :, 0] = 10 * t
    plans[2, :, 1] = 3.5 * np.clip(t, 0, 1)
    ax = plot_scene(sc, plans=plans, plan_classes=np.array([0, 1, 2]), failure=[30, 0, 0, 0, 0, 4.6, 1.9],
                    candidate=0)
    colors = {tuple(np.round(c, 3)) for coll in ax.collections for c in np.atleast_2d(coll.get_edgecolor())}
    for hexcol in CLASS_COLORS:
        rgba = tuple(np.round(matplotlib.colors.to_rgba(hexcol, alpha=0.55), 3))
        assert rgba in colors, hexcol
    labels = ax.get_legend_handles_labels()[1]
    assert {"Safe", "Risky", "Critical", "candidate"} <= set(labels)
    ax.figure.savefig(tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 10_000
    plt.close("all")
