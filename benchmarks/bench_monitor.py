"""Runtime monitor latency: one scene, 256 plans, every backend side by side, 2 threads and 1.

    python benchmarks/bench_monitor.py [--bundle NAME=DIR ...] [--model NAME ...] [--reps 60]

``--bundle``: exported bundles (``python export.py``, or ``<run>/bundle`` of a training run with
the export callback); ``--model``: model sizes from ``conf/`` (``quickstart``: the quickstart
experiment's sizes, ``runtime``: the runtime experiment's, ``default``: ``conf/model``; Hydra
overrides may follow, ``--model "d32=runtime model.net.d_model=32"``), randomly initialised and
exported to a temporary bundle (latency does not depend on the weights). The scene is the first test scene of
``--data`` (default ``data/quickstart``) whose 256 plans are all valid (else the one with the
most), failure 0, or a hand-made scene when no dataset exists.

Per model, thread count and backend: features (build_features + collate) for a new scene on a
map the monitor has seen (the per-scene caches cleared every call, the map's kept: a stream of
scenes on one map) and for the first scene of a map (every cache cleared), forward, repair on
top of the scores (planner rewards given, as the planner has them) and end to end (features of a
new scene on a known map + forward + repair); p50 / p90 in ms and Hz = 1 / mean end to end.
Backends are interleaved call by call, so load from other processes hits them alike and their
ratios hold on a busy machine. A bundle inside a training run (``<run>/bundle``) also gets the
run's test macro F1 and Critical recall (``<run>/csv/*/metrics.csv``). The planner-reward
computation for a caller without rewards (the rule hierarchy on the perceived scene) is timed
once per model. ``--compile-timeout``: the ``torch.compile`` backend is dropped (and said so) when
its first call takes longer than this (it compiles C++ for the dynamic-shape graph).
"""

from __future__ import annotations

import argparse
import csv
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


