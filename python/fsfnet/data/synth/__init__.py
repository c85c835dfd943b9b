"""A synthetic driving world written in the Occ3D-nuScenes layout (``fsfnet synth``)."""

from __future__ import annotations

from fsfnet.data.synth.scene import SceneData, SynthConfig, make_scene
from fsfnet.data.synth.writer import generate

__all__ = ["SceneData", "SynthConfig", "generate", "make_scene"]
