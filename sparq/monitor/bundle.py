"""Monitor bundles: a checkpoint exported to a self-describing directory, and reading it back.

A bundle directory holds

- ``model.pt2``: the network and its head as a ``torch.export`` program, dynamic in the number of
  scenes, plans, agents and road polylines (exported with a batch of 2, see SPEC 10);
- ``model.onnx``: the same graph from the dynamo ONNX exporter, for onnxruntime;
- ``reference.npz``: a few fixed network inputs (the synthetic parity cases) and the eager
  network's outputs on them at export: what any artifact of this bundle must compute;
- ``monitor.json``: what the inputs mean and how they were made (feature config, network and head
  config, class thresholds, scene time step and history), the code version, the SHA-256 of the
  checkpoint, of the dataset manifest and of every file above, the parameter count, the
  parity of pt2 and ONNX against eager PyTorch measured at export, and ``digest``: the SHA-256 of
  its own content (everything but ``digest``, canonical JSON).

Integrity at load (:func:`read_bundle_info`, :func:`check_reference`): the digest must match (an
edited ``features.position_scale`` or ``scene.dt`` changes what the inputs mean), ``files`` must
list exactly the bundle's files and each must match its hash, and the network that will run (and
the eager network rebuilt from ``monitor.json`` with the weights of ``model.pt2``) must reproduce
the recorded outputs on the recorded inputs, so weights copied in from another bundle are refused
even when the hashes were rewritten to match.

Export writes only into a folder that is absent, empty or an earlier bundle
(:func:`check_export_target`), never into the project, a parent of it or a folder that holds the
checkpoint. A bundle is written under a temporary name and renamed into place when complete.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import os
import shutil
import tempfile
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sparq.config import CONF_DIR, code_version
from sparq.failures import FAILURE_DIM, REPORT_FEATURES, REPORT_GROUPS
from sparq.models.features import BASE_FEATURES, FeatureConfig
from sparq.planning.reward import CLASS_NAMES
from sparq.monitor.backends import OnnxBackend, TorchBackend
from sparq.monitor.net import (
    NET_INPUTS, NET_OUTPUTS, InferenceNet, build_inference_net, count_parameters, example_inputs, load_state,
)

BUNDLE_FORMAT = "sparq-monitor-bundle"
BUNDLE_VERSION = 2  # 2: monitor.json's own digest, reference.npz
MONITOR_JSON, PT2_FILE, ONNX_FILE, REFERENCE_FILE = "monitor.json", "model.pt2", "model.onnx", "reference.npz"
BUNDLE_FILES = (PT2_FILE, ONNX_FILE, REFERENCE_FILE)  # every file monitor.json must list and hash
HPARAM_KEYS = ("net", "backbone", "head", "features")
REFERENCE_CASES = ("one_plan", "no_agents", "batch_of_3")  # parity cases stored in reference.npz
PROJECT_ROOT = CONF_DIR.parent


class BundleError(ValueError):
    """A bundle or checkpoint is unusable; the message names the file and the problem."""


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ---- checkpoints ------------------------------------------------------------------------------
def read_checkpoint(path: str | Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """``(hyper-parameters, state dict)`` of a Lightning ``.ckpt`` of ``SparqModule``, read with
    ``torch.load(weights_only=True)`` (no Lightning import, no code from the file is run)."""
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"{path}: no such checkpoint file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure to read is an unusable file
        raise BundleError(f"{path}: cannot read the checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, Mapping) or "state_dict" not in ckpt or "hyper_parameters" not in ckpt:
        raise BundleError(f"{path}: not a Lightning checkpoint (needs 'state_dict' and 'hyper_parameters')")
    hp = dict(ckpt["hyper_parameters"])
    missing = [k for k in HPARAM_KEYS if k not in hp]
    if missing:
        raise BundleError(f"{path}: hyper-parameters lack {missing} (not a SparqModule checkpoint)")
    return {k: hp[k] for k in HPARAM_KEYS}, dict(ckpt["state_dict"])


def model_from_checkpoint(path: str | Path) -> tuple[InferenceNet, FeatureConfig, dict[str, Any]]:
    """The eval-mode network of a checkpoint, its feature config and its hyper-parameters."""
    hp, state = read_checkpoint(path)
    model, features = build_inference_net(hp)
    load_state(model, state, str(path))
    return model, features, hp


# ---- export -----------------------------------------------------------------------------------
def _dynamic_shapes() -> dict[str, dict[int, Any]]:
    D = torch.export.Dim.DYNAMIC
    return {"ego": {0: D}, "ego_mask": {0: D}, "agents": {0: D, 1: D}, "agents_mask": {0: D, 1: D},
            "road": {0: D, 1: D}, "road_mask": {0: D, 1: D}, "monitor": {0: D}, "plans": {0: D, 1: D}}


def export_program(model: InferenceNet, features: FeatureConfig) -> torch.export.ExportedProgram:
    """``torch.export`` of the network, dynamic in scenes, agents, polylines and plans. The example
    has 2 of each and more (a size-1 example would specialise that size, SPEC 10); the program
    still accepts 1."""
    return torch.export.export(model, example_inputs(features, batch=2, agents=3, polylines=5, plans=4),
                               dynamic_shapes=_dynamic_shapes())


def export_onnx(program: torch.export.ExportedProgram, path: Path, opset: int | None = None) -> None:
    """The program through the dynamo ONNX exporter, one self-contained file."""
    kw = {} if opset is None else {"opset_version": int(opset)}
    onx = torch.onnx.export(program, dynamo=True, input_names=list(NET_INPUTS), output_names=list(NET_OUTPUTS),
                            verbose=False, **kw)
    onx.save(str(path), external_data=False)


def parity_cases(features: FeatureConfig, seed: int = 0) -> list[tuple[str, tuple[np.ndarray, ...]]]:
    """Synthetic inputs at the edges of the dynamic sizes: 1 plan, 0 agents (one masked padding
    agent, as the runtime sends), the most agents and polylines the model takes, and a mixed batch."""
    A, R = features.max_agents, features.max_polylines
    cases = {"one_plan": (1, 4, 20, 1), "no_agents": (1, 1, 30, 64), "max_agents_polylines": (1, A, R, 256),
             "batch_of_3": (3, 7, 40, 33)}
    out = []
    for i, (name, (b, a, r, n)) in enumerate(cases.items()):
        x = [t.numpy() for t in example_inputs(features, b, a, r, n, seed=seed + i)]
        if name == "no_agents":
            x[2][:] = 0.0
            x[3][:] = False
        out.append((name, tuple(x)))
    return out


def parity(reference: Any, other: Any, head: torch.nn.Module,
           batches: Iterable[tuple[Sequence[np.ndarray], np.ndarray]]) -> dict[str, Any]:
    """Max |probability difference| and class disagreements of ``other`` against ``reference``
    over ``(inputs, plans_mask)`` batches (valid plans only)."""
    max_dp, mismatches, plans, samples = 0.0, 0, 0, 0
    for inputs, mask in batches:
        p0, o0 = reference(inputs)
        p1, o1 = other(inputs)
        m = np.asarray(mask, bool)
        c0 = head.classes(torch.from_numpy(o0)).numpy()
        c1 = head.classes(torch.from_numpy(o1)).numpy()
        if m.any():
            max_dp = max(max_dp, float(np.abs(p0[m] - p1[m]).max()))
        mismatches += int((c0[m] != c1[m]).sum())
        plans += int(m.sum())
        samples += int(m.shape[0])
    return {"samples": samples, "plans": plans, "max_abs_dprob": max_dp, "class_mismatches": mismatches}


def _head_thresholds(head_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """How classes are read from the head: argmax of 3 logits, or thresholds on predicted R."""
    if head_cfg.get("name") in ("regression", "collision"):
        return {"rule": "reward thresholds" if head_cfg.get("name") == "regression"
                else "reward thresholds on the composed reward (out[..., 0])",
                "safe_above": float(head_cfg["safe_above"]), "critical_below": float(head_cfg["critical_below"])}
    if head_cfg.get("name") == "effect":
        return {"rule": "argmax of max(perceived class, the reported agent's effect)"}
    return {"rule": "argmax of the class probabilities"}


def check_export_target(out_dir: str | Path, checkpoint: str | Path | None = None) -> None:
    """Refuse, before anything is written, a bundle folder whose replacement would destroy data:
    only an absent folder, an empty one or an earlier bundle (its ``monitor.json`` of this format,
    nothing but bundle files beside it) may be replaced; never the project, a parent of it, the
    checkpoint's folder or a parent of that."""
    out = Path(os.path.abspath(out_dir))
    if out.is_symlink():
        raise BundleError(f"out_dir {out}: is a symbolic link; give the bundle folder itself")
    real = out.resolve()
    root = PROJECT_ROOT.resolve()
    if real == root or real in root.parents:
        raise BundleError(f"out_dir {out}: is the project folder {root} or a parent of it; "
                          "a bundle replaces its folder, give a new folder (e.g. outputs/bundle)")
    if checkpoint is not None:
        ck = Path(checkpoint).resolve()
        if real in ck.parents:
            raise BundleError(f"out_dir {out}: holds the checkpoint being exported ({ck}); "
                              "give a folder of its own for the bundle")
    if not out.exists():
        return
    if not out.is_dir():
        raise BundleError(f"out_dir {out}: exists and is not a folder")
    entries = sorted(p.name for p in out.iterdir())
    if not entries:
        return
    if MONITOR_JSON not in entries:
        shown = ", ".join(entries[:5]) + (f" (and {len(entries) - 5} more)" if len(entries) > 5 else "")
        raise BundleError(f"out_dir {out}: is not empty and is not a monitor bundle (no {MONITOR_JSON}; holds "
                          f"{shown}); a bundle replaces its folder, give an empty or new one")
    try:
        fmt = json.loads((out / MONITOR_JSON).read_text()).get("format")
    except (OSError, ValueError, AttributeError) as e:
        raise BundleError(f"out_dir {out}: {MONITOR_JSON} is not a bundle's ({e}); not replaced") from e
    if fmt != BUNDLE_FORMAT:
        raise BundleError(f"out_dir {out}: {MONITOR_JSON} has format {fmt!r}, not {BUNDLE_FORMAT!r}; not replaced")
    extra = [e for e in entries if e not in (MONITOR_JSON, *BUNDLE_FILES)]
    if extra:
        raise BundleError(f"out_dir {out}: a bundle, but it also holds {extra[:5]}, which replacing it would "
                          "delete; move them out or give another folder")


