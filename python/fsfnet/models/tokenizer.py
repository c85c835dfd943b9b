"""Placeholder: the tokenizer lands with its issue."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class TokenizerConfig:
    @classmethod
    def paper(cls) -> TokenizerConfig:
        return cls()

    @classmethod
    def tiny(cls) -> TokenizerConfig:
        return cls()
