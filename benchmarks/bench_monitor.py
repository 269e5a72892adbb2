"""Runtime monitor latency: one scene, 256 plans, every backend side by side, 2 threads and 1.

    python benchmarks/bench_monitor.py [--bundle DIR ...] [--model NAME ...] [--reps 60]

``--bundle``: exported bundles (``python export.py``); ``--model``: model sizes from
``conf/`` (``quickstart``: the quickstart experiment's sizes, ``runtime``: the runtime
experiment's, ``default``: ``conf/model``), randomly initialised and exported to a temporary
bundle (latency does not depend on the weights). The scene is the first test scene of
``--data`` (default ``data/quickstart``) whose 256 plans are all valid (else the one with the
most), failure 0, or a hand-made scene when no dataset exists.

Per model, thread count and backend: features (build_features + collate, the feature cache
cleared every call, as for a new scene), forward, repair on top of the scores (planner rewards
given, as the planner has them) and end to end (features + forward + repair); p50 / p90 in ms and
Hz = 1 / mean end to end. Backends are interleaved call by call, so load from other processes
hits them alike and their ratios hold on a busy machine. The planner-reward computation for a
caller without rewards (the rule hierarchy on the perceived scene) is timed once per model.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sparq.models.features import FeatureCache  # noqa: E402
from sparq.monitor import SparqMonitor, choose_repair  # noqa: E402
from sparq.monitor.backends import set_torch_threads  # noqa: E402
from sparq.monitor.bundle import export_bundle  # noqa: E402
from sparq.monitor.net import build_inference_net, count_parameters  # noqa: E402

BACKENDS = ("eager", "compile", "pt2", "onnx")


def model_hparams(name: str) -> dict:
    """The hyper-parameters SparqModule would save for the model ``name`` of conf/."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    over = [] if name == "default" else [f"+experiment={name}"]
    with initialize_config_dir(version_base="1.3", config_dir=str(REPO / "conf")):
        cfg = compose("train", overrides=over + ["paths.root_dir=.", "paths.output_dir=."])
    m = OmegaConf.to_container(cfg.model, resolve=True)
    return {k: m[k] for k in ("net", "backbone", "head", "features")}


def random_bundle(name: str, out: Path) -> Path:
    hp = model_hparams(name)
    model, _ = build_inference_net(hp)
    ckpt = out / f"{name}.ckpt"
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": hp}, ckpt)
    t = time.perf_counter()
    export_bundle(ckpt, out / name, scene_dt=0.1)
    print(f"# exported {name} ({count_parameters(model)} parameters) in {time.perf_counter() - t:.0f} s", flush=True)
    return out / name


def bench_scene(data: Path):
    """(scene, report, plans, candidate, planner rewards) of the benchmark."""
    if (data / "manifest.json").is_file():
        from sparq.dataset.manifest import iter_shard, shard_entries

        best = None
        for g in (g for e in shard_entries(data, "test") for g in iter_shard(e["path"], record=e)):
            if best is None or g.plans.num_valid > best.plans.num_valid:
                best = g
            if g.plans.num_valid == g.plans.traj.shape[0] == 256:
                break
        k = 0
        return (best.perceived_scene(k), best.labels["failure"][k], best.plans, int(best.labels["candidate"][k]),
                best.labels["reward_perceived"][k], best.key)
    from sparq.planning.labeller import label_plans
    from sparq.planning.tree import build_tree
    from sparq.scenes.handmade import make_scene, straight_road

    scene = make_scene(straight_road(3), (0.0, 0.0, 0.0, 10.0), agents=[((30.0, 0.0, 0.0, 5.0), 0)])
    plans = build_tree(scene)
    lab = label_plans(scene, plans)
    return scene, np.array([20.0, 3.5, 0.0, 4.0, 4.6, 1.9, 0.0, 1.0]), plans, lab.candidate, lab.reward, "handmade"


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def run(bundles: dict[str, Path], data: Path, reps: int, threads_list: list[int], backends: list[str]) -> None:
    scene, report, plans, cand, reward, key = bench_scene(data)
    print(f"# scene {key}: {plans.traj.shape[0]} plans ({plans.num_valid} valid), {scene.num_agents} agents, "
          f"{scene.map.num_lanes} lanes; {reps} timed calls per backend after 5 warm-up calls")
    print("| model | parameters | threads | backend | features p50 | forward p50 / p90 | repair p50 "
          "| end to end p50 / p90 | Hz |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, path in bundles.items():
        for threads in threads_list:
            set_torch_threads(threads)
            mons = {}
            for b in backends:
                try:
                    mons[b] = SparqMonitor.load(path, backend=b, threads=threads)
                    mons[b].score(scene, report, plans)  # compile / warm-up
                except Exception as e:  # noqa: BLE001 - a backend this machine cannot run is reported, not fatal
                    print(f"# {name} {b}: unavailable ({type(e).__name__}: {str(e)[:120]})")
                    mons.pop(b, None)
            times = {b: {"features": [], "forward": [], "repair": [], "e2e": []} for b in mons}
            for i in range(reps + 5):
                for b, m in mons.items():
                    m._cache = FeatureCache()
                    t0 = time.perf_counter()
                    x, _ = m.inputs(scene, report, plans)
                    t1 = time.perf_counter()
                    m.backend(x)
                    t2 = time.perf_counter()
                    m._cache = FeatureCache()
                    t3 = time.perf_counter()
                    s = m.score(scene, report, plans)
                    t4 = time.perf_counter()
                    choose_repair(s.classes, s.p_critical, reward, cand, s.mask)
                    t5 = time.perf_counter()
                    if i >= 5:
                        tb = times[b]
                        tb["features"].append(t1 - t0)
                        tb["forward"].append(t2 - t1)
                        tb["repair"].append(t5 - t4)
                        tb["e2e"].append(t5 - t3)
            params = count_parameters(next(iter(mons.values())).model) if mons else 0
            for b, tb in times.items():
                hz = 1.0 / statistics.mean(tb["e2e"])
                print(f"| {name} | {params / 1e6:.3f} M | {threads} | {b} | {pct(tb['features'], 50):.2f} ms | "
                      f"{pct(tb['forward'], 50):.2f} / {pct(tb['forward'], 90):.2f} ms | {pct(tb['repair'], 50) * 1e3:.0f} us | "
                      f"{pct(tb['e2e'], 50):.2f} / {pct(tb['e2e'], 90):.2f} ms | {hz:.1f} |", flush=True)
        m = next(iter(mons.values()))
        t = time.perf_counter()
        for _ in range(5):
            m.planner_reward(scene, plans)
        print(f"# {name}: planner rewards computed by the monitor (rule hierarchy on the perceived scene): "
              f"{(time.perf_counter() - t) / 5 * 1e3:.2f} ms per call (not needed when the planner passes them)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", action="append", default=[], help="NAME=DIR or DIR of an exported bundle")
    ap.add_argument("--model", action="append", default=[], help="quickstart | runtime | default (random init)")
    ap.add_argument("--data", type=Path, default=REPO / "data" / "quickstart")
    ap.add_argument("--reps", type=int, default=60)
    ap.add_argument("--threads", default="2,1")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    args = ap.parse_args()
    bundles = {}
    for spec in args.bundle:
        name, _, path = spec.rpartition("=")
        bundles[name or Path(path).name] = Path(path)
    tmp = Path(tempfile.mkdtemp())
    for name in args.model or ([] if bundles else ["runtime"]):
        bundles[name] = random_bundle(name, tmp)
    run(bundles, args.data, args.reps, [int(t) for t in args.threads.split(",")], args.backends.split(","))


if __name__ == "__main__":
    main()
