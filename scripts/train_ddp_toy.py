"""A toy model trained on :class:`torchmocap.dataset.CaptureFrames` with DistributedDataParallel.

The learning-pipeline example of docs/many_captures.md: each rank reads its share of the frames
through ``torch.utils.data.DistributedSampler``, and DDP averages the gradients over the ranks (gloo,
CPU processes). The model is deliberately small: a linear map from a frame's hull (the mean of its
surface points and its volume) to the translation of the pelvis segment's pose (a synthetic
capture's ``truth/segment_poses.npz``, or a run folder's ``segment_poses.npz`` with ``--runs``)::

    torchrun --standalone --nproc_per_node=2 scripts/train_ddp_toy.py --capture CAP1 --capture CAP2 --out toy.json

Without torchrun it trains in one process. With the same permutation (``--seed``) and a per-rank
batch of B on N ranks, each step sees the same frames as one process with a batch of N·B, so the
trained weights agree (tests/test_batch.py checks this).

Writes ``--out`` (rank 0): the loss per epoch, the frames each rank saw per epoch and the final
weights of every rank.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler

from torchmocap import names
from torchmocap.config import load_config
from torchmocap.dataset import CaptureFrames, collate_frames

PELVIS = names.SEGMENTS.index("pelvis")


def features(batch: dict) -> torch.Tensor:
    """(B, 4): the mean of each frame's hull surface points (metres) and its volume (m^3)."""
    pts, n = batch["points"], batch["lengths"]
    mask = (torch.arange(pts.shape[1])[None, :] < n[:, None]).to(pts.dtype)
    centroid = (pts * mask[..., None]).sum(1) / n[:, None].to(pts.dtype)
    return torch.cat([centroid, batch["volume"][:, None]], dim=1)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--capture", action="append", required=True, help="capture folder (repeat)")
    p.add_argument("--runs", action="append", default=None, help="run folders giving the poses, one per capture")
    p.add_argument("--out", required=True, help="JSON written by rank 0")
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=4, help="frames per rank and step")
    p.add_argument("--lr", type=float, default=0.5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--voxel-size", type=float, default=0.03)
    a = p.parse_args(argv)

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        import datetime

        # a collective that waits longer than this raises (and torchrun stops both ranks) instead of
        # hanging: the toy's steps take well under a second
        dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=120))
    rank = dist.get_rank() if world > 1 else 0
    torch.manual_seed(a.seed)

    cfg = load_config(None, [f"hull.voxel_size={a.voxel_size}"])
    data = CaptureFrames(a.capture, cfg, runs=a.runs)
    sampler = DistributedSampler(data, num_replicas=world, rank=rank, shuffle=True, seed=a.seed, drop_last=True)
    loader = DataLoader(data, batch_size=a.batch_size, sampler=sampler, collate_fn=collate_frames)

    model = torch.nn.Linear(4, 3).double()
    torch.nn.init.zeros_(model.weight)
    torch.nn.init.zeros_(model.bias)
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    opt = torch.optim.SGD(net.parameters(), lr=a.lr)

    losses, seen = [], []
    for epoch in range(a.epochs):
        sampler.set_epoch(epoch)
        total, frames = torch.zeros(2, dtype=torch.float64), []
        for batch in loader:
            if "poses" not in batch:
                raise SystemExit("the captures have no poses: give synthetic captures or --runs")
            x = features(batch).double()
            y = batch["poses"][:, PELVIS, :3, 3].double()
            loss = torch.nn.functional.mse_loss(net(x), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += torch.tensor([loss.item() * len(x), len(x)], dtype=torch.float64)
            frames += [[int(c), int(f)] for c, f in zip(batch["capture"], batch["frame"])]
        if world > 1:
            dist.all_reduce(total)
        losses.append(float(total[0] / total[1]))
        seen.append(frames)

    weights = torch.cat([model.weight.detach().flatten(), model.bias.detach()]).tolist()
    if world > 1:
        everyone: list = [None] * world
        dist.all_gather_object(everyone, {"rank": rank, "seen": seen, "weights": weights})
        dist.destroy_process_group()
    else:
        everyone = [{"rank": 0, "seen": seen, "weights": weights}]
    if rank == 0:
        Path(a.out).write_text(json.dumps({"world_size": world, "frames": len(data), "loss": losses,
                                           "ranks": everyone}, indent=1))
        print(f"trained on {len(data)} frames with {world} process(es): loss {losses[0]:.5f} -> {losses[-1]:.5f} m^2")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
