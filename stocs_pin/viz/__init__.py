"""Visualisation of plans: meshcat scenes and offline HTML (:mod:`.scene`), matplotlib
plots (:mod:`.plots`, needs the ``plots`` extra)."""

from .scene import Scene, SceneStyle, scene_for_result

__all__ = ["Scene", "SceneStyle", "scene_for_result"]
