"""Fault injection on the deployed side: the export, the bundle and the runtime monitor, tried
with the careless and hostile inputs a user meets. No case may pass silently.

    python benchmarks/fault_injection_runtime.py [--keep DIR]

Three tiny networks of random weights (d_model 16 seed 0 and 1, d_model 24) are exported to
bundles; then each case does what a user might (export into the project, a parent folder or the
checkpoints folder; copy a model file from another bundle and rewrite its hash, or the digest too;
empty the ``files`` map; edit ``features.position_scale`` or ``scene.dt``; edit a plan buffer in
place between two calls; send reports no monitor can mean; pass a candidate that is not a plan
index). A case is ``ok`` when it is refused with an error naming the problem and, for the export
cases, every unrelated file is still there; or, for the stale-score case, when the second score
equals a fresh monitor's. Prints one line per case and exits 1 if any case was silent.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

REPORT = np.array([20.0, 0.0, 0.0, 5.0, 4.6, 1.9, 0.0, 1.0])  # a car 20 m ahead, 5 m/s


def tiny_hparams(d_model: int) -> dict:
    """The model hyper-parameters of ``conf/model`` with a tiny network of width ``d_model``."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(REPO / "conf")):
        cfg = compose("train", overrides=[f"model.net.d_model={d_model}", "model.net.num_heads=2",
                                          "model.net.mlp_ratio=2", "model.backbone.scene_layers=1",
                                          "model.backbone.plan_layers=1", "model.backbone.decoder_layers=1"])
    m = OmegaConf.to_container(cfg.model, resolve=True)
    return {k: m[k] for k in ("net", "backbone", "head", "features")}


def write_checkpoint(path: Path, d_model: int, seed: int) -> Path:
    """A ``SparqModule``-style checkpoint (state dict and hyper-parameters) of random weights."""
    import torch

    from sparq.monitor.net import build_inference_net

    torch.manual_seed(seed)
    hp = tiny_hparams(d_model)
    model, _ = build_inference_net(hp)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": hp}, path)
    return path


def make_bundles(root: Path) -> dict[str, Path]:
    """Bundles ``b`` (d_model 16, seed 1), ``c`` (d_model 24) and ``a`` (d_model 16, seed 0;
    exported into a copy of ``b``, which the export replaces), with their checkpoints."""
    from sparq.monitor.bundle import export_bundle

    out: dict[str, Path] = {}
    for name, d, seed in (("b", 16, 1), ("c", 24, 0), ("a", 16, 0)):
        ckpt = write_checkpoint(root / "ckpt" / name / "model.ckpt", d, seed)
        if name == "a":
            shutil.copytree(out["b"], root / "bundles" / "a")
        out[name] = export_bundle(ckpt, root / "bundles" / name, scene_dt=0.1)
        out[f"{name}_ckpt"] = ckpt
    return out


def road_scene():
    from sparq.scene.model import VEHICLE
    from sparq.scenes.handmade import make_scene, straight_road

    agents = [((30.0, 0.0, 0.0, 4.0), VEHICLE), ((-15.0, 3.5, 0.0, 6.0), VEHICLE)]
    return make_scene(straight_road(2), (0.0, 0.0, 0.0, 8.0), agents=agents)


def fan_of_plans(n: int = 16, speed: float = 8.0):
    """``n`` constant-acceleration plans along the road, 51 steps of 0.1 s."""
    from sparq.planning.plans import Plans

    acc = np.linspace(-4.0, 2.0, n)
    t = np.arange(51) * 0.1
    v = np.maximum(speed + acc[:, None] * t, 0.0)
    x = np.concatenate([np.zeros((n, 1)), np.cumsum(v[:, 1:] * 0.1, axis=1)], axis=1)
    z = np.zeros_like(v)
    traj = np.stack([x, z, z, v, np.broadcast_to(acc[:, None], v.shape), z], axis=-1)
    return Plans(traj=np.ascontiguousarray(traj), mask=np.ones(n, bool))


@dataclass
class Ctx:
    work: Path
    bundles: dict[str, Path]
    _monitor: object = None

    def monitor(self):
        """Bundle a's monitor (eager, one thread), loaded once: the input cases share it."""
        if self._monitor is None:
            from sparq.monitor import SparqMonitor

            self._monitor = SparqMonitor.load(self.bundles["a"], backend="eager", threads=1)
        return self._monitor


