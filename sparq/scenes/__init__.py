"""Scene sources: procedural (``synthetic``), hand-built (``handmade``) and real logs.

Every source follows :class:`SceneSource` (real logs: :class:`FiniteSceneSource`).
"""

from sparq.scenes.source import FiniteSceneSource, SceneSource

__all__ = ["SceneSource", "FiniteSceneSource"]
