"""Issue 26: the static results page, without a browser (tests/test_site_browser.py drives
one). The committed page against the committed Table I, markup rules, a second render's
bytes, and the findings' citations pointing at the cells they name."""

from __future__ import annotations

import json
from html.parser import HTMLParser
from pathlib import Path

from helpers import paper_spec
from test_paper_inputs import _reports

from trajbench.cli.cli import main
from trajbench.datasets import PIPELINE_VERSION
from trajbench.reports.site import stale_words
from trajbench.reports.site_markdown import Citations

REPORTS = Path(__file__).resolve().parents[1] / "reports"


class _Page(HTMLParser):
    """Every element's attributes, and the text of each leaderboard cell."""

    def __init__(self) -> None:
        super().__init__()
        self.elements: list[tuple[str, dict[str, str]]] = []
        self.cells: dict[str, str] = {}
        self._cell: str | None = None

    def handle_starttag(self, tag, attrs):
        a = {k: v or "" for k, v in attrs}
        self.elements.append((tag, a))
        if tag == "td" and a.get("id", "").startswith("lb-"):
            self._cell = a["id"]
            self.cells[self._cell] = ""

    def handle_endtag(self, tag):
        if tag == "td":
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self.cells[self._cell] += data

    def find(self, tag: str, **want: str) -> list[dict[str, str]]:
        return [
            a for t, a in self.elements if t == tag and all(a.get(k) == v for k, v in want.items())
        ]


