"""Placeholder: the predictor lands with its issue."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class PredictorConfig:
    @classmethod
    def paper(cls) -> PredictorConfig:
        return cls()

    @classmethod
    def tiny(cls) -> PredictorConfig:
        return cls()
