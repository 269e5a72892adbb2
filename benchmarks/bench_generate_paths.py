"""The generator's fast paths against their references, interleaved scene by scene in one process.

    OMP_NUM_THREADS=1 python benchmarks/bench_generate_paths.py [--scenes 40]

For scenes of each paper set (25 failures and 1 failure per scene) it times, per scene group:

- encoding: the three ``.npz`` members through :func:`sparq.dataset.npz.npz_bytes` (small zip
  writer, ISA-L deflate) and through the ``zipfile`` + zlib reference;
- stored labels: :func:`sparq.failures.failure_labels` (every failure of the group in one step,
  ``labels``), :meth:`sparq.failures.Failure.labels` with ``stored=True`` failure by failure
  (``labels1``), both against :meth:`~sparq.planning.labeller.Labeller.stored` of each
  failure's float64 labels (two steps per failure, the reference);
- the ego frame: :meth:`~sparq.scene.Scene.to_ego_frame` and the checked construction of the
  same scene (``dataclasses.replace``, every ``__post_init__`` check).

Each pair runs back to back on the same inputs, so the ratio holds on a loaded machine; it also
checks that both give the same arrays. The whole-job effect is these savings over the job's
time per scene (``bench_generate.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import time
from pathlib import Path

import numpy as np
from hydra import compose, initialize_config_dir

from sparq.dataset.generate import SetSpec, build_pipeline, scene_seed
from sparq.dataset.npz import npz_bytes, npz_bytes_reference
from sparq.dataset.schema import LABEL_ARRAYS
from sparq.failures import failure_labels, sample_failures
from sparq.planning.labeller import Labeller

REPO = Path(__file__).resolve().parents[1]


def _members(scene, plans, labels) -> list[dict]:
    return [scene.to_arrays(), {"traj": plans.traj.astype(np.float32), "mask": plans.mask},
            {k: np.asarray(labels[k], dtype=LABEL_ARRAYS[k][0]) for k in LABEL_ARRAYS}]


def _timed(f) -> tuple[float, object]:
    t = time.perf_counter()
    out = f()
    return time.perf_counter() - t, out


def _same_npz(a: bytes, b: bytes) -> bool:
    with np.load(io.BytesIO(a)) as x, np.load(io.BytesIO(b)) as y:
        return x.files == y.files and all(np.array_equal(x[k], y[k]) and x[k].dtype == y[k].dtype for k in x.files)


def run_set(pipe, ds, name: str, k: int, scenes: int) -> dict[str, list[float]]:
    rows: dict[str, list[float]] = {key: [] for key in ("encode_fast", "encode_ref", "labels_fast", "labels_ref",
                                                        "labels1_fast", "labels1_ref", "frame_fast", "frame_ref")}
    s = SetSpec(name, 60000, k)
    for i in range(scenes):
        seed = scene_seed(ds, s, i)
        world = pipe.source.scene(seed)
        tf, scene = _timed(world.to_ego_frame)
        tr, checked = _timed(lambda: dataclasses.replace(world, ego=scene.ego, agents=scene.agents, map=dataclasses.replace(
            world.map, **{f: getattr(scene.map, f) for f in ("lane_xy", "line_xy", "crosswalk_xy", "area_xy", "stop_line_xy")}),
            frame_origin=scene.frame_origin))
        assert all(np.array_equal(a, b) for a, b in zip(scene.to_arrays().values(), checked.to_arrays().values()))
        rows["frame_fast"].append(tf)
        rows["frame_ref"].append(tr)
        scene, plans, labels = pipe.group(seed, k)
        lab = Labeller(scene, plans, pipe.labeller_cfg)
        fails = sample_failures(scene, np.random.default_rng(np.random.SeedSequence([seed, 1])), pipe.failure_cfg, num=k)
        lab.labels()  # the scene's own labels are cached by both paths
        tb, batch = _timed(lambda: failure_labels(lab, fails, stored=True))
        tf, fast = _timed(lambda: [f.labels(lab, stored=True) for f in fails])
        tr, ref = _timed(lambda: [tuple(lab.stored(x) for x in f.labels(lab)) for f in fails])
        for j, ((a, b), (c, d)) in enumerate(zip(fast, ref)):
            assert np.array_equal(a.reward, c.reward) and np.array_equal(b.robustness, d.robustness)
            assert np.array_equal(batch.reward_perceived[j], c.reward) and np.array_equal(batch.robustness[j], d.robustness)
        rows["labels_fast"].append(tb)
        rows["labels_ref"].append(tr)
        rows["labels1_fast"].append(tf)
        rows["labels1_ref"].append(tr)
        members = _members(scene, plans, labels)
        tf, fast = _timed(lambda: [npz_bytes(m) for m in members])
        tr, ref = _timed(lambda: [npz_bytes_reference(m) for m in members])
        assert all(_same_npz(a, b) for a, b in zip(fast, ref))
        rows["encode_fast"].append(tf)
        rows["encode_ref"].append(tr)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=40, help="scenes per set")
    a = p.parse_args()
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("generate", overrides=["+dataset=paper", "out_dir=unused"])
    pipe = build_pipeline(cfg)
    pipe.group(scene_seed(cfg.dataset, SetSpec("warmup", 1, 1), 0), 1)  # compiled kernels, caches
    print(f"{'set':8} {'path':8} {'fast ms':>8} {'reference ms':>13} {'saved ms':>9} {'ratio':>6}   (medians per scene group)")
    for name, k in (("multi", 25), ("single", 1)):
        rows = run_set(pipe, cfg.dataset, name, k, a.scenes)
        for path in ("encode", "labels", "labels1", "frame"):
            f, r = np.median(rows[f"{path}_fast"]) * 1e3, np.median(rows[f"{path}_ref"]) * 1e3
            print(f"{name:8} {path:8} {f:8.2f} {r:13.2f} {r - f:9.2f} {r / f:6.2f}")


if __name__ == "__main__":
    main()
