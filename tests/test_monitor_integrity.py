"""The export, the bundle and the monitor against careless and hostile inputs (issue 29).

Export never destroys a folder that is not an earlier bundle; a bundle runs only the weights it
was exported with and only with the ``monitor.json`` it was exported with; an edited plan buffer
is never scored with the features of its old content; reports and candidates that no monitor can
mean are refused naming the field and the bound. The networks here are tiny and untrained
(random weights are all a weight-swap test needs), exported once per module.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from model_data import fan_of_plans

from sparq.monitor import BundleError, SparqMonitor
from sparq.monitor.bundle import (
    MONITOR_JSON, ONNX_FILE, PT2_FILE, REFERENCE_FILE, check_export_target, export_bundle, info_digest, sha256,
)

REPO = Path(__file__).resolve().parents[1]
REPORT = np.array([20.0, 0.0, 0.0, 5.0, 4.6, 1.9, 0.0, 1.0])


def _fault_injection():
    spec = importlib.util.spec_from_file_location("fault_injection_runtime",
                                                  REPO / "benchmarks" / "fault_injection_runtime.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # (its dataclass looks its module up)
    spec.loader.exec_module(mod)
    return mod


FI = _fault_injection()
road_scene = FI.road_scene


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> dict:
    """Three bundles: b (d_model 16, seed 1), c (d_model 24, seed 0), and a (d_model 16, seed 0),
    exported into a copy of b (an earlier bundle, which the export replaces)."""
    return FI.make_bundles(tmp_path_factory.mktemp("integrity"))


def rewrite_info(bundle: Path, edit, redigest: bool = False) -> None:
    info = json.loads((bundle / MONITOR_JSON).read_text())
    edit(info)
    if redigest:
        info["digest"] = info_digest(info)
    (bundle / MONITOR_JSON).write_text(json.dumps(info))


# ---- export writes only where it may ----------------------------------------------------------
def tree_of(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_export_refuses_the_project_folder_and_its_parents(bundles):
    ckpt = bundles["a_ckpt"]
    before = sorted(p.name for p in REPO.iterdir())
    for target in (REPO, REPO.parent, Path("/")):
        with pytest.raises(BundleError, match="project folder"):
            export_bundle(ckpt, target, scene_dt=0.1)
    assert sorted(p.name for p in REPO.iterdir()) == before


def test_export_refuses_a_folder_with_other_files_and_leaves_every_file(bundles, tmp_path):
    """out_dir = a parent folder (its siblings), or a folder of anything else: refused, nothing touched."""
    parent = tmp_path / "work"
    (parent / "notes").mkdir(parents=True)
    (parent / "notes" / "a.txt").write_text("keep me")
    (parent / "results.csv").write_text("1,2,3")
    before = tree_of(parent)
    with pytest.raises(BundleError, match=r"is not empty and is not a monitor bundle.*notes"):
        export_bundle(bundles["a_ckpt"], parent, scene_dt=0.1)
    with pytest.raises(BundleError, match="is not empty and is not a monitor bundle"):
        export_bundle(bundles["a_ckpt"], parent / "notes", scene_dt=0.1)
    assert tree_of(parent) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["work"]  # no temporary folder left behind
    bundle_plus = tmp_path / "bundle_plus"
    shutil.copytree(bundles["a"], bundle_plus)
    (bundle_plus / "my_notes.md").write_text("mine")
    with pytest.raises(BundleError, match=r"also holds \['my_notes.md'\]"):
        export_bundle(bundles["a_ckpt"], bundle_plus, scene_dt=0.1)
    assert (bundle_plus / "my_notes.md").read_text() == "mine"
    (tmp_path / "file").write_text("x")
    with pytest.raises(BundleError, match="not a folder"):
        check_export_target(tmp_path / "file")


def test_export_refuses_the_checkpoints_folder_and_its_parents(bundles):
    ckpt = bundles["a_ckpt"]
    before = ckpt.read_bytes()
    for target in (ckpt.parent, ckpt.parent.parent):
        with pytest.raises(BundleError, match="holds the checkpoint being exported"):
            export_bundle(ckpt, target, scene_dt=0.1)
    assert ckpt.read_bytes() == before


def test_export_replaces_an_earlier_bundle_and_fills_an_empty_folder(bundles, tmp_path):
    check_export_target(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    check_export_target(tmp_path / "empty")
    again = bundles["a"]  # the fixture exported a into a copy of bundle b: replaced
    assert sha256(again / PT2_FILE) != sha256(bundles["b"] / PT2_FILE)
    assert sorted(p.name for p in again.parent.iterdir()) == ["a", "b", "c"]  # nothing left aside
    assert SparqMonitor.load(again, backend="eager").info["checkpoint"]["sha256"] == sha256(bundles["a_ckpt"])


# ---- a bundle runs only its own weights and its own monitor.json ------------------------------
def scores(bundle: Path, backend: str) -> np.ndarray:
    m = SparqMonitor.load(bundle, backend=backend, threads=1)
    return m.score(road_scene(), REPORT, fan_of_plans(8.0, 24)).probs


@pytest.mark.parametrize("donor", ["b", "c"])  # same shape other weights; another d_model
def test_an_onnx_file_from_another_bundle_is_refused_even_with_its_hash_rewritten(bundles, donor, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(bundles["a"], bad)
    shutil.copy(bundles[donor] / ONNX_FILE, bad / ONNX_FILE)
    with pytest.raises(BundleError, match="model.onnx does not match monitor.json"):
        SparqMonitor.load(bad, backend="onnx")
    rewrite_info(bad, lambda i: i["files"].__setitem__(ONNX_FILE, sha256(bad / ONNX_FILE)))
    with pytest.raises(BundleError, match="does not match its digest"):
        SparqMonitor.load(bad, backend="onnx")
    rewrite_info(bad, lambda i: None, redigest=True)  # a careful forger: the digest recomputed too
    with pytest.raises(BundleError, match=r"the onnx backend \(model.onnx\) does not compute what was exported"):
        SparqMonitor.load(bad, backend="onnx")


def test_a_pt2_file_of_the_same_shape_from_another_bundle_is_refused(bundles, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(bundles["a"], bad)
    shutil.copy(bundles["b"] / PT2_FILE, bad / PT2_FILE)
    rewrite_info(bad, lambda i: i["files"].__setitem__(PT2_FILE, sha256(bad / PT2_FILE)), redigest=True)
    for backend in ("eager", "pt2"):
        with pytest.raises(BundleError, match="does not compute what was exported"):
            SparqMonitor.load(bad, backend=backend)


@pytest.mark.parametrize("files", [{}, "partial", "none"])
def test_an_empty_or_partial_files_map_is_refused(bundles, tmp_path, files):
    bad = tmp_path / "bad"
    shutil.copytree(bundles["a"], bad)

    def edit(info):
        if files == "none":
            info["files"] = None
        elif files == "partial":
            del info["files"][ONNX_FILE]
        else:
            info["files"] = {}
    rewrite_info(bad, edit, redigest=True)
    with pytest.raises(BundleError, match="'files' must list exactly"):
        SparqMonitor.load(bad, backend="onnx")


@pytest.mark.parametrize("edit", [lambda i: i["features"].__setitem__("position_scale", 5.0),
                                  lambda i: i["scene"].__setitem__("dt", 0.2),
                                  lambda i: i.__delitem__("digest")], ids=["position_scale", "scene_dt", "no_digest"])
def test_an_edited_monitor_json_is_refused(bundles, tmp_path, edit):
    bad = tmp_path / "bad"
    shutil.copytree(bundles["a"], bad)
    rewrite_info(bad, edit)
    with pytest.raises(BundleError, match="digest"):
        SparqMonitor.load(bad, backend="eager")


def test_a_damaged_reference_file_is_refused(bundles, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(bundles["a"], bad)
    (bad / REFERENCE_FILE).write_bytes((bad / REFERENCE_FILE).read_bytes()[:100])
    rewrite_info(bad, lambda i: i["files"].__setitem__(REFERENCE_FILE, sha256(bad / REFERENCE_FILE)), redigest=True)
    with pytest.raises(BundleError, match="reference.npz: unreadable or incomplete"):
        SparqMonitor.load(bad, backend="eager")


def test_the_backends_of_a_sound_bundle_load_and_agree(bundles):
    p = {b: scores(bundles["a"], b) for b in ("eager", "pt2", "onnx")}
    assert np.abs(p["pt2"] - p["eager"]).max() <= 1e-4 and np.abs(p["onnx"] - p["eager"]).max() <= 1e-4


# ---- no stale scores ---------------------------------------------------------------------------
def test_a_plan_buffer_edited_in_place_is_scored_afresh(bundles):
    m = SparqMonitor.load(bundles["a"], backend="eager", threads=1)
    scene, plans = road_scene(), fan_of_plans(8.0, 24)
    first = m.score(scene, REPORT, plans).probs
    plans.traj[:] = fan_of_plans(2.0, 24).traj  # the planner reuses its buffer for the next cycle
    again = m.score(scene, REPORT, plans).probs
    fresh = SparqMonitor.load(bundles["a"], backend="eager", threads=1).score(scene, REPORT, plans).probs
    assert np.abs(first - fresh).max() > 1e-3  # the edit matters to this network
    np.testing.assert_array_equal(again, fresh)


def test_a_map_edited_in_place_is_scored_afresh(bundles):
    m = SparqMonitor.load(bundles["a"], backend="eager", threads=1)
    scene, plans = road_scene(), fan_of_plans(8.0, 24)
    m.score(scene, REPORT, plans)
    with pytest.raises(ValueError, match="read-only"):  # scene and map arrays are read-only...
        scene.map.lane_xy[:, 1] += 1.0
    scene.map.lane_xy.flags.writeable = True  # ...but a caller can force its way in
    scene.map.lane_xy[:, 1] += 1.0  # the map's lanes moved 1 m in the same arrays
    again = m.score(scene, REPORT, plans).probs
    fresh = SparqMonitor.load(bundles["a"], backend="eager", threads=1).score(scene, REPORT, plans).probs
    np.testing.assert_array_equal(again, fresh)
    scene.map.lane_xy[3, 0] = np.nan  # and an edited map is checked for NaN again
    with pytest.raises(ValueError, match="scene.map.lane_xy: non-finite"):
        m.score(scene, REPORT, plans)


# ---- reports and arguments a monitor cannot mean ----------------------------------------------
def with_field(i: int, v) -> list:
    r = REPORT.astype(object).copy()
    r[i] = v
    return list(r)


BAD_REPORTS = [
    ("x far", with_field(0, 1e12), r"report.x/y: .* beyond monitor.report.max_distance = 150 m"),
    ("speed negative", with_field(3, -50.0), r"report.speed: must be in \[0, 80\] m/s"),
    ("speed huge", with_field(3, 1e6), r"report.speed: must be in \[0, 80\] m/s"),
    ("length huge", with_field(4, 1e6), r"report.length: must be in \[0.1, 30\] m"),
    ("width zero", with_field(5, 0.0), r"report.width: must be in \[0.1, 30\] m"),
    ("valid 0.3", with_field(7, 0.3), r"report.valid: must be exactly 0 \(no report\) or 1, got 0.3"),
    ("valid -5", with_field(7, -5.0), r"report.valid: must be exactly 0 \(no report\) or 1, got -5"),
    ("valid 0.7", with_field(7, 0.7), r"report.valid: must be exactly 0"),
    ("type 2.5", with_field(6, 2.5), r"report.type: must be an integer agent type"),
    ("type 9", with_field(6, 9.0), r"report.type: must be an integer agent type"),
    ("complex", REPORT + 1j, r"report: expected 10 numbers .* as real numbers, .* \(complex\)"),
    ("string", with_field(0, "abc"), r"report: expected 10 numbers .* as real numbers, .*not numeric"),
    ("ragged", [1.0, [2.0, 3.0]], r"report: expected 10 numbers"),
]


@pytest.fixture(scope="module")
def monitor(bundles) -> SparqMonitor:
    return SparqMonitor.load(bundles["a"], backend="eager", threads=1)


@pytest.mark.parametrize("report,match", [b[1:] for b in BAD_REPORTS], ids=[b[0] for b in BAD_REPORTS])
def test_a_report_no_monitor_can_mean_is_refused_naming_the_field(monitor, report, match):
    m = monitor
    with pytest.raises(ValueError, match=match):
        m.score(road_scene(), report, fan_of_plans(8.0, 8))


def test_report_bounds_come_from_the_config(bundles):
    m = SparqMonitor.load(bundles["a"], backend="eager", threads=1,
                          report={"max_distance": 10.0, "max_speed": 80.0, "min_size": 0.1, "max_size": 30.0})
    with pytest.raises(ValueError, match="max_distance = 10 m"):
        m.score(road_scene(), REPORT, fan_of_plans(8.0, 8))  # 20 m away
    from sparq.config import ConfigError
    with pytest.raises(ConfigError, match="monitor.report.max_speed: must be a finite number > 0"):
        SparqMonitor.load(bundles["a"], backend="eager",
                          report={"max_distance": 10.0, "max_speed": -1, "min_size": 0.1, "max_size": 30.0})


@pytest.mark.parametrize("candidate,match", [(2.7, "must be an integer plan index"), ("3", "must be an integer"),
                                             (True, "must be an integer"), (np.float64(1.0), "must be an integer"),
                                             (-1, "is not a plan index"), (8, "is not a plan index")])
def test_repair_refuses_a_candidate_that_is_not_a_plan_index(monitor, candidate, match):
    m = monitor
    with pytest.raises((TypeError, ValueError), match=f"candidate: .*{match}"):
        m.repair(road_scene(), REPORT, fan_of_plans(8.0, 8), candidate)
    assert m.repair(road_scene(), REPORT, fan_of_plans(8.0, 8), np.int64(3)).index in range(8)


def test_plans_of_another_horizon_are_refused(monitor):
    m = monitor
    plans = fan_of_plans(8.0, 8)
    longer = np.concatenate([plans.traj, plans.traj[:, -10:]], axis=1)
    with pytest.raises(ValueError, match=r"plans.traj: 61 steps per plan, but the model takes 51"):
        m.score(road_scene(), REPORT, longer)


def test_fault_injection_leaves_no_silent_case(bundles, tmp_path):
    """benchmarks/fault_injection_runtime.py on the module's bundles: every case refused naming
    its fault (or scored afresh), no file destroyed."""
    rows = FI.run(tmp_path, bundles)
    bad = [r for r in rows if not r[2]]
    assert not bad, "\n".join(f"{c}: {o}" for c, o, _ in bad)
    assert len(rows) == len(FI.CASES) >= 30


def test_the_export_callback_refuses_its_folder_before_training(tmp_path):
    """train.py with callbacks.export_bundle.enabled into a folder of other files: refused when
    fitting starts, not after the training (and the folder is left as it was)."""
    from types import SimpleNamespace

    from callbacks.export import ExportMonitorBundle

    (tmp_path / "mine.txt").write_text("keep")
    cb = ExportMonitorBundle(str(tmp_path), enabled=True)
    with pytest.raises(BundleError, match="is not empty and is not a monitor bundle"):
        cb.on_fit_start(SimpleNamespace(is_global_zero=True), None)
    assert (tmp_path / "mine.txt").read_text() == "keep"
    ExportMonitorBundle(str(tmp_path), enabled=False).on_fit_start(SimpleNamespace(is_global_zero=True), None)
