"""Placeholder: the fusion lands with its issue."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class FusionConfig:
    @classmethod
    def paper(cls) -> FusionConfig:
        return cls()

    @classmethod
    def tiny(cls) -> FusionConfig:
        return cls()
