"""Data: the Occ3D-nuScenes reader (``occ3d``), the torch loader (``loader``) and the
synthetic driving world (``synth``, the ``fsfnet synth`` command)."""

from __future__ import annotations

from fsfnet.data.occ3d import PROTOCOLS, OccWindows, load_labels

__all__ = ["PROTOCOLS", "OccWindows", "load_labels"]
