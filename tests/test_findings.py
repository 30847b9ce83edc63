"""The findings report: every number it quotes comes from a table cell."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from trajbench.paper.findings import FindingsError, records_from_folder, render

REPORTS = Path(__file__).resolve().parents[1] / "reports"

RECORDS = {
    "table1_compare": [
        {"row": "CVAE z_len=20 (reported)", "column": "avg", "metric": "fde", "value": 0.60,
         "std": None},
        {"row": "CVAE z_len=20, trained (3 seeds)", "column": "avg", "metric": "fde",
         "value": 0.8761, "std": 0.0312},
        {"row": "Social-STGCNN, trained (3 seeds)", "column": "avg", "metric": "fde",
         "value": 0.7781, "std": 0.011},
        {"row": "SPP-CVAE, trained (2 seeds) [trained on data pipeline 1]", "column": "avg",
         "metric": "fde", "value": 0.78, "std": None},
    ],
    "paired_bootstrap": [
        {"row": f"CVAE - Social-STGCNN, seed {s}", "column": scene, "metric": m, "value": v,
         "std": None}
        for s, scene, lo, hi in [(0, "eth", -0.2, -0.1), (0, "hotel", -0.1, 0.1),
                                 (1, "eth", 0.05, 0.2), (1, "hotel", -0.3, -0.01)]
        for m, v in (("fde_lo", lo), ("fde_hi", hi))
    ],
}  # fmt: skip


def _write(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "findings.toml"
    path.write_text(body, encoding="utf-8")
    return path


CLAIM = """
[[claim]]
id = "fde"
claim = "moderate FDE gains"
paper = "AVG FDE {{cell table1_compare | CVAE z_len=20 (reported) | avg | fde}} vs 0.76 (quoted)"
measured = '''{{cell table1_compare | CVAE z_len=20, trained * | avg | fde}} against
{{cell table1_compare | Social-STGCNN, trained * | avg | fde | .3f}};
pairs: {{sig paired_bootstrap | CVAE - Social-STGCNN, seed * | fde}}'''
verdict = "does not hold"
"""


def test_placeholders_are_filled_from_the_cells_they_cite(tmp_path: Path) -> None:
    out = render(_write(tmp_path, CLAIM), RECORDS)
    row = next(line for line in out.text.splitlines() if line.startswith("| 1 |"))
    assert "AVG FDE 0.60 vs 0.76 (quoted)" in row
    assert "0.88 ± 0.03 against 0.778 ± 0.011" in row
    # lower: (0, eth), (1, hotel); equal: (0, hotel); higher: (1, eth)
    assert "pairs: 2 lower, 1 equal, 1 higher of 4" in row
    assert "**does not hold**" in row and "[paired_bootstrap](tables/paired_bootstrap.md)" in row
    cited = {(c.table, c.row) for c in out.cited}
    assert ("table1_compare", "CVAE z_len=20, trained (3 seeds)") in cited
    assert "| [table1_compare](tables/table1_compare.md) | CVAE z_len=20 (reported) |" in out.text


def test_a_quoted_row_and_a_measured_row_of_one_label_are_told_apart(tmp_path: Path) -> None:
    from types import SimpleNamespace

    from trajbench.paper.findings import records_from_tables

    recs = [
        SimpleNamespace(row="Official", column="avg", metric="fde", value=v, std=None, source=src)
        for v, src in ((0.76, "reported"), (0.7612, "measured"))
    ]
    records = records_from_tables([SimpleNamespace(key="table1_compare", records=recs)])
    body = """
