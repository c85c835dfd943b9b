"""``torchrun --nproc_per_node 2`` on the CPU (gloo): the replicas stay in step."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import torch

from fsfnet.data.synth import generate
from fsfnet.train.checkpoint import load_checkpoint

GRID = (32, 32, 16)

# Each rank trains through the real runner, then saves what it holds in memory.
WORKER = textwrap.dedent(
    """
    import os, sys
    from pathlib import Path
    import torch
    from fsfnet.config import FSFNetConfig
    from fsfnet.models.fsfnet import FSFNet
    from fsfnet.train.distributed import init_distributed
    from fsfnet.train.runner import StageRun, run_stages

    data, out = Path(sys.argv[1]), Path(sys.argv[2])
    cfg = FSFNetConfig.preset("tiny").override(
        ["data.grid=[32,32,16]", "train.tokenizer.steps=2", "train.val_batches=1",
         "train.warmup_steps=0", "train.log_every=1"]
    )
    torch.manual_seed(cfg.train.seed)  # the same initialisation run_stages starts from
    initial = FSFNet(cfg).state_dict()
    ctx = init_distributed("cpu")
    result = run_stages(cfg, StageRun(data, out, stages=("tokenizer",)), ctx)["tokenizer"]
    rank = int(os.environ["RANK"])
    torch.save(
        {"world": ctx.world_size, "step": result.step, "initial": initial,
         "trained": result.model.state_dict()},
        out / f"rank{rank}.pt",
    )
    ctx.close()
    """
)


def test_two_cpu_processes_train_identical_replicas(tmp_path: Path) -> None:
    # 2 training scenes of 9 frames = 4 windows: each rank gets 2, one step per epoch
    data = generate(
        tmp_path / "data", scenes=3, frames=9, seed=5, grid=GRID, split_val=1, progress=False
    )
    out = tmp_path / "run"
    worker = tmp_path / "worker.py"
    worker.write_text(WORKER)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "error"}
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",  # a free port on this host
        "--nproc_per_node",
        "2",
        str(worker),
        str(data),
        str(out),
    ]
    # a session of its own, so that a hung run is killed with every worker it started
    process = subprocess.Popen(
        command,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _, stderr = process.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.communicate()
        raise
    assert process.returncode == 0, stderr[-4000:]

    ranks = [torch.load(out / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    assert [r["world"] for r in ranks] == [2, 2] and [r["step"] for r in ranks] == [2, 2]
    names = [name for name, _ in _parameters(ranks[0]["trained"])]
    assert any("tokenizer" in n for n in names)
    for name in names:  # every parameter, trained or not, is the same on both replicas
        assert torch.equal(ranks[0]["trained"][name], ranks[1]["trained"][name]), name
    moved = [n for n in names if not torch.equal(ranks[0]["trained"][n], ranks[0]["initial"][n])]
    assert moved and all("tokenizer" in n for n in moved)  # only the trained stage moved
    # rank 0 alone wrote the checkpoint, and it holds the replicas' weights
    saved = load_checkpoint(out / "tokenizer" / "last.pt")["model"]
    assert all(torch.equal(saved[n], ranks[1]["trained"][n]) for n in names)
    assert sorted(p.name for p in out.iterdir()) == [
        "config.json",
        "metrics.jsonl",
        "rank0.pt",
        "rank1.pt",
        "tokenizer",
    ]
    # the log counts the samples of both processes
    assert (
        sum(1 for line in (out / "metrics.jsonl").read_text().splitlines() if '"train"' in line)
        == 2
    )


def _parameters(state: dict[str, torch.Tensor]) -> list[tuple[str, torch.Tensor]]:
    """Floating-point entries that are parameters (buffers such as EMA counts excluded)."""
    from fsfnet.config import FSFNetConfig
    from fsfnet.models.fsfnet import FSFNet

    model = FSFNet(FSFNetConfig.preset("tiny").override([f"data.grid={list(GRID)}"]))
    keys = {name for name, _ in model.named_parameters()}
    return [(k, v) for k, v in state.items() if k in keys]
