"""Low-trust windows of the fusion stage (``train.low_trust_share``): a training window whose
world is disguised, classes relabelled and the voxels moved up or down, the same every time
for the window. VQ-Mamba, which never saw such a world, forecasts it wrongly and its tokenizer
codes it badly, while BEV flow, which reads the heights (and, per object, which classes may
move), forecasts it as it forecasts any world: the fusion learns to fall back to BEV flow
where its trust maps say VQ-Mamba fails.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
import torch

from fsfnet.labels import FREE, NUM_LABELS, NUM_SEMANTIC

WindowKey = tuple[str, int]  # (scene, start): a training window


@dataclass(frozen=True)
class LowTrustWorld:
    """How a low-trust window disguises its world: classes relabelled and the whole world
    moved up or down (another sensor height, another ground level)."""

    relabel: torch.Tensor  # int64 (18,): label -> label, free kept
    shift: int  # voxel levels the world moves up (> 0: the bottom level repeats) or down

    def apply(self, labels: torch.Tensor) -> torch.Tensor:
        """``labels (..., Z)`` of this world."""
        out = self.relabel.to(labels.device)[labels]
        k = abs(self.shift)
        if self.shift > 0:
            bottom = out[..., :1].expand(*out.shape[:-1], k)
            return torch.cat([bottom, out[..., :-k]], dim=-1)
        if self.shift < 0:
            return torch.cat([out[..., k:], torch.full_like(out[..., :k], FREE)], dim=-1)
        return out


def low_trust_world(key: WindowKey) -> LowTrustWorld:
    """The disguise of window ``key``, the same every time: 0-3 pairs of semantic classes
    swapped and a shift of -2..2 levels, not both none."""
    rng = np.random.default_rng(zlib.crc32(f"{key[0]}/{key[1]}".encode()))
    pairs, shift = int(rng.integers(0, 4)), int(rng.integers(-2, 3))
    pairs = max(pairs, int(shift == 0))
    chosen = rng.choice(NUM_SEMANTIC, size=2 * pairs, replace=False)
    relabel = np.arange(NUM_LABELS)
    relabel[chosen[0::2]], relabel[chosen[1::2]] = chosen[1::2], chosen[0::2]
    return LowTrustWorld(torch.from_numpy(relabel), shift)
