"""Small synthetic scenes for tests that must run without the real data."""

from __future__ import annotations

import torch

from trajbench.datasets.window import Window


def random_window(num_agents: int, seed: int = 0, scored_last: bool = True) -> Window:
    g = torch.Generator().manual_seed(seed)
    start = torch.rand(1, num_agents, 2, generator=g) * 10
    steps = 0.4 * torch.randn(20, num_agents, 2, generator=g).cumsum(0) * 0.3
    vel = torch.randn(1, num_agents, 2, generator=g) * 0.5
    t = torch.arange(20.0)[:, None, None]
    pos = (start + vel * t + steps).to(torch.float32)
    scored = torch.ones(num_agents, dtype=torch.bool)
    if not scored_last and num_agents > 1:
        scored[-1] = False
    return Window(pos, tuple(range(num_agents)), source=f"synthetic{seed}", scored=scored)


def random_windows(counts: list[int], seed: int = 0) -> list[Window]:
    return [random_window(n, seed + i) for i, n in enumerate(counts)]


def paper_spec(*folders) -> None:
    """Give each reports folder the paper's own spec (reports/paper.toml), which `trajbench
    paper` plans and renders from when no --spec is given."""
    import shutil
    from pathlib import Path

    spec = Path(__file__).resolve().parents[1] / "reports" / "paper.toml"
    for folder in map(Path, folders):
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(spec, folder / "paper.toml")
