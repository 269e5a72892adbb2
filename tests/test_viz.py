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


def test_gallery_draws_one_panel_per_seed_of_the_source(tmp_path, monkeypatch):
    """``python -m sparq.viz.gallery`` (run by ``make demo``): one panel per seed showing that seed's
    scene; with ``--labelled`` the tree coloured by its labels and the candidate."""
    import subprocess
    import sys
    from pathlib import Path

    from PIL import Image

    from sparq.config import load_conf
    from sparq.planning.labeller import label_plans
    from sparq.planning.tree import TreeConfig, build_tree
    from sparq.scenes.synthetic import SyntheticSource
    from sparq.viz import gallery

    drawn = []
    real = gallery.plot_scene
    monkeypatch.setattr(gallery, "plot_scene", lambda scene, **kw: drawn.append((scene, kw)) or real(scene, **kw))
    out = gallery.render_gallery(tmp_path / "g.png", [3, 5, 8], cols=2, labelled=True)
    src = SyntheticSource.from_conf(load_conf("generator/synthetic"))
    tcfg = TreeConfig.from_conf(load_conf("planner/tree"))
    assert [s.seed for s, _ in drawn] == [3, 5, 8]
    for (scene, kw), seed in zip(drawn, (3, 5, 8)):
        want = src.scene(seed).to_ego_frame()
        assert scene.equals(want)
        plans = build_tree(want, tcfg).as_plans()
        lab = label_plans(want, plans)
        np.testing.assert_array_equal(kw["plan_classes"], lab.cls)
        assert kw["candidate"] == lab.candidate and f"seed {seed}" in kw["title"]
    with Image.open(out) as im:
        assert im.size == (int(4.2 * 2 * 90), int(4.2 * 2 * 90))  # 2 x 2 panels at 90 dpi
    repo = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-m", "sparq.viz.gallery", "--out", str(tmp_path / "cli.png"), "--seeds",
                        "0", "1", "--cols", "2"], cwd=repo, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    with Image.open(tmp_path / "cli.png") as im:
        assert im.size == (int(4.2 * 2 * 90), int(4.2 * 90)) and len(set(im.convert("L").getdata())) > 20
    plt.close("all")
