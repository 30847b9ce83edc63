"""Paired bootstraps under spread-matched sampling (issue 22): each side samples at the
temperature its own spread-matched result chose; the result records them, goes stale
when they change, and the table, figure and findings tell the two samplings apart.

Two sampled constant-velocity rows (the heading std scales with ``heading_scale``, the
model's temperature) on small synthetic scenes: no checkpoints, seconds to run.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from synthetic_root import synthetic_root

from trajbench.bench.run_eval import EvalSpec, run_eval
from trajbench.paper import paper, paper_figures, paper_jobs
from trajbench.paper import plan as paper_plan
from trajbench.paper.findings import FindingsError, records_from_tables, render
from trajbench.paper.spec import SpecError, parse_spec
from trajbench.protocols.metric_registry import get_metric
from trajbench.protocols.stats import paired_bootstrap
from trajbench.reports import tables

GRID = [0.5, 1.0, 2.0]


def _doc(**paired) -> dict:
    rows = [
        {"name": "wide", "model": "constant_velocity_sampled", "label": "Wide",
         "tables": ["table1_compare"], "scenes": ["eth", "hotel"],
         "spread_matched": {"grid": GRID, "criterion": "fde"}},
        {"name": "narrow", "model": "constant_velocity_sampled", "label": "Narrow",
         "options": {"heading_std_deg": 5.0}, "tables": ["table1_compare"],
         "scenes": ["eth", "hotel"], "spread_matched": {"grid": GRID, "criterion": "fde"}},
        {"name": "plain", "model": "constant_velocity", "tables": ["table1_compare"],
         "scenes": ["eth"]},
    ]  # fmt: skip
    pair = {"a": "wide", "b": "narrow", "bootstrap": 200}
    return {
        "row": rows,
        "paired": [pair, {**pair, "sampling": "spread_matched", **paired}],
        "text": {"paired_bootstrap": {"claim": "Claim: wide beats narrow."}},
    }


@pytest.mark.parametrize(
    "paired, message",
    [
        ({"sampling": "spread"}, "sampling 'spread' (did you mean 'spread_matched'?)"),
        ({"sampling": True}, "expected one of default, spread_matched"),
        ({"b": "plain"}, "row(s) 'plain' have no spread_matched key"),
        ({"sampling": "default"}, "compared by an earlier [[paired]]"),
    ],
)
def test_a_bad_paired_sampling_is_refused(paired: dict, message: str) -> None:
    with pytest.raises(SpecError) as e:
        parse_spec(_doc(**paired))
    assert "paired 2" in str(e.value) and message in str(e.value)


def _direct(data: Path, overrides: dict, temperature: float, scene: str) -> dict:
    """The per-window stats of one side sampled at ``temperature``, computed on its own."""
    stats: dict = {}
    spec = EvalSpec("constant_velocity_sampled", None, scenes=[scene], k=20, seeds=[0],
                    metrics=["ade", "fde"], batch_size=512,
                    overrides={**overrides, "heading_scale": temperature})  # fmt: skip
    run_eval(spec, data, keep_stats=stats)
    return stats[(scene, 0)]


def _set_chosen(path: Path, chosen: dict[str, float]) -> None:
    doc = json.loads(path.read_text())
    doc["config"]["temperature"]["chosen"] = chosen
    path.write_text(json.dumps(doc))


def test_a_spread_matched_pair_samples_each_side_at_its_chosen_temperature(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    data, reports = synthetic_root(tmp_path / "data"), tmp_path / "reports"
    spec = parse_spec(_doc())
    plan = paper_plan.plan_jobs(reports, data, spec=spec, metrics="ade,fde", latent=False)
    default, spread = plan.paired
    assert default.path(reports) == reports / "results/paired/wide_vs_narrow.json"
    assert spread.path(reports) == reports / "results/paired/wide_vs_narrow.spread_matched.json"
    assert "sampling" not in default.config()  # default results keep their config
    # a paired job answers to the name the dry run prints (paired/<job>) as well
    only = paper_plan.plan_jobs(reports, data, spec=spec, rows=["paired/*.spread_matched"],
                                metrics="ade,fde", latent=False)  # fmt: skip
    assert [j.name for j in only.paired] == [spread.name]
    # without the spread-matched results it cannot run, and says which is missing
    assert not paper_jobs.paired_is_current(spread, reports, data)
    with pytest.raises(ValueError, match="spread_matched/wide.json: no spread-matched result"):
        paper_jobs.run_paired_job(spread, data, reports)

    summary = paper_jobs.recompute(plan, reports, data, progress=False, log=lambda _: None)
    assert not summary.failed
    # the spread-matched jobs run before the paired job that reads their choice
    assert summary.ran.index("spread_matched/wide") < summary.ran.index(
        "paired/wide_vs_narrow.spread_matched"
    )
    sm = reports / "results" / "spread_matched"
    chosen = {n: json.loads((sm / f"{n}.json").read_text())["config"]["temperature"]["chosen"]
              for n in ("wide", "narrow")}  # fmt: skip
    doc = json.loads(spread.path(reports).read_text())
    t = doc["config"]["temperature"]
    assert doc["config"]["sampling"] == "spread_matched"
    assert (t["a"]["chosen"], t["b"]["chosen"]) == (chosen["wide"], chosen["narrow"])
    assert t["a"]["option"] == "heading_scale" and t["a"]["result"].endswith("wide.json")
    assert paper_jobs.paired_is_current(spread, reports, data)

    # another choice (as a re-run on new checkpoints could make): stale, and when run the
    # rows are the bootstrap of the two sides sampled at exactly those temperatures
    _set_chosen(sm / "wide.json", {"eth": 2.0, "hotel": 0.5})
    _set_chosen(sm / "narrow.json", {"eth": 0.5, "hotel": 2.0})
    assert not paper_jobs.paired_is_current(spread, reports, data)
    paper_jobs.run_paired_job(spread, data, reports)
    assert paper_jobs.paired_is_current(spread, reports, data)
    doc = json.loads(spread.path(reports).read_text())
    plain = json.loads(default.path(reports).read_text())
    rows = {(r["scene"], r["metric"]): r for r in doc["rows"]}
    for scene, ta, tb in (("eth", 2.0, 0.5), ("hotel", 0.5, 2.0)):
        sa = _direct(data, {}, ta, scene)
        sb = _direct(data, {"heading_std_deg": 5.0}, tb, scene)
        for m in ("ade", "fde"):
            metric, row = get_metric(m), rows[(scene, m)]
            diff, lo, hi = paired_bootstrap(sa[m], sb[m], metric.aggregate, n=200, seed=0)
            assert row["a"] == pytest.approx(metric.aggregate(sa[m].rows), rel=1e-12)
            assert row["b"] == pytest.approx(metric.aggregate(sb[m].rows), rel=1e-12)
            assert (row["diff"], row["lo"], row["hi"]) == pytest.approx((diff, lo, hi), rel=1e-12)
    at_one = {(r["scene"], r["metric"]): r["a"] for r in plain["rows"]}
    assert rows[("eth", "fde")]["a"] != pytest.approx(at_one[("eth", "fde")])

    # a spread-matched result that is missing, or stale (another grid), makes it stale
    moved = sm / "narrow.json"
    moved.rename(tmp_path / "narrow.json")
    assert not paper_jobs.paired_is_current(spread, reports, data)
    (tmp_path / "narrow.json").rename(moved)
    assert paper_jobs.paired_is_current(spread, reports, data)
    regrid = parse_spec({**_doc(), "row": [
        {**r, "spread_matched": {"grid": [1.0, 2.0], "criterion": "fde"}}
        if r["name"] == "narrow" else r for r in _doc()["row"]
    ]})  # fmt: skip
    (_, stale) = paper_plan.plan_jobs(reports, data, spec=regrid, latent=False).paired
    assert not paper_jobs.paired_is_current(stale, reports, data)
    with pytest.raises(ValueError, match="narrow.json: the spread-matched result is stale"):
        paper_jobs.run_paired_job(stale, data, reports)

    # both samplings in the table, the figure and the findings
    inputs = paper.read_inputs(reports, spec=spec)
    table = paper.paired(inputs)
    assert table.header[:4] == ("A - B", "Scene", "Seed", "Sampling")
    cells = [row[:4] for group in table.groups for row in group]
    assert cells == [
        ("Wide - Narrow", "ETH", "—", "default"),  # neither row is trained: no seed
        ("Wide - Narrow", "HOTEL", "—", "default"),
        ("Wide - Narrow", "ETH", "—", "spread-matched (T 2 / 0.5)"),
        ("Wide - Narrow", "HOTEL", "—", "spread-matched (T 0.5 / 2)"),
    ]
    assert table.notes[-1] == "Claim: wide beats narrow."
    fde = [r for r in table.records if r.metric == "fde_diff" and r.column == "eth"]
    assert [(r.row, r.value) for r in fde] == [
        ("Wide - Narrow", plain["rows"][1]["diff"]),
        ("Wide - Narrow, spread-matched", rows[("eth", "fde")]["diff"]),
    ]
    entry = paper_figures.paired_forest(inputs, reports)
    drawn = json.loads((reports / "figures" / "paired_bootstrap.json").read_text())
    assert entry.written and "not yet computed" not in entry.note
    assert list(drawn) == [
        "ADE: Wide - Narrow", "ADE: Wide - Narrow (spread-matched)",
        "FDE: Wide - Narrow", "FDE: Wide - Narrow (spread-matched)",
    ]  # fmt: skip
    assert drawn["FDE: Wide - Narrow (spread-matched)"][0]["diff"] == rows[("eth", "fde")]["diff"]
    _findings_tell_the_samplings_apart(tmp_path, table, plain, doc)


def _findings_tell_the_samplings_apart(tmp_path: Path, table, plain: dict, doc: dict) -> None:
    def sig(how: str, metric: str = "fde") -> str:
        body = f"""[[claim]]
