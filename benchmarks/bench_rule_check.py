"""The rule check on the report beside the runtime network and the baselines, timed in one run
(docs/benchmarks.md, "The rule check on the report, in the same run").

    python benchmarks/bench_rule_check.py [--work DIR] [--scenes 200] [--failures 2] [--threads 2]
        [--report exact|noisy|position] [--mc 1,4,16,64] [--baselines frt3d,frt4d,game] [--bundle DIR]

Generates a test-only synthetic dataset (the report model ``--report``, predicted futures), exports the runtime
model's architecture (``+experiment=runtime``) with random weights to a bundle (latency does not
depend on the weights; its accuracy is that of an untrained network), and runs ``evaluate.py``
with every method on it. Prints Table I (all plans, changed plans, candidates) and the runtime of
each timed method, the Monte-Carlo rule check at each K of ``--mc`` included. ``--bundle`` scores a
trained bundle instead of the random-weight one. The work folder is reused: an existing dataset or
bundle there is kept (one dataset per report model).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, default=REPO / "outputs" / "bench_rule_check")
    p.add_argument("--scenes", type=int, default=200)
    p.add_argument("--failures", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--report", choices=("exact", "noisy", "position"), default="exact")
    p.add_argument("--mc", default="", help="comma-separated K of the Monte-Carlo rule check rows (empty: none)")
    p.add_argument("--baselines", default="frt3d,frt4d,game")
    p.add_argument("--bundle", type=Path, default=None, help="a trained bundle or checkpoint to score as SPARQ")
    a = p.parse_args()
    import torch
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from sparq.config import CONF_DIR
    from sparq.dataset.generate import generate
    from sparq.monitor.bundle import MONITOR_JSON, export_bundle
    from sparq.monitor.net import build_inference_net

    data = a.work / ("data" if a.report == "exact" else f"data_{a.report}")
    bundle, ckpt = a.work / "bundle", a.work / "runtime_random.ckpt"
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        gen = compose("generate", overrides=[f"out_dir={data}", f"failure/report={a.report}", "dataset.progress=false",
                                             f"dataset.num_scenes={a.scenes}", f"dataset.failures_per_scene={a.failures}",
                                             "dataset.scenes_per_shard=50", "dataset.splits.train=0.0",
                                             "dataset.splits.val=0.0", "dataset.splits.test=1.0"])
        runtime = compose("train", overrides=["+experiment=runtime"])
    generate(gen)  # resumes: a complete dataset of this config is kept
    if a.bundle is not None:
        bundle = a.bundle
    elif not (bundle / MONITOR_JSON).is_file():
        m = OmegaConf.to_container(runtime.model, resolve=True)
        hp = {k: m[k] for k in ("net", "backbone", "head", "features")}
        torch.manual_seed(0)
        model, _ = build_inference_net(hp)
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"state_dict": model.state_dict(), "hyper_parameters": hp}, ckpt)
        export_bundle(ckpt, bundle, scene_dt=float(runtime.time.dt))
    out = a.work / f"eval_{a.report}"
    mc = f"[{a.mc}]" if a.mc else "[]"
    subprocess.run([sys.executable, str(REPO / "evaluate.py"), f"ckpt={bundle}", f"data.dir={data}",
                    "data.calibration_split=null", "figures.enabled=false", f"runtime.threads={a.threads}",
                    f"methods.monte_carlo.draws={mc}", f"methods.baselines=[{a.baselines}]",
                    f"out_dir={out}", f"hydra.run.dir={out}"], check=True, cwd=REPO)


if __name__ == "__main__":
    main()
