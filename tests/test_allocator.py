"""The allocator setting of the training commands."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_memory_is_kept_and_large_tensors_still_allocate() -> None:
    # In a process of its own: the setting is process-wide.
    code = (
        "import torch\n"
        "from fsfnet.allocator import keep_freed_memory\n"
        "assert keep_freed_memory()\n"
        "for _ in range(3):\n"
        "    x = torch.ones(10_000_000)\n"  # 40 MB, above glibc's mapping threshold
        "    assert float(x.sum()) == 1e7\n"
        "    del x\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
