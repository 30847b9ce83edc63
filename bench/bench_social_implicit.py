"""CPU seconds of Social-Implicit training epochs on a scene: the fast path, the fast path
with the noise stage run once per sample (``--paths`` "terms": the batched social terms
alone, as before the shared first stage), and the per-window reference, alternated so all
see the same machine load (issue 24 §5).

    python bench/bench_social_implicit.py --scene eth --rounds 2 [--epochs 1]
        [--paths reference,terms,fast]

Prints one line per epoch (path, round, train and validation CPU seconds from
``time.process_time``, one torch thread) and the medians; needs the real data
(``TRAJBENCH_DATA``)."""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import torch

from trajbench.train.config import paper_config
from trajbench.train.train import Trainer, load_data, training_settings

PATHS = ("reference", "terms", "fast")


def per_sample_noise_stage(cell):
    """``SocialCell.noisy`` as the plain forward of each sample (the path before it)."""

    def noisy(v, mask, eps, scale):
        k, b = eps.shape[:2]
        y = cell((v[None] + scale * eps[..., None, None]).flatten(0, 1), mask.repeat(k, 1))
        return y.view(k, b, *y.shape[1:])

    return noisy


def make_trainer(cfg, data, path: str) -> Trainer:
    trainer = Trainer(cfg, data, progress=False)
    trainer.model.fast_training = path != "reference"
    if path == "terms":
        for cell in trainer.model.implicit_cells:
            cell.noisy = per_sample_noise_stage(cell)
    return trainer


def epoch_cpu(trainer: Trainer, epoch: int) -> tuple[float, float]:
    c0 = time.process_time()
    trainer.train_epoch(epoch)
    c1 = time.process_time()
    trainer.validate(epoch)
    return c1 - c0, time.process_time() - c1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="eth")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=1, help="epochs per path and round")
    parser.add_argument(
        "--paths", default=",".join(PATHS), help="comma-separated: " + ", ".join(PATHS)
    )
    args = parser.parse_args()
    paths = args.paths.split(",")
    if unknown := set(paths) - set(PATHS):
        parser.error(f"unknown path(s) {sorted(unknown)}; expected some of {list(PATHS)}")
    with tempfile.TemporaryDirectory() as out, training_settings(1):
        cfg = paper_config("social_implicit", args.scene).with_overrides({"out_dir": out})
        data = load_data(cfg)
        trainers = {path: make_trainer(cfg, data, path) for path in paths}
        times: dict[str, list[float]] = {path: [] for path in paths}
        epoch = 0
        for r in range(args.rounds):
            for path in paths:  # alternate, so slow drifts in load hit every path
                for e in range(args.epochs):
                    train_s, val_s = epoch_cpu(trainers[path], epoch + e)
                    times[path].append(train_s + val_s)
                    print(
                        f"{path:9s} round {r} epoch {e}: train {train_s:.2f} val {val_s:.2f} CPU s",
                        flush=True,
                    )
            epoch += args.epochs
        medians = {path: statistics.median(t) for path, t in times.items()}
        first = medians[paths[0]]
        print(
            "median CPU s per epoch: "
            + ", ".join(f"{p} {m:.2f} ({first / m:.2f}x of {paths[0]})" for p, m in medians.items())
        )
        print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")


if __name__ == "__main__":
    main()
