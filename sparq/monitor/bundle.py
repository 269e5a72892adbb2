"""Monitor bundles: a checkpoint exported to a self-describing directory, and reading it back.

A bundle directory holds

- ``model.pt2``: the network and its head as a ``torch.export`` program, dynamic in the number of
  scenes, plans, agents and road polylines (exported with a batch of 2, see SPEC 10);
- ``model.onnx``: the same graph from the dynamo ONNX exporter, for onnxruntime;
- ``monitor.json``: what the inputs mean and how they were made (feature config, network and head
  config, class thresholds, scene time step and history), the code version, the SHA-256 of the
  checkpoint, of the dataset manifest and of both model files, the parameter count and the
  parity of pt2 and ONNX against eager PyTorch measured at export.

The eager backend of a bundle rebuilds the network from ``monitor.json`` and loads the weights of
``model.pt2``, so a ``monitor.json`` that does not describe its weights is refused at load.
A bundle is written under a temporary name and renamed into place when complete.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sparq.config import code_version
from sparq.models.features import FeatureConfig
from sparq.planning.reward import CLASS_NAMES
from sparq.monitor.backends import OnnxBackend, TorchBackend
from sparq.monitor.net import (
    NET_INPUTS, NET_OUTPUTS, InferenceNet, build_inference_net, count_parameters, example_inputs, load_state,
)

BUNDLE_FORMAT = "sparq-monitor-bundle"
BUNDLE_VERSION = 1
MONITOR_JSON, PT2_FILE, ONNX_FILE = "monitor.json", "model.pt2", "model.onnx"
HPARAM_KEYS = ("net", "backbone", "head", "features")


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
    if head_cfg.get("name") == "regression":
        return {"rule": "reward thresholds", "safe_above": float(head_cfg["safe_above"]),
                "critical_below": float(head_cfg["critical_below"])}
    return {"rule": "argmax of the class probabilities"}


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
            "outputs": list(NET_OUTPUTS), "parameters": count_parameters(model),
            "files": {f: sha256(tmp / f) for f in (PT2_FILE, ONNX_FILE)},
            "parity": report,
        }
        (tmp / MONITOR_JSON).write_text(json.dumps(info, indent=1, sort_keys=False))
        os.chmod(tmp, 0o755)
        _replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _replace_dir(tmp: Path, out_dir: Path) -> None:
    """Rename the finished ``tmp`` onto ``out_dir`` (an older bundle there is moved aside first)."""
    old = None
    if out_dir.exists():
        old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
        os.replace(out_dir, old)
    os.replace(tmp, out_dir)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ---- reading ----------------------------------------------------------------------------------
def read_bundle_info(bundle: str | Path, verify: bool = True) -> dict[str, Any]:
    """``monitor.json`` of a bundle, checked: format, keys and (``verify``) the model files' hashes."""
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
                          f"expected {BUNDLE_FORMAT!r} version {BUNDLE_VERSION}")
    missing = [k for k in ("hparams", "features", "scene", "files") if k not in info]
    if missing:
        raise BundleError(f"{path}: missing keys {missing}")
    if verify:
        for name, digest in info["files"].items():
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
