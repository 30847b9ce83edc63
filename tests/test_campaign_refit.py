"""The campaign's prior refits: their states, what ``campaign run`` refits and replaces,
``--models`` selection and the ``[row.refit]`` spec key, on fake and tiny run folders."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import pytest

from trajbench.cli.cli import main
from trajbench.datasets import PIPELINE_VERSION
from trajbench.paper.spec import SpecError, load_spec, parse_spec
from trajbench.paper.spec_jobs import campaign_refits, campaign_runs
from trajbench.train import campaign, campaign_refit
from trajbench.train.campaign import Run, paper_grid
from trajbench.train.campaign_refit import Refit, paper_refits, refit_status
from trajbench.train.runlock import run_lock

ROOT = Path(__file__).resolve().parents[1]
MODEL = "cvae_stgcnn.z20"


def _trained(reports: Path, run: Run, done: int = 250, weights: bytes = b"w1",
             pipeline: int = PIPELINE_VERSION) -> None:  # fmt: skip
    """A run folder as the trainer leaves it: last/meta.json and best/weights.pt."""
    d = run.dir(reports)
    (d / "last").mkdir(parents=True, exist_ok=True)
    meta = {"epochs_done": done, "config": {"epochs": 250, "packing": "packed"},
            "provenance": {"data_pipeline": pipeline}}  # fmt: skip
    (d / "last" / "meta.json").write_text(json.dumps(meta))
    (d / "best").mkdir(exist_ok=True)
    (d / "best" / "weights.pt").write_bytes(weights)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _refitted(reports: Path, fit: Refit, sha: str, pipeline: int = PIPELINE_VERSION) -> Path:
    """A complete refit folder recording ``sha`` as its source checkpoint."""
    d = fit.dir(reports)
    (d / "best").mkdir(parents=True)
    (d / "best" / "weights.pt").write_bytes(b"refit")
    doc = {"source_sha256": sha, "provenance": {"data_pipeline": pipeline}}
    (d / "refit.json").write_text(json.dumps(doc))
    (d / "history.jsonl").write_text("\n".join(json.dumps({"time_s": 3.0}) for _ in range(20)))
    return d


def _fit(run: Run) -> Refit:
    return Refit(run, f"{run.model}.refit_prior", f"{run.model}.refit_prior")


# the stand-in for `trajbench refit-prior SRC --out WORK`: what it writes when it succeeds
FAKE_REFIT = (
    "import hashlib, json, pathlib, sys; src, out = map(pathlib.Path, sys.argv[1:3]); "
    "sha = hashlib.sha256((src / 'best' / 'weights.pt').read_bytes()).hexdigest(); "
    "(out / 'best').mkdir(parents=True); (out / 'best' / 'weights.pt').write_bytes(b'new'); "
    "(out / 'refit.json').write_text(json.dumps({'source_sha256': sha, "
    f"'provenance': {{'data_pipeline': {PIPELINE_VERSION}}}}}))"
)


@pytest.fixture()
def fake_refits(monkeypatch) -> list[Refit]:
    started: list[Refit] = []

    def fake(fit, reports, data_root):
        started.append(fit)
        return [sys.executable, "-c", FAKE_REFIT, str(fit.source.dir(reports)),
                str(fit.work_dir(reports))]  # fmt: skip

    monkeypatch.setattr(campaign_refit, "refit_command", fake)
    pause = campaign.time.sleep
    monkeypatch.setattr(campaign.time, "sleep", lambda s: pause(min(s, 0.05)))
    return started


def test_refit_states_follow_the_source_and_its_checkpoint(tmp_path: Path, capsys) -> None:
    runs = [Run(MODEL, s, 0) for s in ("eth", "hotel", "univ", "zara1", "zara2")]
    waiting, new, done, stale, old = runs
    _trained(tmp_path, waiting, done=40)  # still training
    for r in (new, done, stale, old):
        _trained(tmp_path, r, weights=f"w-{r.scene}".encode())
    _refitted(tmp_path, _fit(done), _sha(done.dir(tmp_path) / "best" / "weights.pt"))
    _refitted(tmp_path, _fit(stale), "0" * 64)  # made from a checkpoint since replaced
    sha = _sha(old.dir(tmp_path) / "best" / "weights.pt")
    _refitted(tmp_path, _fit(old), sha, pipeline=PIPELINE_VERSION - 1)
    states = [refit_status(_fit(r), tmp_path) for r in runs]
    assert states == ["waiting", "new", "done", "stale", "stale"]
    (_fit(new).dir(tmp_path) / "best").mkdir(parents=True)  # interrupted: no refit.json
    assert refit_status(_fit(new), tmp_path) == "partial"
    with run_lock(_fit(new).work_dir(tmp_path)):
        assert refit_status(_fit(new), tmp_path) == "running"
    (waiting.dir(tmp_path) / "diverged.json").write_text("{}")
    assert refit_status(_fit(waiting), tmp_path) == "diverged"

    args = ["campaign", "status", "--reports", str(tmp_path), "--seeds", "1", "--scenes"]
    assert main([*args, "hotel,univ", "--models", f"{MODEL},{MODEL}.refit_prior"]) == 0
    out = capsys.readouterr().out
    assert "| cvae_stgcnn.z20.refit_prior | univ    |      0 | done     | refit    |" in out
    assert "| cvae_stgcnn.z20.refit_prior | hotel   |      0 | partial  | refit    | 1 min" in out
    assert "2 done\nrefits: 1 done, 1 partial" in out
    # a refit to go is estimated from the refits that are done (20 epochs of 3 s)
    assert "training left: about 1 min of one core" in out and "refits included" in out
    assert "nothing left" not in out
    # the done refit's 20 epochs of 3 s; the partial one has no refit.json to count
    assert ", 1 min of refits (wall: the same sum over 1 done refit(s))" in out
    assert ", none recorded by the 1 done refit(s) (wall only)" in out  # refit.json: no cpu_s
    doc = json.loads((_fit(done).dir(tmp_path) / "refit.json").read_text())
    (_fit(done).dir(tmp_path) / "refit.json").write_text(json.dumps(doc | {"cpu_s": 150.0}))
    assert main([*args, "hotel,univ", "--models", f"{MODEL},{MODEL}.refit_prior"]) == 0
    out = capsys.readouterr().out
    assert ", 2 min of refits (cpu_s in the refit.json of 1 of 1 done refit(s))" in out
    assert main([*args, "univ", "--models", f"{MODEL},{MODEL}.refit_prior"]) == 0
    assert "nothing left to train or refit" in capsys.readouterr().out


def test_run_refits_exactly_the_pending_refits_and_retires_the_stale(
    tmp_path: Path, fake_refits, capsys
) -> None:
    runs = [Run(MODEL, s, 0) for s in ("eth", "hotel", "univ", "zara1")]
    new, done, stale, waiting = runs
    other = Run("social_stgcnn", "eth", 0)
    for r in (new, done, stale, other):
        _trained(tmp_path, r, weights=f"w-{r.scene}-{r.model}".encode())
    _trained(tmp_path, waiting, done=7)
    kept = _refitted(tmp_path, _fit(done), _sha(done.dir(tmp_path) / "best" / "weights.pt"))
    _refitted(tmp_path, _fit(stale), "ab" * 32)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    finished = campaign.run_campaign([], tmp_path, jobs=2, refits=[_fit(r) for r in runs])
    assert sorted(f.scene for f in fake_refits) == ["eth", "univ"]
    assert dict(finished) == {_fit(new): 0, _fit(stale): 0}
    assert [refit_status(_fit(r), tmp_path) for r in runs] == ["done", "done", "done", "waiting"]
    assert (kept / "best" / "weights.pt").read_bytes() == b"refit"  # a done refit is kept
    retired = tmp_path / "runs" / ".retired" / f"{MODEL}.refit_prior" / "univ" / f"seed0.{'ab' * 6}"
    assert json.loads((retired / "refit.json").read_text())["source_sha256"] == "ab" * 32
    assert not list(tmp_path.rglob("*.refit-tmp"))  # nothing half written left behind
    # no training run (of this or any other model) was touched
    for path, data in before.items():
        if "refit_prior" not in path.as_posix():
            assert path.read_bytes() == data, path
    assert "1 refit(s) left: their source run is not done" in capsys.readouterr().out


def test_a_source_trained_again_in_the_run_gets_its_refit_replaced(
    tmp_path: Path, fake_refits, monkeypatch, capsys
) -> None:
    stale, new = Run(MODEL, "eth", 0), Run(MODEL, "hotel", 0)
    _trained(tmp_path, stale, pipeline=PIPELINE_VERSION - 1)  # to be trained again
    old_sha = _sha(stale.dir(tmp_path) / "best" / "weights.pt")
    _refitted(tmp_path, _fit(stale), old_sha)
    assert refit_status(_fit(stale), tmp_path) == "waiting"  # its source is stale
    assert refit_status(_fit(new), tmp_path) == "waiting"
    trained = []

    def fake_command(run, reports, data_root, resume, extra=()):
        trained.append(run)
        _trained(reports, run, weights=f"retrained-{run.scene}".encode())
        return [sys.executable, "-c", "pass"]

    monkeypatch.setattr(campaign, "command", fake_command)
    fits = [_fit(stale), _fit(new)]
    finished = campaign.run_campaign([stale, new], tmp_path, jobs=1, refits=fits)
    assert trained == [stale, new] and set(fake_refits) == set(fits)
    assert dict(finished) == {stale: 0, new: 0, fits[0]: 0, fits[1]: 0}
    record = json.loads((fits[0].dir(tmp_path) / "refit.json").read_text())
    assert record["source_sha256"] == _sha(stale.dir(tmp_path) / "best" / "weights.pt")
    assert record["source_sha256"] != old_sha
    retired = tmp_path / "runs" / ".retired" / f"{MODEL}.refit_prior" / "eth"
    assert (retired / f"seed0.{old_sha[:12]}" / "refit.json").is_file()
    assert [refit_status(f, tmp_path) for f in fits] == ["done", "done"]
    assert "replaced by a refit of the source's checkpoint now" in capsys.readouterr().out


def test_a_failed_refit_is_retried_then_reported_and_installs_nothing(
    tmp_path: Path, monkeypatch
) -> None:
    run = Run(MODEL, "eth", 0)
    _trained(tmp_path, run)
    tries = []

    def failing(fit, reports, data_root):
        tries.append(fit)
        return [sys.executable, "-c", "raise SystemExit(1)"]

    monkeypatch.setattr(campaign_refit, "refit_command", failing)
    pause = campaign.time.sleep
    monkeypatch.setattr(campaign.time, "sleep", lambda s: pause(min(s, 0.05)))
    finished = campaign.run_campaign([], tmp_path, refits=[_fit(run)], retries=1)
    assert len(tries) == 2 and finished == [(_fit(run), 1)]
    assert not _fit(run).dir(tmp_path).exists()
    assert refit_status(_fit(run), tmp_path) == "new"


SPEC = """
[[row]]
name = "cvae"
model = "cvae_stgcnn.z10"
tables = ["table1_compare"]
[row.train]
scenes = ["eth", "hotel"]
seeds = [0, 1]

