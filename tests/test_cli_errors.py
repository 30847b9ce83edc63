"""Issue 16 items 7-8: every sub-command refuses bad input in one line, never a traceback.

Each case runs the command in-process (an uncaught exception fails the test) and checks a
non-zero exit, exactly one line on stderr, the expected words, and no "Traceback".
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from trajbench.cli.cli import main
from trajbench.models.checkpoint import save_checkpoint
from trajbench.models.registry import create_model

SRC = Path(__file__).resolve().parents[1] / "src" / "trajbench" / "protocols"


def _scene_file(path: Path, offset: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [
        f"{10 * f}\t{a}\t{0.4 * f + a:.3f}\t{a + offset:.3f}" for f in range(25) for a in (1, 2, 3)
    ]
    path.write_text("\n".join(rows) + "\n")


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("cli")
    data = root / "data"
    for i, scene in enumerate(("eth", "hotel", "univ", "zara1", "zara2")):
        for split in ("train", "val", "test"):
            _scene_file(data / "eth_ucy" / scene / split / f"{scene}_{split}.txt", i)
    ck = root / "ck"
    torch.manual_seed(0)
    save_checkpoint(ck / "good", create_model("social_stgcnn").state_dict(), {})
    good = (ck / "good" / "weights.pt").read_bytes()
    (ck / "truncated.pt").write_bytes(good[: len(good) // 2])
    (ck / "random.pt").write_bytes(bytes(range(256)) * 16)
    # a text file: torch's weights-only unpickler fails inside with an IndexError
    (ck / "text.pt").write_text("root:x:0:0:root:/root:/bin/bash\n" * 4)
    torch.save(create_model("cvae_stgcnn.z20").state_dict(), ck / "other_model.pt")
    state = create_model("social_stgcnn").state_dict()
    name = next(iter(state))
    state[name] = torch.zeros(*(s + 1 for s in state[name].shape))
    torch.save(state, ck / "wrong_shape.pt")
    gates = root / "gates"
    gates.mkdir()
    (gates / "metric_gate.json").write_text(
        '{"tolerance": 0.002, "cases": [{"model": "constant_velocity", "weights": "none", '
        '"scene": "hotel", "expected": {"ade": "0.5", "fde": 1.0}}]}'
    )
    run = root / "run"
    (run / "last").mkdir(parents=True)
    (run / "last" / "state.pt").write_bytes(good[:100])
    return {"root": root, "data": data, "ck": ck, "gates": gates, "run": run}


EVAL = ["eval", "--model", "constant_velocity", "--no-progress", "--scenes", "hotel"]
CMP = ["compare", "constant_velocity", "constant_velocity_sampled", "--no-progress"]
LATENT = ["latent", "--model", "cvae_stgcnn.z20", "--weights", "x"]
STGCNN = ["eval", "--model", "social_stgcnn", "--no-progress", "--scenes", "hotel", "--weights"]

CASES = {
    # item 7: silently wrong command lines
    "duplicate scenes": (
        ["eval", "--model", "constant_velocity", "--scenes", "hotel,hotel,eth"],
        "'hotel' twice",
    ),
    "unknown metric option": (
        [*EVAL, "--metric-option", "kde_sample=5"],
        "did you mean 'kde_samples'",
    ),
    "compare level 0": ([*CMP, "--level", "0"], "strictly between 0 and 1"),
    "compare level 1": ([*CMP, "--level", "1"], "strictly between 0 and 1"),
    # item 8: values
    "k 0": ([*EVAL, "--k", "0"], "--k: 0 is not allowed"),
    "k -1": ([*EVAL, "--k", "-1"], "--k: -1 is not allowed"),
    "k huge": ([*EVAL, "--k", "100000000"], "GiB for the samples of one batch"),
    "seeds 0": ([*EVAL, "--seeds", "0"], "--seeds: 0 is not allowed"),
    "scenes comma": (["eval", "--model", "constant_velocity", "--scenes", ","], "names no scene"),
    "batch size 0": ([*EVAL, "--batch-size", "0"], "--batch-size: 0"),
    "compare bootstrap 0": ([*CMP, "--bootstrap", "0"], "--bootstrap: 0"),
    "compare k 0": ([*CMP, "--k", "0"], "--k: 0"),
    "latent samples 0": ([*LATENT, "--samples", "0"], "--samples: 0"),
    "latent threads 0": ([*LATENT, "--threads", "0"], "--threads: 0"),
    "train threads 0": (["train", "--threads", "0", "--out", "{root}/t0"], "--threads: 0"),
    "train epochs 0": (["train", "--epochs", "0", "--out", "{root}/t1"], "--epochs: 0"),
    # (--reports and --out in the test's folder: on code without the check, the command runs)
    "paper threads 0": (
        ["paper", "--threads", "0", "--reports", "{root}/rep", "--out", "{root}/rep"],
        "--threads: 0",
    ),
    "campaign seeds 0": (["campaign", "status", "--seeds", "0", "--reports", "{root}"], "--seeds"),
    "campaign jobs 0": (["campaign", "status", "--jobs", "0", "--reports", "{root}"], "--jobs: 0"),
    "model option": ([*EVAL, "--model-option", "foo=1"], "foo"),
    # item 8: bad checkpoints name the file and what was expected
    "truncated checkpoint": ([*STGCNN, "{ck}/truncated.pt"], "truncated.pt: cannot load it"),
    "random checkpoint": ([*STGCNN, "{ck}/random.pt"], "random.pt: cannot load it"),
    "text file as checkpoint": ([*STGCNN, "{ck}/text.pt"], "text.pt: cannot load it"),
    "other model's checkpoint": ([*STGCNN, "{ck}/other_model.pt"], "another model's"),
    "wrong shape checkpoint": ([*STGCNN, "{ck}/wrong_shape.pt"], "tensor shapes differ"),
    # item 8: other files
    "gate expected is a string": (
        ["check", "--gates", "{gates}", "--skip-timing"],
        "expected ade is '0.5'; expected a finite number",
    ),
    "truncated state.pt on resume": (
        [
            "train",
            "--model",
            "social_stgcnn",
            "--scene",
            "eth",
            "--out",
            "{run}",
            "--resume",
            "--epochs",
            "1",
            "--no-progress",
        ],  # fmt: skip
        "cannot resume from it",
    ),
    "bad model_kwargs": (
        [
            "train",
            "--model",
            "social_stgcnn",
            "--scene",
            "eth",
            "--out",
            "{root}/r2",
            "--set",
            "model_kwargs={{foo=1}}",
        ],  # fmt: skip
        "foo",
    ),
    # issue 27: arguments checked before any work
    "campaign epochs 0": (
        ["campaign", "run", "--epochs", "0", "--reports", "{root}/c0"],
        "--epochs: 0 is not allowed",
    ),
    "campaign retries -1": (
        ["campaign", "run", "--retries", "-1", "--reports", "{root}/c1"],
        "--retries: -1",
    ),
    "campaign seed -1": (
        ["campaign", "status", "--seed", "-1", "--reports", "{root}"],
        "--seed: -1 is not allowed",
    ),
    "unknown model before the data": (
        ["eval", "--model", "socal_stgcnn", "--data-root", "{root}/nowhere", "--no-progress"],
        "unknown model 'socal_stgcnn'. Did you mean 'social_stgcnn'",
    ),
    "unknown robot model before the data": (
        ["eval", "--model", "socal_stgcnn", "--protocol", "robot", "--data-root", "{root}/no"],
        "unknown model 'socal_stgcnn'",
    ),
    # item 9: --output checked first
    "output is a directory": ([*EVAL, "--output", "{root}"], "is a directory"),
    "compare output is a directory": ([*CMP, "--output", "{root}"], "is a directory"),
}


def _run(argv: list[str], capsys) -> tuple[int, str]:
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse, and commands that exit with a message
        rc = e.code if isinstance(e.code, int) else 1
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_and_non_zero(case: str, env, capsys, monkeypatch) -> None:
    monkeypatch.setenv("TRAJBENCH_DATA", str(env["data"]))
    monkeypatch.setenv("TRAJBENCH_CACHE", str(env["root"] / "cache"))
    argv, words = CASES[case]
    argv = [a.format(**env) for a in argv]
    rc, err = _run(argv, capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc not in (0, None), (case, err)
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    assert words in lines[0], lines[0]


@pytest.mark.parametrize("kind", ["directory", "fifo", "loop", "permission"])
def test_a_bad_entry_in_a_split_folder_is_an_error(kind, env, capsys, monkeypatch, tmp_path):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(env["data"] / "eth_ucy" / "hotel", data / "eth_ucy" / "hotel")
    folder = data / "eth_ucy" / "hotel" / "test"
    bad = folder / "zz.txt"
    if kind == "directory":
        bad.mkdir()
    elif kind == "fifo":
        import os

        os.mkfifo(bad)
    elif kind == "loop":
        bad.symlink_to(bad)
    else:
        bad = folder / "hotel_test.txt"
        real = Path.read_bytes

        def refuse(self):
            if self == bad:
                raise PermissionError(13, "Permission denied", str(self))
            return real(self)

        monkeypatch.setattr(Path, "read_bytes", refuse)
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    rc, err = _run([*EVAL, "--data-root", str(data)], capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc != 0 and "Traceback" not in err and len(lines) == 1, err
    assert str(bad) in lines[0] or bad.name in lines[0]


def test_metric_options_list_matches_the_protocols() -> None:
    """The known options are exactly those the metrics read (``option(ctx, "name", ...)``)."""
    from trajbench.cli.args import METRIC_OPTIONS

    used = set()
    for path in SRC.glob("*.py"):
        used |= set(re.findall(r"option\(\s*ctx,\s*\"(\w+)\"", path.read_text("utf-8")))
    assert used == set(METRIC_OPTIONS)


def test_a_closed_pipe_is_not_a_traceback() -> None:
    """`trajbench list | head -1`: the reader goes away; no BrokenPipeError traceback."""
    child = (
        "import sys; from trajbench.cli import cli, list_cmd\n"
        "list_cmd.list_models = lambda: ['constant_velocity'] * 2000\n"
        "sys.exit(cli.main(['list']))\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", child], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read().decode()
    proc.wait(timeout=120)
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
