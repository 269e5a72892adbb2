"""The deployed network: SparqNet + its head as one module with plain tensor inputs.

:class:`InferenceNet` takes the eight input tensors of :func:`sparq.models.features.collate`
(everything but ``plans_mask``, which the network does not read) as positional arguments and
returns ``(probs [B, N, 3], out [B, N, out_dim])``: the class probabilities of the head and its
output (logits, the normalised reward of the regression head, the composed outputs of the
effect and collision heads: ``sparq.models.heads``). Positional tensors are
what ``torch.export`` and ONNX want; the eager backend runs the very same module, so all three
backends compute one graph.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from sparq.models.features import FeatureConfig
from sparq.models.heads import build_head, check_head_inputs
from sparq.models.network import NetConfig, SparqNet

# The network's inputs, in the order of InferenceNet.forward (and of the exported programs).
NET_INPUTS = ("ego", "ego_mask", "agents", "agents_mask", "road", "road_mask", "monitor", "plans")
NET_OUTPUTS = ("probs", "out")


class InferenceNet(nn.Module):
    """``SparqNet`` and its head, inputs as positional tensors (see the module docstring)."""

    def __init__(self, net: SparqNet, head: nn.Module):
        super().__init__()
        self.net, self.head = net, head

    def forward(self, ego: Tensor, ego_mask: Tensor, agents: Tensor, agents_mask: Tensor, road: Tensor,
                road_mask: Tensor, monitor: Tensor, plans: Tensor) -> tuple[Tensor, Tensor]:
        batch = {"ego": ego, "ego_mask": ego_mask, "agents": agents, "agents_mask": agents_mask,
                 "road": road, "road_mask": road_mask, "monitor": monitor, "plans": plans}
        out = self.head.compose(self.net(batch), self.net.base_score(plans))
        return self.head.probs(out), out


def build_inference_net(hparams: Mapping[str, Any]) -> tuple[InferenceNet, FeatureConfig]:
    """The network described by a checkpoint's hyper-parameters (``net``, ``backbone``, ``head``,
    ``features``: what ``SparqModule`` saves), in eval mode, with random weights."""
    missing = [k for k in ("net", "backbone", "head", "features") if k not in hparams]
    if missing:
        raise ValueError(f"hyper-parameters: missing keys {missing} (not a SPARQ checkpoint?)")
    features = FeatureConfig.from_conf(hparams["features"])
    head = build_head(hparams["head"])
    check_head_inputs(head, features.base_score)
    net = SparqNet(NetConfig.from_conf(hparams["net"], hparams["backbone"], features), head.raw_dim)
    model = InferenceNet(net, head)
    model.eval()
    return model, features


def load_state(model: InferenceNet, state: Mapping[str, Tensor], where: str) -> None:
    """Load a ``SparqModule`` state dict (keys ``net.*``, ``head.*``; metric states ignored),
    refusing missing, unexpected or mis-shaped weights with a message naming them."""
    keep = {k: v for k, v in state.items() if k.startswith(("net.", "head."))}
    own = model.state_dict()
    missing = sorted(set(own) - set(keep))
    unexpected = sorted(set(keep) - set(own))
    shapes = [f"{k}: {tuple(keep[k].shape)} vs {tuple(own[k].shape)}" for k in own
              if k in keep and tuple(keep[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        hint = ""
        w = "net.monitor_mlp.0.weight"
        if w in keep and w in own and keep[w].shape[-1] != own[w].shape[-1]:
            hint = (f"; its monitor input has {keep[w].shape[-1]} features, this code's {own[w].shape[-1]} "
                    f"(sparq.models.features.MONITOR_FEATURES: reports now carry velocity_valid and size_valid): "
                    f"retrain on a dataset of this code")
        raise ValueError(f"{where}: the weights do not match the network of its config: missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]}, shape mismatches {shapes[:5]}{hint}")
    model.load_state_dict(keep, strict=True)


def count_parameters(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def example_inputs(features: FeatureConfig, batch: int = 2, agents: int = 3, polylines: int = 5,
                   plans: int = 4, seed: int = 0) -> tuple[Tensor, ...]:
    """Random inputs of the given sizes, in :data:`NET_INPUTS` order (for tracing and export:
    every dynamic size must be >= 2 there, see ``export``)."""
    g = torch.Generator().manual_seed(seed)
    d = features.dims
    H, P, T = features.history, features.points_per_polyline, features.plan_steps

    def f(*shape: int) -> Tensor:
        return torch.randn(*shape, generator=g) * 0.5

    def m(*shape: int) -> Tensor:
        x = torch.rand(*shape, generator=g) < 0.8
        x[..., 0] = True  # every element has at least one valid entry
        return x

    return (f(batch, H, d["ego"]), m(batch, H), f(batch, agents, H, d["agents"]), m(batch, agents, H),
            f(batch, polylines, P, d["road"]), m(batch, polylines, P), f(batch, d["monitor"]),
            f(batch, plans, T, d["plans"]))
