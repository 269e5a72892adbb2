"""Nothing lost, nothing mixed: every way of damaging a dataset is refused by every reader,
naming the damaged file or entry; concurrent generation jobs into one folder cannot mix."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sparq.dataset.manifest import load_manifest
from sparq.dataset.manifest import iter_shard

REPO = Path(__file__).resolve().parents[1]


def _fault_injection():
    spec = importlib.util.spec_from_file_location("fault_injection", REPO / "benchmarks" / "fault_injection.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fault_injection_leaves_no_silent_case(tmp_path):
    rows = _fault_injection().run(tmp_path)
    bad = [r for r in rows if not r[3]]
    assert not bad, "\n".join(f"{c} / {r}: {o}" for c, r, o, _ in bad)
    cases = {c for c, *_ in rows}
    assert len(cases) == len(_fault_injection().CASES) and len(rows) >= 60


def _gen_cmd(out: Path, run_dir: Path, *overrides: str) -> list[str]:
    return [sys.executable, str(REPO / "generate.py"), f"out_dir={out}", "dataset.progress=false",
            f"hydra.run.dir={run_dir}", "dataset.num_scenes=6", "dataset.failures_per_scene=2",
            "dataset.scenes_per_shard=2", "dataset.splits.train=0.5", "dataset.splits.val=0.25",
            "dataset.splits.test=0.25", *overrides]


def test_merge_command_refuses_an_incomplete_dataset_unless_told(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = tmp_path / "ds"
    subprocess.run(_gen_cmd(out, tmp_path / "run"), check=True, env=env, cwd=tmp_path, capture_output=True, timeout=300)
    victim = sorted(out.glob("train/*.tar"))[0]
    victim.unlink()
    victim.with_suffix(".json").unlink()
    (out / "manifest.json").unlink()
    merge = [sys.executable, "-m", "sparq.dataset.manifest", str(out)]
    r = subprocess.run(merge, env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and f"train/{victim.name}" in r.stderr and "--allow-incomplete" in r.stderr
    assert not (out / "manifest.json").exists()
    r = subprocess.run([*merge, "--allow-incomplete"], env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "INCOMPLETE" in r.stderr
    m = load_manifest(out)
    assert m["complete"] is False and m["missing_shards"] == [f"train/{victim.name}"]


def test_concurrent_jobs_into_one_out_dir_cannot_mix(tmp_path):
    """Two launches of one job and one job of another config, started at once: exactly one
    config wins; both launches of the winning job succeed (the second waits per shard)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = tmp_path / "ds"
    cmds = {"a1": _gen_cmd(out, tmp_path / "a1"), "a2": _gen_cmd(out, tmp_path / "a2"),
            "b": _gen_cmd(out, tmp_path / "b", "dataset.seed=1")}
    procs = {k: subprocess.Popen(c, env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for k, c in cmds.items()}
    res = {k: (p.wait(timeout=300), p.stderr.read()) for k, p in procs.items()}
    assert not any("FileNotFoundError" in err or "Traceback" in err and "ConfigError" not in err
                   for _, err in res.values()), res
    ok = {k for k, (rc, _) in res.items() if rc == 0}
    assert ok in ({"a1", "a2"}, {"b"}), res
    for k in set(res) - ok:
        assert "generated with another config" in res[k][1] and "dataset.seed" in res[k][1]
    m = load_manifest(out)
    assert m["seed"] == (1 if ok == {"b"} else 0)
    keys = [g.key for s in m["shards"] for g in iter_shard(out / s["path"])]
    assert len(keys) == len(set(keys)) == 6


def test_a_refused_config_does_not_claim_the_out_dir(tmp_path):
    from test_generate import SMALL, make_cfg

    from sparq.config import ConfigError
    from sparq.dataset.generate import generate

    with pytest.raises(ConfigError, match="num_scenes"):
        generate(make_cfg(tmp_path, *SMALL, "dataset.num_scenes=-1"))
    assert not (tmp_path / "jobs" / "config.yaml").exists()
    generate(make_cfg(tmp_path, "dataset.num_scenes=4", "dataset.failures_per_scene=1", "dataset.scenes_per_shard=2",
                      "dataset.splits.train=1.0", "dataset.splits.val=0.0", "dataset.splits.test=0.0"))
    assert json.loads((tmp_path / "manifest.json").read_text())["splits"]["train"]["groups"] == 4