[[claim]]
id = "x"
claim = "c"
paper = "{{cell table1_compare | Official (reported) | avg | fde}}"
measured = "{{cell table1_compare | Official | avg | fde | .4f}}"
verdict = "holds"
"""
    text = render(_write(tmp_path, body), records).text
    assert "| 1 | c | 0.76 | 0.7612 Cells: [table1_compare]" in text


def test_a_stale_row_is_cited_with_a_dagger(tmp_path: Path) -> None:
    body = CLAIM.replace("CVAE z_len=20, trained *", "SPP-CVAE, trained *")
    text = render(_write(tmp_path, body), RECORDS).text
    assert "0.78† against" in text and "provisional until the row is recomputed" in text
    # the citation may leave the stale tag out: it still finds the row, and marks it
    exact = CLAIM.replace("CVAE z_len=20, trained *", "SPP-CVAE, trained (2 seeds)")
    assert "0.78† against" in render(_write(tmp_path, exact), RECORDS).text


@pytest.mark.parametrize("mark", [
    " [checkpoint retrained since its evaluation]",
    " [evaluated by older code; checkpoint retrained since its evaluation]",
])  # fmt: skip
def test_a_row_made_from_a_replaced_checkpoint_is_cited_with_a_dagger(tmp_path, mark) -> None:
    records = {**RECORDS, "table1_compare": [
        {**r, "row": r["row"] + mark} if r["row"].startswith("Social") else r
        for r in RECORDS["table1_compare"]
    ]}  # fmt: skip
    text = render(_write(tmp_path, CLAIM), records).text
    assert "0.778 ± 0.011†;" in text and "made from a checkpoint trained again" in text
    # a bracket that is not a stale mark is no reason for a dagger
    records["table1_compare"][2] = {**RECORDS["table1_compare"][2], "row": "Social-STGCNN, "
                                    "trained (3 seeds) [K=20]"}  # fmt: skip
    claim = CLAIM.replace("Social-STGCNN, trained *", "Social-STGCNN, trained (3 seeds) [K=20]")
    text = render(_write(tmp_path, claim), records).text
    assert "0.778 ± 0.011;" in text and "†" not in text.split("## Cells cited")[0]


@pytest.mark.parametrize(
    "change, message",
    [
        (("does not hold", "holds, 0.12 better"), "the number 0.12 is typed in"),
        (("{{sig", "0.5 and {{sig"), "the number 0.5 is typed in"),
        (("table1_compare | Social", "table9 | Social"), "no table 'table9'"),
        (("Social-STGCNN, trained *", "Sozial*"), "no row of table1_compare matches 'Sozial*'"),
        (("Social-STGCNN, trained *", "*trained*"), "matches 3 rows"),
        (("| avg | fde | .3f", "| eth | fde | .3f"), "has no cell"),
        (('verdict = "does not hold"', 'verdict = "maybe"'), "must start with one of"),
        (('verdict = "does not hold"', "verdict = 3"), "every value must be a string"),
        (('id = "fde"', 'id = "fde"\nscore = "x"'), "unknown key(s) score"),
        (("{{sig", "{{mean"), "unknown placeholder"),
    ],
)
def test_a_typed_number_or_a_bad_citation_is_refused_naming_the_claim(
    tmp_path: Path, change, message
) -> None:
    body = CLAIM.replace(*change)
    with pytest.raises(FindingsError, match=re.escape(message)) as err:
        render(_write(tmp_path, body), RECORDS)
    assert str(tmp_path / "findings.toml") in str(err.value)


def test_integers_that_name_things_are_allowed(tmp_path: Path) -> None:
    body = CLAIM.replace('verdict = "does not hold"', 'verdict = "holds for z_len=20, best-of-20"')
    assert "holds for z_len=20, best-of-20" in render(_write(tmp_path, body), RECORDS).text


def test_the_published_findings_report_is_its_tables_cells() -> None:
    """reports/comparison.md is exactly what findings.toml renders to from the committed
    tables: a number edited into the report, or a table that moved, fails here."""
    findings = REPORTS / "findings.toml"
    if not findings.is_file():
        pytest.skip("no reports/findings.toml")
    expected = render(findings, records_from_folder(REPORTS / "tables")).text
    assert (REPORTS / "comparison.md").read_text(encoding="utf-8") == expected
