"""What the rest of SPARQ needs of a scene source (typing protocols, no base class to inherit).

A :class:`SceneSource` builds scenes from seeds (the synthetic generator: endless, every seed is a
new scene). A :class:`FiniteSceneSource` holds a fixed number of scenes (real logs): seed ``i``
is scene number ``i``, and scenes that share data (cut from one log) carry one split group, so a
dataset keeps them in one split.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol, runtime_checkable

import numpy as np

from sparq.scene.model import Scene


@runtime_checkable
class SceneSource(Protocol):
    """A source of scenes: ``scene(seed)`` is deterministic in the seed and the source's config."""

    def scene(self, seed: int) -> Scene:
        """The scene of ``seed``."""
        ...

    def scenes(self, seed: int) -> Iterator[Scene]:
        """A stream of scenes derived from ``seed``."""
        ...


@runtime_checkable
class FiniteSceneSource(SceneSource, Protocol):
    """A source of ``len(source)`` scenes, numbered ``0 .. len - 1``."""

    def __len__(self) -> int:
        ...

    def split_groups(self) -> np.ndarray:
        """``[len]`` group of every scene; scenes of one group go to the same split."""
        ...


@runtime_checkable
class Rollout(Protocol):
    """What the agents of one scene really did after t0 (``labels.futures: actual``, SPEC 7.2).

    ``scene`` is the source's scene of the seed (its own frame, as ``scene(seed)`` gives it);
    :meth:`drive` runs the world on with the ego at ``ego[j]`` (``[T, 7]``, the scene's frame) at
    step ``j`` and returns the states ``[A, T, 7]`` of the scene's agents (rows as
    ``scene.agents``) at steps ``1 .. T`` and their validity ``[A, T]`` (False past the end of a
    log; a synthetic world is valid throughout)."""

    scene: Scene

    def drive(self, ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ...


@runtime_checkable
class RolloutSource(Protocol):
    """A source that can say what its agents really did: ``rollout(seed, steps)``."""

    def rollout(self, seed: int, steps: int) -> Rollout:
        ...


__all__ = ["SceneSource", "FiniteSceneSource", "Rollout", "RolloutSource"]
