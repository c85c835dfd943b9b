"""Coarse BEV-flow forecasting (placeholder until the Rust engine lands)."""

from __future__ import annotations

from fsfnet import _bevflow

FREE = _bevflow.FREE