def _tree(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


# ---- the cases: each raises (refused) or returns a note (accepted) ---------------------------
def _export(target: Callable[[Ctx], Path], survivors: Callable[[Ctx], Path]) -> Callable[[Ctx], str]:
    """Export bundle a's checkpoint into ``target``; the files under ``survivors`` must survive."""
    def case(c: Ctx) -> str:
        from sparq.monitor.bundle import export_bundle

        keep = survivors(c)
        before = {p.name for p in keep.iterdir()} if keep == REPO or keep in REPO.parents else _tree(keep)
        try:
            export_bundle(c.bundles["a_ckpt"], target(c), scene_dt=0.1)
        finally:
            after = {p.name for p in keep.iterdir()} if keep == REPO or keep in REPO.parents else _tree(keep)
            if after != before:
                raise AssertionError(f"DESTROYED: files under {keep} changed")
        return "SILENT: exported"
    return case


def _workdir(c: Ctx) -> Path:
    d = c.work / "user_folder"
    if not d.exists():
        (d / "notes").mkdir(parents=True)
        (d / "notes" / "todo.txt").write_text("keep me")
        (d / "results.csv").write_text("1,2,3\n")
    return d


def _copy(c: Ctx, name: str = "a") -> Path:
    d = c.work / "case"
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(c.bundles[name], d)
    return d


def _edit_info(d: Path, edit: Callable[[dict], None], redigest: bool = False) -> None:
    from sparq.monitor.bundle import MONITOR_JSON, info_digest

    info = json.loads((d / MONITOR_JSON).read_text())
    edit(info)
    if redigest:
        info["digest"] = info_digest(info)
    (d / MONITOR_JSON).write_text(json.dumps(info))


def _load_and_score(d: Path, backend: str) -> str:
    from sparq.monitor import SparqMonitor

    m = SparqMonitor.load(d, backend=backend, threads=1)
    m.score(road_scene(), REPORT, fan_of_plans())
    return f"SILENT: loaded with {backend} and scored"


def _swap(file: str, donor: str, rehash: bool, redigest: bool, backend: str) -> Callable[[Ctx], str]:
    def case(c: Ctx) -> str:
        from sparq.monitor.bundle import sha256

        d = _copy(c)
        shutil.copy(c.bundles[donor] / file, d / file)
        if rehash:
            _edit_info(d, lambda i: i["files"].__setitem__(file, sha256(d / file)), redigest)
        return _load_and_score(d, backend)
    return case


def _info(edit: Callable[[dict], None], redigest: bool = False, backend: str = "onnx") -> Callable[[Ctx], str]:
    def case(c: Ctx) -> str:
        d = _copy(c)
        _edit_info(d, edit, redigest)
        return _load_and_score(d, backend)
    return case


def _truncated_reference(c: Ctx) -> str:
    from sparq.monitor.bundle import REFERENCE_FILE, sha256

    d = _copy(c)
    (d / REFERENCE_FILE).write_bytes((d / REFERENCE_FILE).read_bytes()[:100])
    _edit_info(d, lambda i: i["files"].__setitem__(REFERENCE_FILE, sha256(d / REFERENCE_FILE)), redigest=True)
    return _load_and_score(d, "eager")


def _stale(c: Ctx) -> str:
    from sparq.monitor import SparqMonitor

    m = SparqMonitor.load(c.bundles["a"], backend="eager", threads=1)
    scene, plans = road_scene(), fan_of_plans()
    m.score(scene, REPORT, plans)
    plans.traj[:] = fan_of_plans(speed=2.0).traj  # the planner reuses its buffer
    again = m.score(scene, REPORT, plans).probs
    fresh = SparqMonitor.load(c.bundles["a"], backend="eager", threads=1).score(scene, REPORT, plans).probs
    if not np.array_equal(again, fresh):
        return f"SILENT: stale scores (max |dprob| {np.abs(again - fresh).max():.3f} against a fresh monitor)"
    return "FRESH: the edited buffer was scored afresh"


def _report(i: int, value) -> Callable[[Ctx], str]:
    def case(c: Ctx) -> str:
        r = REPORT.astype(object).copy()
        r[i] = value
        report = REPORT + 1j if value == "complex" else list(r)
        c.monitor().score(road_scene(), report, fan_of_plans())
        return "SILENT: scored"
    return case


def _candidate(value) -> Callable[[Ctx], str]:
    def case(c: Ctx) -> str:
        c.monitor().repair(road_scene(), REPORT, fan_of_plans(), value)
        return "SILENT: repaired"
    return case


def _long_plans(c: Ctx) -> str:
    p = fan_of_plans()
    traj = np.concatenate([p.traj, p.traj[:, -10:]], axis=1)
    c.monitor().score(road_scene(), REPORT, traj)
    return "SILENT: scored (cut to the model's horizon)"


CASES: list[tuple[str, Callable[[Ctx], str], str]] = [  # (case, action, what the refusal must name)
    ("export: out_dir = the project folder", _export(lambda c: REPO, lambda c: REPO), "project folder"),
    ("export: out_dir = a parent of the project", _export(lambda c: REPO.parent, lambda c: REPO), "project folder"),
    ("export: out_dir = a folder of other files", _export(_workdir, _workdir), "not a monitor bundle"),
    ("export: out_dir = a subfolder of it", _export(lambda c: _workdir(c) / "notes", _workdir), "not a monitor bundle"),
    ("export: out_dir = the checkpoints folder", _export(lambda c: c.bundles["a_ckpt"].parent,
                                                        lambda c: c.bundles["a_ckpt"].parent), "holds the checkpoint"),
    ("export: out_dir = a parent of the checkpoints", _export(lambda c: c.bundles["a_ckpt"].parents[1],
                                                             lambda c: c.bundles["a_ckpt"].parents[1]), "holds the checkpoint"),
    ("bundle: onnx of d_model 24, hash rewritten", _swap("model.onnx", "c", True, False, "onnx"), "digest"),
    ("bundle: onnx of d_model 24, hash and digest rewritten", _swap("model.onnx", "c", True, True, "onnx"),
     "does not compute what was exported"),
    ("bundle: onnx of another seed, hash and digest rewritten", _swap("model.onnx", "b", True, True, "onnx"),
     "does not compute what was exported"),
    ("bundle: onnx of d_model 24, hash not rewritten", _swap("model.onnx", "c", False, False, "onnx"),
     "does not match monitor.json"),
    ("bundle: pt2 of another seed, hash and digest rewritten (eager)", _swap("model.pt2", "b", True, True, "eager"),
     "does not compute what was exported"),
    ("bundle: pt2 of another seed, hash and digest rewritten (pt2)", _swap("model.pt2", "b", True, True, "pt2"),
     "does not compute what was exported"),
    ("bundle: onnx entry deleted from files", _info(lambda i: i["files"].pop("model.onnx")), "digest"),
    ("bundle: onnx entry deleted, digest rewritten", _info(lambda i: i["files"].pop("model.onnx"), True),
     "'files' must list exactly"),
    ('bundle: "files": {}, digest rewritten', _info(lambda i: i.__setitem__("files", {}), True),
     "'files' must list exactly"),
    ("bundle: features.position_scale 50 -> 5", _info(lambda i: i["features"].__setitem__("position_scale", 5.0)),
     "digest"),
    ("bundle: scene.dt 0.1 -> 0.2", _info(lambda i: i["scene"].__setitem__("dt", 0.2), backend="eager"), "digest"),
    ("bundle: digest removed", _info(lambda i: i.pop("digest"), backend="eager"), "digest"),
    ("bundle: reference.npz truncated, hash and digest rewritten", _truncated_reference, "reference.npz"),
    ("monitor: plan buffer edited in place between calls", _stale, ""),
    ("monitor: report x = 1e12 m", _report(0, 1e12), "report.x/y"),
    ("monitor: report speed = -50 m/s", _report(3, -50.0), "report.speed"),
    ("monitor: report speed = 1e6 m/s", _report(3, 1e6), "report.speed"),
    ("monitor: report length = 1e6 m", _report(4, 1e6), "report.length"),
    ("monitor: report width = 0", _report(5, 0.0), "report.width"),
    ("monitor: report valid = 0.3", _report(7, 0.3), "report.valid"),
    ("monitor: report valid = -5", _report(7, -5.0), "report.valid"),
    ("monitor: report valid = 0.7", _report(7, 0.7), "report.valid"),
    ("monitor: report type = 2.5", _report(6, 2.5), "report.type"),
    ("monitor: report complex", _report(0, "complex"), "complex"),
    ("monitor: report non-numeric", _report(0, "abc"), "not numeric"),
    ("monitor: repair candidate 2.7", _candidate(2.7), "candidate"),
    ('monitor: repair candidate "3"', _candidate("3"), "candidate"),
    ("monitor: repair candidate True", _candidate(True), "candidate"),
    ("monitor: repair candidate 99", _candidate(99), "candidate"),
    ("monitor: plans of 61 steps (model takes 51)", _long_plans, "plans.traj"),
]


def run(work: Path, bundles: dict[str, Path] | None = None) -> list[tuple[str, str, bool]]:
    """Every ``(case, outcome, ok)``; ``bundles`` from :func:`make_bundles` (made under ``work``
    when not given)."""
    import logging

    logging.getLogger("sparq").setLevel(logging.ERROR)
    c = Ctx(work=work, bundles=bundles or make_bundles(work))
    rows = []
    for case, action, name in CASES:
        try:
            note = action(c)
        except AssertionError as e:
            rows.append((case, str(e), False))
            continue
        except Exception as e:  # noqa: BLE001 - every refusal is reported
            msg = str(e).replace(str(work) + "/", "").replace(str(REPO), "<repo>").replace(str(REPO.parent), "<repo>/..")
            msg = msg.replace("\n", " ")
            ok = name in msg
            rows.append((case, f"refused{'' if ok else f' WITHOUT NAMING {name!r}'}: {type(e).__name__}: {msg[:140]}", ok))
            continue
        rows.append((case, note, note.startswith("FRESH")))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--keep", type=Path, default=None, help="work in DIR and keep it (default: a temporary folder)")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = a.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        rows = run(work)
    width = max(len(c) for c, *_ in rows)
    for case, outcome, _ in rows:
        print(f"{case:<{width}}  {outcome}")
    bad = [r for r in rows if not r[2]]
    print(f"\n{len(rows)} cases: {len(rows) - len(bad)} refused naming the fault (or scored afresh), "
          f"{len(bad)} silent or destructive")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