def _parse(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


def _check_markup(page: _Page) -> None:
    # real tables: every header cell says what it heads
    assert page.find("table") and all(a.get("scope") for a in page.find("th"))
    # nothing from the network: scripts, styles and images are files beside the page
    for tag, attr in (("script", "src"), ("link", "href"), ("img", "src")):
        for a in page.find(tag):
            assert attr in a and "//" not in a[attr] and not a[attr].startswith("/"), a


def test_the_committed_page_shows_the_committed_table1() -> None:
    page = _parse(REPORTS / "site" / "index.html")
    _check_markup(page)
    doc = json.loads((REPORTS / "tables" / "table1_compare.json").read_text("utf-8"))
    rows = [(a["data-row"], a["data-source"]) for a in page.find("tr") if "data-source" in a]
    keys = list(dict.fromkeys((r["row"], r["source"]) for r in doc["records"]))
    per_agent = rows[: len(keys)]
    assert per_agent == keys
    tds = {}
    for a in page.find("td"):
        ident = a.get("id", "")
        if ident.startswith("lb-table1_compare-r"):  # lb-<table>-r<row>-<column>-<metric>
            i, column, metric = ident.removeprefix("lb-table1_compare-r").split("-")
            tds[(int(i), column, metric)] = a
    assert len(tds) == len(doc["records"])
    for rec in doc["records"]:
        i = keys.index((rec["row"], rec["source"]))
        a = tds[(i, rec["column"], rec["metric"])]
        assert (float(a["data-value"]) if a["data-value"] else None) == rec["value"]
        assert (float(a["data-std"]) if a["data-std"] else None) == rec["std"]
        assert int(a["data-n"]) == rec["n"]
        shown = doc["rows"][i][1 + ["eth", "hotel", "zara1", "zara2", "univ", "avg"].index(
            rec["column"])].split(" / ")  # fmt: skip
        text = shown[("ade", "fde").index(rec["metric"])] if len(shown) == 2 else shown[0]
        assert page.cells[a["id"]] == text


def _render(reports: Path, out: Path) -> int:
    args = ["paper", "--reports", str(reports), "--out", str(out), "--only", "tables,site"]
    return main([*args, "--data-root", str(reports / "no-data")])


T1 = "[table1_compare](tables/table1_compare.md)"
COMPARISON = f"""\
Our CVAE against Table I: see [the table](tables/table1_compare.md) and Table II.

| table | row | column | metric | value |
|---|---|---|---|---|
| {T1} | CVAE z_len=20, trained (2 seeds) | hotel | fde | 1.0 |
| {T1} | CVAE z_len=20 | eth | ade | 0.73 |

<script>alert(1)</script> [elsewhere](provenance.md)
"""


def test_a_render_is_byte_identical_twice_and_links_its_citations(tmp_path: Path) -> None:
    reports = _reports(tmp_path)
    paper_spec(reports)
    (reports / "comparison.md").write_text(COMPARISON, encoding="utf-8")
    first, second = tmp_path / "a", tmp_path / "b"
    assert _render(reports, first) == 0 and _render(reports, second) == 0
    files = sorted(p.relative_to(first).as_posix() for p in (first / "site").rglob("*"))
    assert files == ["site/index.html", "site/site.css", "site/site.js"]
    for rel in files:
        assert (first / rel).read_bytes() == (second / rel).read_bytes()
    page = _parse(first / "site" / "index.html")
    _check_markup(page)
    label = "CVAE z_len=20, trained (2 seeds)"
    (row,) = page.find("tr", **{"data-row": label, "data-source": "measured"})[:1]
    index = int(row["data-order"])
    # the model's name opens its details, which hold its provenance
    (link,) = [a for a in page.find("a") if a.get("data-open")][:1]
    assert page.find("details", id=link["data-open"])
    text = (first / "site" / "index.html").read_text("utf-8")
    assert "checkpoint" in text.lower() and "Eval protocol" in text
    hrefs = [a["href"] for a in page.find("a")]
    # a list of cited cells links each to its cell; the quoted row when it is named alone
    assert f"#lb-table1_compare-r{index}-hotel-fde" in hrefs
    quoted = [a for a in page.find("tr") if a.get("data-row") == "CVAE z_len=20"][0]
    assert f"#lb-table1_compare-r{quoted['data-order']}-eth-ade" in hrefs
    assert "#lb-table1_compare" in hrefs and "#t-table2_latent" in hrefs
    assert "../provenance.md" in hrefs
    assert "<script>alert" not in text  # the findings' raw HTML is shown as text


def test_staleness_in_words() -> None:
    (words,) = stale_words(" [trained on data pipeline 1]", [])
    assert "data pipeline 1" in words and f"current one is {PIPELINE_VERSION}" in words
    assert stale_words("", []) == ()


def test_a_citation_finds_its_cell_where_a_quoted_and_a_measured_row_share_a_name() -> None:
    name = "Social-STGCNN, official checkpoints"
    cites = Citations()
    rows = [(name, f"{name} (reported)", ()), (name, name, ())]
    cells = {(0, "eth", "ade"): "q", (1, "eth", "ade"): "m", (1, "avg", "fde"): "m-avg"}
    cites.add_table("table1_compare", "lb", rows, cells, {"q": "0.7400", "m": "0.7318"})

    def at(text: str) -> str:
        return cites.resolve("table1_compare", text)

    assert at(f"table1_compare | {name} | eth | ade | 0.7400") == "q"  # by the value
    assert at(f"table1_compare | {name} | eth | ade | 0.7318") == "m"
    assert at(f"{name}, ETH ADE, in the paper") == "q"  # the text speaks of the paper
    assert at(f"{name}: FDE") == "m-avg"  # no scene named: the average
    assert at("Sophie, ETH") == "lb"  # no row of the table: the table


FINDINGS = """
[[claim]]
id = "fde"
claim = "moderate FDE gains"
paper = "AVG FDE {{cell table1_compare | CVAE z_len=20 (reported) | avg | fde}} (quoted)"
measured = "HOTEL FDE {{cell table1_compare | CVAE z_len=20, trained * | hotel | fde}}"
verdict = "does not hold"
"""


def test_the_page_shows_the_findings_this_render_wrote(tmp_path: Path) -> None:
    reports = _reports(tmp_path)
    paper_spec(reports)
    (reports / "findings.toml").write_text(FINDINGS, encoding="utf-8")
    args = ["paper", "--reports", str(reports), "--only", "tables,readme,site"]
    assert main([*args, "--data-root", str(reports / "no-data")]) == 0
    page = _parse(reports / "site" / "index.html")
    rows: dict[str, str] = {}
    for a in page.find("tr"):  # the per-agent board comes first
        if "data-source" in a:
            rows.setdefault(a["data-row"], a["data-order"])
    hrefs = [a["href"] for a in page.find("a")]
    # the list of cited cells at the end of the report links each cell
    assert f"#lb-table1_compare-r{rows['CVAE z_len=20, trained (2 seeds)']}-hotel-fde" in hrefs
    assert f"#lb-table1_compare-r{rows['CVAE z_len=20']}-avg-fde" in hrefs
    text = (reports / "site" / "index.html").read_text("utf-8")
    assert "moderate FDE gains" in text and text.count("does not hold") == 1
