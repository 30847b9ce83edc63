"""CPU seconds of Social-Implicit training epochs on a scene, the fast path against the
per-window reference, alternated so both see the same machine load (issue 24 §5).

    python bench/bench_social_implicit.py --scene eth --rounds 2 [--epochs 1]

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
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as out, training_settings(1):
        cfg = paper_config("social_implicit", args.scene).with_overrides({"out_dir": out})
        data = load_data(cfg)
        trainers = {}
        for fast in (True, False):
            trainers[fast] = Trainer(cfg, data, progress=False)
            trainers[fast].model.fast_training = fast
        times: dict[bool, list[float]] = {True: [], False: []}
        epoch = 0
        for r in range(args.rounds):
            for fast in (False, True):  # alternate, so slow drifts in load hit both
                for e in range(args.epochs):
                    train_s, val_s = epoch_cpu(trainers[fast], epoch + e)
                    times[fast].append(train_s + val_s)
                    name = "fast" if fast else "reference"
                    print(
                        f"{name:9s} round {r} epoch {e}: train {train_s:.2f} val {val_s:.2f} CPU s"
                    )
            epoch += args.epochs
        ref, fast = statistics.median(times[False]), statistics.median(times[True])
        print(f"median CPU s per epoch: reference {ref:.2f}, fast {fast:.2f} ({ref / fast:.1f}x)")
        print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")


if __name__ == "__main__":
    main()
