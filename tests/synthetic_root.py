"""A tiny ETH/UCY-format data root (small synthetic scenes) for end-to-end CLI tests."""

from __future__ import annotations

from pathlib import Path

import torch


def write_scene_file(path: Path, seed: int, people: int = 6, frames: int = 32) -> None:
    """People walking straight with a little noise; frame step 10 as in ETH/UCY."""
    g = torch.Generator().manual_seed(seed)
    lines = []
    for pid in range(people):
        start, vel = torch.rand(2, generator=g) * 8, torch.randn(2, generator=g) * 0.4
        for f in range(frames):
            x, y = (start + vel * f + 0.05 * torch.randn(2, generator=g)).tolist()
            lines.append((f * 10, pid + 1, f"{f * 10}\t{pid + 1}\t{x:.4f}\t{y:.4f}"))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(line for *_, line in sorted(lines)) + "\n")


def synthetic_root(root: Path, scenes: tuple[str, ...] = ("eth", "hotel")) -> Path:
    for i, scene in enumerate(scenes):
        for j, split in enumerate(("train", "val", "test")):
            write_scene_file(root / "eth_ucy" / scene / split / f"{scene}_{split}.txt", 10 * i + j)
    return root
