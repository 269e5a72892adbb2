"""Runtime monitor on a stream of different scenes (docs/benchmarks.md, "Runtime on a scene
stream"): end-to-end latency of ``SparqMonitor.score`` + repair per sample, every model side by
side, interleaved sample by sample.

    python benchmarks/bench_runtime_stream.py --data DIR [--bundle NAME=DIR ...] [--model SPEC ...]
        [--samples 200] [--threads 2] [--backend onnx]

``--bundle``: exported bundles; ``--model``: sizes from conf/ with random weights, as in
``benchmarks/bench_monitor.py`` (``"rules=runtime +model/inputs=rules"``; latency does not
depend on the weights). The stream is the first ``--samples`` test samples of ``--data`` (one
failure per scene group first, so consecutive calls see different scenes; every cache but the
map's is cold for each). A model that takes the planner's score gets it from the caller, as a
planner has it before the monitor runs (``planner_labels=``, computed outside the timer); its
cost when the monitor computes it itself is timed too (column "labels by the monitor").
Hz = 1 / mean end to end.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_monitor import random_bundle  # noqa: E402

from sparq.dataset.manifest import dataset_labeller_config, iter_shard, shard_entries  # noqa: E402
from sparq.monitor import SparqMonitor  # noqa: E402
from sparq.monitor.backends import set_torch_threads  # noqa: E402
from sparq.monitor.net import count_parameters  # noqa: E402
from sparq.planning.labeller import Labeller  # noqa: E402


def stream(data: Path, n: int) -> list[tuple]:
    """(key, perceived scene, report, plans, candidate, planner labels) of the first ``n`` samples."""
    groups = [g for e in shard_entries(data, "test") for g in iter_shard(e["path"], record=e)]
    order = [(g, k) for k in range(max(g.num_failures for g in groups)) for g in groups if k < g.num_failures][:n]
    cfg = dataset_labeller_config(data)
    out = []
    for g, k in order:
        scene = g.perceived_scene(k)
        out.append((f"{g.key}/{k}", scene, g.labels["report"][k], g.plans, int(g.labels["candidate"][k]),
                    Labeller(scene, g.plans, cfg).labels()))
    return out


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--bundle", action="append", default=[], help="NAME=DIR of an exported bundle")
    p.add_argument("--model", action="append", default=[], help="NAME=EXPERIMENT [OVERRIDE ...], random weights")
    p.add_argument("--samples", type=int, default=200)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--backend", default="onnx")
    p.add_argument("--warmup", type=int, default=5)
    a = p.parse_args()
    set_torch_threads(a.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_stream_"))
    bundles = dict(b.split("=", 1) for b in a.bundle)
    for spec in a.model:
        name, path = random_bundle(spec, tmp)
        bundles[name] = str(path)
    monitors = {n: SparqMonitor.load(d, backend=a.backend, threads=a.threads) for n, d in bundles.items()}
    samples = stream(a.data, a.samples + a.warmup)
    print(f"# {len(samples) - a.warmup} samples of {a.data} ({len({s[0].split('/')[0] for s in samples})} scenes), "
          f"backend {a.backend}, {a.threads} threads, {a.warmup} warm-up samples; models interleaved per sample")
    times = {n: {"e2e": [], "own": []} for n in monitors}
    for i, (key, scene, report, plans, cand, labels) in enumerate(samples):
        for n, m in monitors.items():
            given = labels if m.takes_planner_labels else None
            m._cache.forget_scene()
            t0 = time.perf_counter()
            s = m.score(scene, report, plans, planner_labels=given)
            m.repair(scene, report, plans, cand, planner_reward=labels.reward, scores=s)
            t1 = time.perf_counter()
            if m.takes_planner_labels:  # the same with the monitor computing the planner's labels
                m._cache.forget_scene()
                t2 = time.perf_counter()
                s = m.score(scene, report, plans)
                m.repair(scene, report, plans, cand, planner_reward=labels.reward, scores=s)
                t3 = time.perf_counter()
            if i >= a.warmup:
                times[n]["e2e"].append(t1 - t0)
                if m.takes_planner_labels:
                    times[n]["own"].append(t3 - t2)
    print("| model | inputs | parameters | end to end p50 / p90 | Hz | labels by the monitor: p50 / p90, Hz |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n, m in monitors.items():
        t = times[n]
        own = (f"{pct(t['own'], 50):.2f} / {pct(t['own'], 90):.2f} ms, {1 / statistics.mean(t['own']):.1f} Hz"
               if t["own"] else "-")
        print(f"| {n} | {m.features.base_score} | {count_parameters(m.model) / 1e6:.3f} M | {pct(t['e2e'], 50):.2f} / "
              f"{pct(t['e2e'], 90):.2f} ms | {1 / statistics.mean(t['e2e']):.1f} | {own} |", flush=True)


if __name__ == "__main__":
    main()