[[row]]
name = "cvae_refit"
model = "cvae_stgcnn.z10.refit_prior"
tables = ["table1_compare"]
latent = true
[row.refit]
from = "cvae"
"""


def _rows(out: str) -> list[tuple[str, str]]:
    cells = [[c.strip() for c in ln.split("|")[1:-1]] for ln in out.splitlines()]
    return [(c[0], c[3]) for c in cells if len(c) > 4 and c[2].isdigit()]


def test_models_selects_refits_alone_or_training_alone(tmp_path: Path, capsys) -> None:
    (tmp_path / "paper.toml").write_text(SPEC, encoding="utf-8")
    spec = load_spec(tmp_path / "paper.toml", check_models=True)
    assert spec.row("cvae_refit").runs == "cvae.refit_prior"  # refit-prior --as-run's folder
    assert spec.row("cvae_refit").kind == "trained"
    base = ["campaign", "status", "--reports", str(tmp_path), "--models"]
    assert main([*base, "cvae_stgcnn.z10.refit_prior"]) == 0
    assert _rows(capsys.readouterr().out) == [("cvae.refit_prior", "waiting")] * 4
    assert main([*base, "cvae", "--scenes", "hotel", "--seed", "1"]) == 0
    assert _rows(capsys.readouterr().out) == [("cvae", "new")]
    with pytest.raises(SystemExit, match="--models: unknown nope; the spec trains cvae, "):
        main([*base, "nope"])
    # the built-in grid: the same names select the same way
    grid = ["campaign", "status", "--reports", str(tmp_path), "--seeds", "1", "--models"]
    assert main([*grid, "spp_cvae.refit_prior", "--scenes", "eth"]) == 0
    assert _rows(capsys.readouterr().out) == [("spp_cvae.refit_prior", "waiting")]


def test_the_built_in_grid_refits_what_the_paper_spec_refits() -> None:
    spec = load_spec(ROOT / "reports" / "paper.toml", check_models=True)
    runs = campaign_runs(spec, ROOT / "reports")
    from_spec = campaign_refits(spec, runs)
    built_in = paper_refits(paper_grid(3))

    def cells(fits):
        return {(f.source.model, f.folder, f.model, f.scene, f.seed) for f in fits}

    assert cells(from_spec) == cells(built_in) and len(built_in) == 2 * 5 * 3
    from trajbench.train.refit_prior import RefitConfig

    assert campaign_refit.REFIT_EPOCHS == RefitConfig().epochs  # the estimate's budget
    for row in ("cvae_stgcnn.z20.refit_prior", "spp_cvae.refit_prior"):
        assert spec.row(row).runs == row and spec.row(row).refit_from == row[: -len(".refit_prior")]


def _row(**extra):
    return {"name": "fit", "model": "cvae_stgcnn.z10.refit_prior", "tables": ["table1_compare"],
            **extra}  # fmt: skip


TRAINED = {"name": "src", "model": "cvae_stgcnn.z10", "tables": ["table1_compare"], "train": {}}
WEIGHTS = {"name": "x", "model": "cvae_stgcnn.z10", "tables": ["table1_compare"], "weights": "w"}


@pytest.mark.parametrize(
    "rows, message",
    [
        ([_row(refit="src")], "refit must be a table"),
        ([_row(refit={"form": "src"})], "unknown key 'form' \\(did you mean 'from'\\?\\)"),
        ([_row(refit={"from": 3})], "refit.from must name a row with \\[row.train\\], got 3"),
        ([_row(refit={"from": "src"})], "refit.from = 'src' names no row with \\[row.train\\]"),
        ([WEIGHTS, _row(refit={"from": "x"})], "refit.from = 'x' names no row with"),
        ([TRAINED, _row(refit={"from": "src"}, weights="w")], "weights do not apply"),
        ([TRAINED, _row(refit={"from": "src"}, runs="src")], "the source row's own folder"),
    ],
)
def test_refit_rows_are_checked(rows, message):
    with pytest.raises(SpecError, match=message):
        parse_spec({"row": rows})


def test_a_refit_of_a_model_without_a_prior_is_refused():
    social = {**TRAINED, "model": "social_stgcnn"}
    with pytest.raises(SpecError, match="refit.from = 'src': model 'social_stgcnn' has no learned"):
        parse_spec({"row": [social, _row(refit={"from": "src"})]}, check_models=True)


def test_a_real_refit_names_its_source_checkpoint_and_reads_as_a_run(tmp_path, monkeypatch):
    import torch
    from synthetic_root import synthetic_root

    from trajbench.paper.runs import find_runs
    from trajbench.train.config import TrainConfig
    from trajbench.train.train import train

    root, reports = synthetic_root(tmp_path / "data", ("eth",)), tmp_path / "reports"
    source = Run("cvae_stgcnn.z10", "eth", 0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        config = TrainConfig(model=source.model, scene="eth", epochs=1, batch_size=4,
                             out_dir=str(source.dir(reports)), data_root=str(root))  # fmt: skip
        train(config, progress=False)
    finally:
        torch.set_num_threads(threads)
    real = campaign_refit.refit_command
    monkeypatch.setattr(campaign_refit, "refit_command",
                        lambda *a: real(*a) + ["--epochs", "1"])  # fmt: skip
    pause = campaign.time.sleep
    monkeypatch.setattr(campaign.time, "sleep", lambda s: pause(min(s, 0.05)))
    fit = _fit(source)
    assert campaign.run_campaign([], reports, refits=[fit], data_root=str(root)) == [(fit, 0)]
    sha = _sha(source.dir(reports) / "best" / "weights.pt")
    record = json.loads((fit.dir(reports) / "refit.json").read_text())
    meta = json.loads((fit.dir(reports) / "best" / "meta.json").read_text())
    assert record["source_sha256"] == meta["refit_prior"]["source_sha256"] == sha
    assert refit_status(fit, reports) == "done"
    assert {r.model for r in find_runs(reports)} == {source.model, fit.folder}


def test_with_ray_the_refits_run_on_the_driver_after_the_ray_runs(
    tmp_path: Path, fake_refits, monkeypatch
) -> None:
    from trajbench.train import campaign_ray

    source = Run(MODEL, "eth", 0)
    _trained(tmp_path, source)
    sent = []

    def fake_ray(runs, *args, **kwargs):
        sent.append(runs)
        return []

    monkeypatch.setattr(campaign_ray, "run_campaign_ray", fake_ray)
    args = ["campaign", "run", "--executor", "ray", "--reports", str(tmp_path), "--seeds", "1"]
    assert main([*args, "--models", f"{MODEL}.refit_prior", "--scenes", "eth"]) == 0
    assert sent == [[]]  # --models X.refit_prior: nothing to train
    assert fake_refits == [_fit(source)] and refit_status(_fit(source), tmp_path) == "done"
