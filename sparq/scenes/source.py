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


__all__ = ["SceneSource", "FiniteSceneSource"]