def model_hparams(name: str, overrides: list[str] | None = None) -> dict:
    """The hyper-parameters SparqModule would save for the model ``name`` of conf/ (``default``:
    conf/model, else an experiment), with Hydra ``overrides`` (e.g. ``model.net.d_model=32``)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    over = ([] if name == "default" else [f"+experiment={name}"]) + list(overrides or [])
    with initialize_config_dir(version_base="1.3", config_dir=str(REPO / "conf")):
        cfg = compose("train", overrides=over + ["paths.root_dir=.", "paths.output_dir=."])
    m = OmegaConf.to_container(cfg.model, resolve=True)
    return {k: m[k] for k in ("net", "backbone", "head", "features")}


def random_bundle(spec: str, out: Path) -> tuple[str, Path]:
    """``spec`` = ``NAME[=EXPERIMENT] [OVERRIDE ...]`` -> (NAME, a bundle of that model with random weights)."""
    head, *overrides = spec.split()
    name, _, experiment = head.partition("=")
    hp = model_hparams(experiment or name, overrides)
    model, _ = build_inference_net(hp)
    ckpt = out / f"{name}.ckpt"
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": hp}, ckpt)
    t = time.perf_counter()
    export_bundle(ckpt, out / name, scene_dt=0.1)
    print(f"# exported {name} ({spec}: {count_parameters(model)} parameters) in {time.perf_counter() - t:.0f} s",
          flush=True)
    return name, out / name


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


def run_metrics(bundle: Path) -> tuple[str, str]:
    """Test macro F1 and Critical recall of the training run that holds ``bundle`` ("-" if none)."""
    for f in sorted(bundle.resolve().parent.glob("csv/*/metrics.csv")):
        for row in csv.DictReader(f.open()):
            if row.get("test/f1_macro"):
                return f"{float(row['test/f1_macro']):.3f}", f"{float(row['test/recall_critical']):.3f}"
    return "-", "-"


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def run(bundles: dict[str, Path], data: Path, reps: int, threads_list: list[int], backends: list[str],
        compile_timeout: float) -> None:
    scene, report, plans, cand, reward, key = bench_scene(data)
    print(f"# scene {key}: {plans.traj.shape[0]} plans ({plans.num_valid} valid), {scene.num_agents} agents, "
          f"{scene.map.num_lanes} lanes; {reps} timed calls per backend after 5 warm-up calls")
    print("| model | parameters | threads | backend | features p50 (known map / new map) | forward p50 / p90 "
          "| repair p50 | end to end p50 / p90 | Hz | test macro F1 | Critical recall |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, path in bundles.items():
        f1, recall = run_metrics(path)
        for threads in threads_list:
            set_torch_threads(threads)
            mons = {}
            for b in backends:
                try:
                    mons[b] = SparqMonitor.load(path, backend=b, threads=threads)
                    t = time.perf_counter()
                    mons[b].score(scene, report, plans)  # compile / warm-up
                    first = time.perf_counter() - t
                    if b == "compile":
                        print(f"# {name} compile: first call (compilation) {first:.0f} s", flush=True)
                        if first > compile_timeout:
                            raise TimeoutError(f"compilation took {first:.0f} s > --compile-timeout {compile_timeout:g} s")
                except Exception as e:  # noqa: BLE001 - a backend this machine cannot run is reported, not fatal
                    print(f"# {name} {b}: unavailable ({type(e).__name__}: {str(e)[:120]})")
                    mons.pop(b, None)
            times = {b: {"features": [], "features_new_map": [], "forward": [], "repair": [], "e2e": []} for b in mons}
            for i in range(reps + 5):
                for b, m in mons.items():
                    m._cache = FeatureCache()  # first scene of a map
                    t = time.perf_counter()
                    m.inputs(scene, report, plans)
                    t0 = time.perf_counter()
                    m._cache.forget_scene()  # a new scene on this map
                    t1 = time.perf_counter()
                    x, _ = m.inputs(scene, report, plans)
                    t2 = time.perf_counter()
                    m.backend(x)
                    t3 = time.perf_counter()
                    m._cache.forget_scene()
                    t4 = time.perf_counter()
                    s = m.score(scene, report, plans)
                    t5 = time.perf_counter()
                    choose_repair(s.classes, s.p_critical, reward, cand, s.mask)
                    t6 = time.perf_counter()
                    if i >= 5:
                        tb = times[b]
                        tb["features_new_map"].append(t0 - t)
                        tb["features"].append(t2 - t1)
                        tb["forward"].append(t3 - t2)
                        tb["repair"].append(t6 - t5)
                        tb["e2e"].append(t6 - t4)
            params = count_parameters(next(iter(mons.values())).model) if mons else 0
            for b, tb in times.items():
                hz = 1.0 / statistics.mean(tb["e2e"])
                print(f"| {name} | {params / 1e6:.3f} M | {threads} | {b} | {pct(tb['features'], 50):.2f} / "
                      f"{pct(tb['features_new_map'], 50):.2f} ms | {pct(tb['forward'], 50):.2f} / "
                      f"{pct(tb['forward'], 90):.2f} ms | {pct(tb['repair'], 50) * 1e3:.0f} us | "
                      f"{pct(tb['e2e'], 50):.2f} / {pct(tb['e2e'], 90):.2f} ms | {hz:.1f} | {f1} | {recall} |", flush=True)
        if not mons:
            raise SystemExit(f"{name}: no backend of {', '.join(backends)} could run this bundle "
                             "(see the 'unavailable' lines above)")
        m = next(iter(mons.values()))
        t = time.perf_counter()
        for _ in range(5):
            m.planner_reward(scene, plans)
        print(f"# {name}: planner rewards computed by the monitor (rule hierarchy on the perceived scene): "
              f"{(time.perf_counter() - t) / 5 * 1e3:.2f} ms per call (not needed when the planner passes them)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", action="append", default=[], help="NAME=DIR or DIR of an exported bundle")
    ap.add_argument("--model", action="append", default=[],
                    help="NAME[=EXPERIMENT] [HYDRA_OVERRIDE ...], random init: quickstart | runtime | default, or "
                         "e.g. 'd32=runtime model.net.d_model=32 model.net.num_heads=2'")
    ap.add_argument("--data", type=Path, default=REPO / "data" / "quickstart")
    ap.add_argument("--reps", type=int, default=60)
    ap.add_argument("--threads", default="2,1")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--compile-timeout", type=float, default=600.0,
                    help="s: drop the torch.compile backend when its first call (compilation) takes longer")
    args = ap.parse_args()
    bundles = {}
    for spec in args.bundle:
        name, _, path = spec.rpartition("=")
        bundles[name or Path(path).name] = Path(path)
    tmp = Path(tempfile.mkdtemp())
    for spec in args.model or ([] if bundles else ["runtime"]):
        name, path = random_bundle(spec, tmp)
        bundles[name] = path
    run(bundles, args.data, args.reps, [int(t) for t in args.threads.split(",")], args.backends.split(","),
        args.compile_timeout)


if __name__ == "__main__":
    main()