id = "x"
claim = "c"
paper = "p"
measured = "{{{{sig paired_bootstrap | Wide - Narrow* | {metric}{how}}}}}"
verdict = "undecided"
"""
        path = tmp_path / "findings.toml"
        path.write_text(body, encoding="utf-8")
        out = render(path, records_from_tables([table]))
        return next(ln for ln in out.text.splitlines() if ln.startswith("| 1 |"))

    def expect(rows: list[dict], metric: str) -> str:
        picked = [r for r in rows if r["metric"] == metric]
        low = sum(r["hi"] < 0 for r in picked)
        high = sum(r["lo"] > 0 for r in picked)
        return f"{low} lower, {len(picked) - low - high} equal, {high} higher of {len(picked)}"

    for metric in ("ade", "fde"):
        assert expect(plain["rows"], metric) in sig("", metric)
        assert expect(plain["rows"], metric) in sig(" | default", metric)
        assert expect(doc["rows"], metric) in sig(" | spread_matched", metric)
    with pytest.raises(FindingsError, match="sig sampling 'qmc'; expected one of default"):
        sig(" | qmc")


def test_the_table_shows_planned_pairs_without_results_as_not_yet_computed() -> None:
    doc = {
        "config": {"model_a": "a", "model_b": "b", "train_seed": 0, "scenes": ["eth"],
                   "metrics": ["fde"], "level": 0.95, "k": 20, "seed": 0, "bootstrap": 9},
        "rows": [{"scene": "eth", "metric": "fde", "a": 1.0, "b": 2.0, "diff": -1.0,
                  "lo": -1.5, "hi": -0.5, "significant": True}],
    }  # fmt: skip
    plain = tables.paired_table([doc])
    assert plain.header[3] == "FDE A" and plain.notes[-1] == tables.PAIRED_CLAIM
    both = tables.paired_table([doc], missing=[("a", "b", "spread_matched")], samplings=True)
    assert both.groups[-1] == (("a - b", "—", "—", "spread-matched", "—", "—", "not yet computed"),)
    assert both.groups[0][0][3] == "default" and "Not yet computed" in " ".join(both.notes)
    assert [r.row for r in both.records] == [r.row for r in plain.records]  # cited as before


def test_a_planned_pair_without_a_result_says_what_it_waits_for(tmp_path: Path) -> None:
    """A pair whose trained row has no runs says so, where the table used to show an
    empty seed; a computed pair of untrained rows shows no seed ("—"), never "None"."""
    from trajbench.paper.inputs import Inputs
    from trajbench.paper.runs import Run

    rows = [
        {"name": "mine", "model": "social_stgcnn", "label": "Mine", "tables": ["table1_compare"],
         "train": {"scenes": ["eth"]}},
        {"name": "theirs", "model": "social_stgcnn", "label": "Theirs",
         "tables": ["table1_compare"], "train": {"scenes": ["eth"]}},
        {"name": "cv", "model": "constant_velocity", "label": "CV", "tables": ["table1_compare"]},
        {"name": "cvs", "model": "constant_velocity_sampled", "label": "CVS",
         "tables": ["table1_compare"]},
    ]  # fmt: skip
    pairs = [{"a": "cvs", "b": "cv"}, {"a": "mine", "b": "cv"}, {"a": "mine", "b": "theirs"}]
    spec = parse_spec({"row": rows, "paired": pairs})
    done = {"config": {"model_a": "constant_velocity_sampled", "model_b": "constant_velocity",
                       "train_seed": None, "scenes": ["eth"], "metrics": ["ade", "fde"],
                       "level": 0.95, "k": 20, "seed": 0, "bootstrap": 9},
            "rows": [{"scene": "eth", "metric": m, "a": 1.0, "b": 2.0, "diff": -1.0, "lo": -1.5,
                      "hi": -0.5, "significant": True} for m in ("ade", "fde")],
            "spec_rows": ["cvs", "cv"], "sampling": "default"}  # fmt: skip

    def table(runs: list[Run]):
        return paper.paired(Inputs(tmp_path, [], [], [], None, runs, [done], spec=spec))

    (computed,), missing = table([]).groups
    assert computed[:3] == ("CVS - CV", "ETH", "—")
    assert [r.row for r in table([]).records][:1] == ["CVS - CV"]
    assert missing == (
        ("Mine - CV", "—", "—", "—", "—", "not computed: no trained runs of Mine yet",
         "—", "—", "—"),
        ("Mine - Theirs", "—", "—", "—", "—", "not computed: no trained runs of Mine or Theirs "
         "yet", "—", "—", "—"),
    )  # fmt: skip
    # runs of both rows, but of no common seed; then a pair that only waits for recompute
    ckpt = {"eth": tmp_path}
    runs = [Run("social_stgcnn", 0, ckpt, "mine", "mine"),
            Run("social_stgcnn", 1, ckpt, "theirs", "theirs")]  # fmt: skip
    _, missing = table(runs).groups
    assert [row[5] for row in missing] == [
        "not computed: `trajbench paper --recompute`",
        "not computed: no training seed with finished runs of both rows yet",
    ]


def test_a_pair_whose_side_is_refused_is_refused_with_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A side's spread-matched search that the prediction contract refuses (recorded with
    its job key) never gives the pair a temperature: the pair is refused too, saying
    which side, instead of failing on every recompute and counting as left to run."""
    from trajbench.paper.job_states import plan_states
    from trajbench.protocols.evaluate import NonFinitePredictionError

    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    data, reports = synthetic_root(tmp_path / "data"), tmp_path / "reports"
    plan = paper_plan.plan_jobs(reports, data, spec=parse_spec(_doc()), metrics="ade,fde",
                                latent=False)  # fmt: skip
    real = paper_jobs.run_job

    def refuse_wide(job, *a, **kw):
        if job.where == "spread_matched" and job.name == "wide":
            raise NonFinitePredictionError("wide predicted positions beyond 1e6 m")
        return real(job, *a, **kw)

    monkeypatch.setattr(paper_jobs, "run_job", refuse_wide)
    first = paper_jobs.recompute(plan, reports, data, progress=False, log=lambda _: None)
    # the pair's phase comes after the search failed: refused in the same recompute
    assert [n for n, _ in first.failed] == ["spread_matched/wide"]
    assert [n for n, _ in first.refused] == ["paired/wide_vs_narrow.spread_matched"]
    again = paper_jobs.recompute(plan, reports, data, progress=False, log=lambda _: None)
    assert not again.failed and not again.ran
    refused = dict(again.refused)
    assert set(refused) == {"spread_matched/wide", "paired/wide_vs_narrow.spread_matched"}
    assert refused["paired/wide_vs_narrow.spread_matched"].startswith(
        "spread_matched/wide is refused: NonFinitePredictionError"
    )
    states = {name: state for name, _, state in plan_states(plan, reports, data)}
    assert states["paired/wide_vs_narrow.spread_matched"].startswith("refused: spread_matched/")
    assert states["paired/wide_vs_narrow"] == "current"
