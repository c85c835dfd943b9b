"""Placeholder: the planning lands with its issue."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class PlanningConfig:
    @classmethod
    def paper(cls) -> PlanningConfig:
        return cls()

    @classmethod
    def tiny(cls) -> PlanningConfig:
        return cls()
