"""Placeholder: training configuration lands with the training issue."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class TrainConfig:
    @classmethod
    def paper(cls) -> TrainConfig:
        return cls()

    @classmethod
    def tiny(cls) -> TrainConfig:
        return cls()
