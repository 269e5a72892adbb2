"""Backends that run the deployed network: eager PyTorch, a ``torch.export`` program, onnxruntime.

Each takes the inputs of :data:`sparq.monitor.net.NET_INPUTS` as numpy arrays (float32 features,
bool masks; batch first) and returns ``(probs [B, N, 3], out [B, N, out_dim])`` as numpy arrays.
Thread counts: PyTorch's intra-op pool is per process (``torch.set_num_threads``), onnxruntime's
per session.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from sparq.monitor.net import NET_INPUTS, InferenceNet

BACKENDS = ("eager", "compile", "pt2", "onnx")
ONNX_OPTIMIZATION = ("disabled", "basic", "extended", "all")


def set_torch_threads(threads: int) -> None:
    """PyTorch's intra-op threads (process-wide); inter-op threads to 1 when still possible."""
    if int(threads) < 1:
        raise ValueError(f"monitor.threads: must be >= 1, got {threads}")
    torch.set_num_threads(int(threads))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # only settable before the first parallel work of the process
        pass


class TorchBackend:
    """Eager PyTorch (``compile=True``: the same module through ``torch.compile``)."""

    def __init__(self, model: torch.nn.Module, threads: int, name: str = "eager"):
        self.model, self.name = model, name
        set_torch_threads(threads)

    @classmethod
    def compiled(cls, model: InferenceNet, threads: int) -> TorchBackend:
        return cls(torch.compile(model, dynamic=True), threads, name="compile")

    def __call__(self, inputs: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        with torch.inference_mode():
            probs, out = self.model(*(torch.from_numpy(a) for a in inputs))
        return probs.numpy(), out.numpy()


class Pt2Backend(TorchBackend):
    """A ``torch.export`` program (``model.pt2``), run as a module."""

    def __init__(self, program: torch.export.ExportedProgram, threads: int):
        super().__init__(program.module(), threads, name="pt2")


class OnnxBackend:
    """``model.onnx`` in an onnxruntime CPU session."""

    name = "onnx"

    def __init__(self, path: Path, threads: int, optimization: str = "all"):
        import onnxruntime as ort

        if optimization not in ONNX_OPTIMIZATION:
            raise ValueError(f"monitor.onnx_graph_optimization: must be one of {ONNX_OPTIMIZATION}, got {optimization!r}")
        level = {"disabled": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
                 "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
                 "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
                 "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}[optimization]
        if int(threads) < 1:
            raise ValueError(f"monitor.threads: must be >= 1, got {threads}")
        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = int(threads), 1
        so.graph_optimization_level = level
        so.log_severity_level = 3
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        names = [i.name for i in self.session.get_inputs()]
        if names != list(NET_INPUTS):
            raise ValueError(f"{path}: inputs {names}, expected {list(NET_INPUTS)}")

    def __call__(self, inputs: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        probs, out = self.session.run(None, dict(zip(NET_INPUTS, inputs)))
        return probs, out