def info_digest(info: Mapping[str, Any]) -> str:
    """SHA-256 of ``monitor.json``'s content without its ``digest`` (canonical JSON)."""
    body = {k: v for k, v in info.items() if k != "digest"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _write_reference(path: Path, eager: Any, features: FeatureConfig) -> None:
    """The parity cases of :data:`REFERENCE_CASES` and the eager network's outputs on them."""
    arrays: dict[str, np.ndarray] = {}
    for name, x in parity_cases(features):
        if name not in REFERENCE_CASES:
            continue
        probs, out = eager(x)
        for k, a in zip(NET_INPUTS, x):
            arrays[f"{name}/{k}"] = a
        arrays[f"{name}/probs"], arrays[f"{name}/out"] = probs, out
    np.savez_compressed(path, **arrays)


def read_reference(bundle: Path) -> list[tuple[str, tuple[np.ndarray, ...], np.ndarray]]:
    """``(case, inputs, recorded probabilities)`` of ``reference.npz``; refuses a damaged file."""
    path = Path(bundle) / REFERENCE_FILE
    try:
        with np.load(path, allow_pickle=False) as z:
            cases = []
            for name in REFERENCE_CASES:
                x = tuple(z[f"{name}/{k}"] for k in NET_INPUTS)
                cases.append((name, x, z[f"{name}/probs"]))
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise BundleError(f"{path}: unreadable or incomplete reference outputs ({type(e).__name__}: {e}); "
                          "export the bundle again") from e
    return cases


def check_reference(bundle: str | Path, runner: Any, what: str, tolerance: float) -> float:
    """Refuse ``runner`` (a backend or ``inputs -> (probs, out)``) unless it reproduces the
    outputs recorded at export within ``tolerance``; returns the max |probability difference|."""
    worst = 0.0
    for name, x, probs in read_reference(Path(bundle)):
        p, _ = runner(x)
        if np.shape(p) != probs.shape:
            raise BundleError(f"{bundle}: {what} gives outputs of shape {np.shape(p)} on the reference case {name!r}, "
                              f"recorded {probs.shape}")
        worst = max(worst, float(np.abs(np.asarray(p, np.float64) - probs).max()))
    if not worst <= tolerance:
        raise BundleError(f"{bundle}: {what} does not compute what was exported (max |dprob| {worst:.2e} > "
                          f"{tolerance:g} on the reference inputs of {REFERENCE_FILE}): its weights are another "
                          "model's or the file was edited; export the bundle again")
    return worst


def export_bundle(checkpoint: str | Path, out_dir: str | Path, *, scene_dt: float,
                  dataset_manifest: str | Path | None = None,
                  parity_batches: Iterable[tuple[Sequence[np.ndarray], np.ndarray]] = (),
                  parity_tolerance: float = 1e-4, opset: int | None = None) -> Path:
    """Export ``checkpoint`` (a ``SparqModule`` ``.ckpt``) to the bundle directory ``out_dir``.

    ``scene_dt``: the time step of the training scenes; ``dataset_manifest``: the training
    dataset's ``manifest.json`` (its hash goes into ``monitor.json``); ``parity_batches``: real
    ``(inputs, plans_mask)`` batches (e.g. every test sample) on which pt2 and ONNX are compared
    with eager, on top of the synthetic edge cases of :func:`parity_cases`. Raises
    :class:`BundleError` (and writes nothing) when a backend differs from eager by more than
    ``parity_tolerance`` in probability or in any class.
    """
    checkpoint, out_dir = Path(checkpoint), Path(out_dir)
    check_export_target(out_dir, checkpoint)
    model, features, hp = model_from_checkpoint(checkpoint)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        program = export_program(model, features)
        torch.export.save(program, tmp / PT2_FILE)
        export_onnx(program, tmp / ONNX_FILE, opset)
        threads = torch.get_num_threads()
        eager = TorchBackend(model, threads)
        backends = {"pt2": TorchBackend(torch.export.load(tmp / PT2_FILE).module(), threads, name="pt2"),
                    "onnx": OnnxBackend(tmp / ONNX_FILE, threads)}
        real = list(parity_batches)
        synthetic = [(x, np.ones(x[7].shape[:2], bool)) for _, x in parity_cases(features)]
        report: dict[str, Any] = {"tolerance": parity_tolerance}
        for name, backend in backends.items():
            report[name] = {"synthetic": parity(eager, backend, model.head, synthetic)}
            if real:
                report[name]["test_samples"] = parity(eager, backend, model.head, real)
            for what, r in report[name].items():
                if r["max_abs_dprob"] > parity_tolerance or r["class_mismatches"]:
                    raise BundleError(f"export {checkpoint}: {name} differs from eager on the {what} inputs "
                                      f"(max |dprob| {r['max_abs_dprob']:.2e} > {parity_tolerance:g} or "
                                      f"{r['class_mismatches']} class mismatches)")
        _write_reference(tmp / REFERENCE_FILE, eager, features)
        head_cfg = dict(hp["head"])
        info = {
            "format": BUNDLE_FORMAT, "format_version": BUNDLE_VERSION,
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "code_version": code_version(), "torch_version": torch.__version__,
            "checkpoint": {"name": checkpoint.name, "sha256": sha256(checkpoint)},
            "dataset_manifest_sha256": sha256(Path(dataset_manifest)) if dataset_manifest else None,
            "hparams": {k: hp[k] for k in HPARAM_KEYS},
            "features": dataclasses.asdict(features),
            "net": dataclasses.asdict(model.net.cfg),
            "head": head_cfg, "class_names": list(CLASS_NAMES), "classes": _head_thresholds(head_cfg),
            "scene": {"dt": float(scene_dt), "history": features.history,
                      "plan_steps": features.plan_horizon + 1},
            "inputs": {k: {"dtype": "bool" if k.endswith("_mask") else "float32"} for k in NET_INPUTS},
            # the input variant: whether the network reads the planner's score of each plan
            "base_score": {"variant": features.base_score,
                           "features": list(BASE_FEATURES) if features.base_score == "rules" else [],
                           "source": "the caller's planner_labels, else Labeller(scene, plans).labels() with "
                                     "the planner config below (the shipped rules when null)",
                           "planner": _planner_config(dataset_manifest)},
            "report": _report_description(dataset_manifest),
            "outputs": list(NET_OUTPUTS), "parameters": count_parameters(model),
            "files": {f: sha256(tmp / f) for f in BUNDLE_FILES},
            "parity": report,
        }
        info["digest"] = info_digest(info)
        (tmp / MONITOR_JSON).write_text(json.dumps(info, indent=1, sort_keys=False))
        os.chmod(tmp, 0o755)
        check_export_target(out_dir, checkpoint)  # again: the folder may have changed during the export
        _replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _planner_config(dataset_manifest: str | Path | None) -> dict[str, Any] | None:
    """The rules and predictor the training data was labelled with (``planner`` of its
    manifest's config): what the monitor computes the planner's labels with when the caller
    passes none (null without a manifest or a recorded config)."""
    if not dataset_manifest:
        return None
    planner = (json.loads(Path(dataset_manifest).read_text()).get("config") or {}).get("planner") or {}
    if planner.get("rules") is None:
        return None
    return {"rules": planner["rules"], "predictor": planner.get("predictor")}


def _report_description(dataset_manifest: str | Path | None) -> dict[str, Any]:
    """What ``score`` takes as a report: its fields, which flag makes which fields mean something,
    and the report model of the training data (null when the export was given no manifest)."""
    model = None
    if dataset_manifest:
        recorded = ((json.loads(Path(dataset_manifest).read_text()).get("config") or {}).get("failure") or {})
        model = recorded.get("report", {"model": "exact"})  # recorded before reports were estimates
    return {"fields": list(REPORT_FEATURES), "groups": {k: list(v) for k, v in REPORT_GROUPS.items()},
            "full_report_without_flags": list(REPORT_FEATURES[:FAILURE_DIM]), "trained_on": model}


def _replace_dir(tmp: Path, out_dir: Path) -> None:
    """Rename the finished ``tmp`` onto ``out_dir`` (an older bundle there, checked by
    :func:`check_export_target`, is moved aside first)."""
    old = None
    if out_dir.exists():
        old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
        os.replace(out_dir, old)
    os.replace(tmp, out_dir)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ---- reading ----------------------------------------------------------------------------------
def read_bundle_info(bundle: str | Path, verify: bool = True) -> dict[str, Any]:
    """``monitor.json`` of a bundle, checked: format, keys and (``verify``) its own digest, a
    ``files`` map of exactly the bundle's files, and each file's hash."""
    bundle = Path(bundle)
    path = bundle / MONITOR_JSON
    if not path.is_file():
        raise BundleError(f"{bundle}: not a monitor bundle (no {MONITOR_JSON})")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise BundleError(f"{path}: not valid JSON ({e})") from e
    if info.get("format") != BUNDLE_FORMAT or info.get("format_version") != BUNDLE_VERSION:
        raise BundleError(f"{path}: format {info.get('format')!r} version {info.get('format_version')!r}, "
                          f"expected {BUNDLE_FORMAT!r} version {BUNDLE_VERSION}; export the checkpoint again "
                          "(python export.py ckpt_path=... out_dir=...)")
    missing = [k for k in ("hparams", "features", "scene", "files", "digest") if k not in info]
    if missing:
        raise BundleError(f"{path}: missing keys {missing}")
    if verify:
        if info_digest(info) != info["digest"]:
            raise BundleError(f"{path}: its content does not match its digest: it was edited after export "
                              "(a changed feature scale or time step changes what the inputs mean); export again")
        files = info["files"]
        if not isinstance(files, Mapping) or sorted(files) != sorted(BUNDLE_FILES):
            raise BundleError(f"{path}: 'files' must list exactly {list(BUNDLE_FILES)} with their SHA-256, got "
                              f"{sorted(files) if isinstance(files, Mapping) else files!r}")
        for name, digest in files.items():
            f = bundle / name
            if not f.is_file():
                raise BundleError(f"{bundle}: {name} is missing")
            if sha256(f) != digest:
                raise BundleError(f"{bundle}: {name} does not match {MONITOR_JSON} (SHA-256 differs): "
                                  "the weights were replaced or the file is corrupt; export the bundle again")
    return info


def bundle_model(bundle: Path, info: Mapping[str, Any]) -> tuple[InferenceNet, FeatureConfig, Any]:
    """The eager network of ``monitor.json`` with the weights of ``model.pt2``, and the program.
    Refuses a ``monitor.json`` whose network does not fit those weights."""
    model, features = build_inference_net(info["hparams"])
    if dataclasses.asdict(features) != dict(info["features"]):
        raise BundleError(f"{bundle / MONITOR_JSON}: 'features' disagrees with hparams.features")
    program = torch.export.load(bundle / PT2_FILE)
    state = {k: v for k, v in program.state_dict.items()}
    try:
        load_state(model, state, str(bundle / PT2_FILE))
    except ValueError as e:
        raise BundleError(f"{bundle}: {MONITOR_JSON} does not describe the weights of {PT2_FILE}: {e}") from e
    return model, features, program
