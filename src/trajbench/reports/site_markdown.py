"""Markdown of ``reports/`` (the findings, the timing report) as HTML for the site, with
its references to the tables pointed at the page.

markdown-it-py parses (CommonMark plus pipe tables; raw HTML in the text is escaped), then
the tokens are rewritten before rendering:

- a link to ``tables/<key>.<ext>`` goes to that table on the page, to the row and cell
  its text (or its ``#fragment``) names where it names one;
- a link to ``figures/<stem>.png|pdf`` goes to the figure; other relative links go to
  the file in ``reports/`` (the page sits in ``reports/site/``);
- a table cell that names a table ("Table I", a table key) and one of its rows links,
  whole, to the cell it names (the row whose label it contains, the scene and ADE/FDE it
  names: a leaderboard cell; in other tables the row);
- "Table I", "Table II", "Table III" elsewhere in the text link to the table.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field

from markdown_it import MarkdownIt
from markdown_it.token import Token

ROMAN = {"I": "table1_compare", "II": "table2_latent", "III": "table3_encoders"}
_TABLE_WORD = re.compile(r"\bTable (III|II|I)\b")
_TABLE_LINK = re.compile(r"^(?:\./)?tables/([A-Za-z0-9_]+)\.(?:md|tex|csv|json)(?:#(.*))?$")
_FIGURE_LINK = re.compile(r"^(?:\./)?figures/([A-Za-z0-9_]+)\.(?:png|pdf|json)(?:#.*)?$")
_ABSOLUTE = re.compile(r"^(?:[a-z][a-z0-9+.-]*:|#|/)", re.I)


def _plain(label: str) -> str:
    """A header or row label without units, arrows, seed counts and bracketed marks."""
    text = re.sub(r", trained \([^)]*\)", ", trained", label)
    text = re.sub(r"\s*\[[^\]]*\]|\s*\((?:m|m²|nats|reported)\)|[↓↑]", "", text)
    return text.strip()


def _contains(text: str, word: str) -> bool:
    return bool(word) and re.search(rf"(?<![\w-]){re.escape(word)}(?![\w-])", text) is not None


@dataclass
class _Where:
    anchor: str  # the table; its row headers are ``<anchor>-r<i>``
    rows: list[tuple[str, str, tuple[str, ...]]]  # (record name, label, cell texts) per row
    cells: dict[tuple[int, str, str], str]  # (row, column, metric or "") -> cell id
    values: dict[str, str]  # cell id -> its value as a list of cited cells prints it


@dataclass
class Citations:
    """Anchors of the tables, rows, cells and figures on the page."""

    tables: dict[str, _Where] = field(default_factory=dict)
    figures: dict[str, str] = field(default_factory=dict)

    def add_table(self, key: str, anchor: str, rows, cells, values=None) -> None:
        self.tables[key] = _Where(anchor, list(rows), dict(cells), dict(values or {}))

    def add_figure(self, stem: str, anchor: str) -> None:
        self.figures[stem] = anchor

    def table_in(self, text: str) -> str | None:
        for key in self.tables:  # "robot", "sampling": words, not names, in a text
            if "_" in key and _contains(text, key):
                return key
        m = _TABLE_WORD.search(text)
        return ROMAN[m.group(1)] if m and ROMAN[m.group(1)] in self.tables else None

    def resolve(self, key: str, text: str) -> str:
        """The most precise anchor in table ``key`` that ``text`` names: a cell, a row's
        header cell, or the table."""
        where = self.tables[key]
        lower = text.lower()
        metric = next((m for m in ("ade", "fde") if _contains(lower, m)), "")
        # the longest label the text holds; then the row whose cell holds the value the
        # text quotes (a quoted and a measured row may share a name); then a quoted row
        # only if the text speaks of the paper; then a row whose cells hold a word of the
        # text (a scene, a seed)
        paper = _contains(lower, "paper") or _contains(lower, "reported")
        words = set(re.findall(r"[\w.+-]+", lower))
        best: tuple | None = None
        for i, (name, label, texts) in enumerate(where.rows):
            forms = [f for f in {name, label, _plain(name), _plain(label)} if f and f in text]
            if not forms:
                continue
            cell = self._cell(where, i, lower, metric)
            quoted = bool(cell and where.values.get(cell, "\0") in text)
            fit = label.endswith("(reported)") == paper
            hits = sum(t.lower() in words for t in texts if t)
            score = (max(map(len, forms)), quoted, fit, hits, -i)
            if best is None or score > best[0]:
                best = (score, i, cell)
        if best is None:
            return where.anchor
        _, row, cell = best
        return cell or f"{where.anchor}-r{row}"  # else the row's header cell

    @staticmethod
    def _cell(where: _Where, row: int, lower: str, metric: str) -> str | None:
        cols = {c for (i, c, _m) in where.cells if i == row}
        named = [c for c in cols if _contains(lower, _plain(c).lower())]
        column = max(named, key=len, default=None)
        if column is None and metric:
            column = "avg" if "avg" in cols else None
        for m in (metric, "ade", ""):
            cell = where.cells.get((row, column, m)) if column else None
            if cell:
                return cell
        return None


def _text_of(children: Sequence[Token]) -> str:
    return "".join(t.content for t in children if t.type in ("text", "code_inline"))


def _link(href: str, inner: Sequence[Token]) -> list[Token]:
    return [Token("link_open", "a", 1, attrs={"href": href}), *inner, Token("link_close", "a", -1)]


def _rewrite_links(children: list[Token], cites: Citations, context: str = "") -> None:
    """``context``: the text of the table row around a cell that is one link (a list of
    cited cells names the row, column and metric in the cells beside the link)."""
    whole = (
        sum(t.type == "link_open" for t in children) == 1
        and children[0].type == "link_open"
        and children[-1].type == "link_close"
    )
    for i, tok in enumerate(children):
        if tok.type != "link_open":
            continue
        href = str(tok.attrGet("href") or "")
        end = next(j for j in range(i, len(children)) if children[j].type == "link_close")
        text = _text_of(children[i + 1 : end])
        if m := _TABLE_LINK.match(href):
            key, fragment = m.group(1), m.group(2) or ""
            if key in cites.tables:
                around = context if whole else ""
                tok.attrSet("href", "#" + cites.resolve(key, f"{fragment} {text} {around}"))
                continue
        if (m := _FIGURE_LINK.match(href)) and m.group(1) in cites.figures:
            tok.attrSet("href", "#" + cites.figures[m.group(1)])
        elif href and not _ABSOLUTE.match(href):
            tok.attrSet("href", "../" + href)


def _link_table_words(children: list[Token], cites: Citations) -> list[Token]:
    out: list[Token] = []
    depth = 0
    for tok in children:
        depth += tok.type == "link_open"
        depth -= tok.type == "link_close"
        if tok.type != "text" or depth or not _TABLE_WORD.search(tok.content):
            out.append(tok)
            continue
        pos = 0
        for m in _TABLE_WORD.finditer(tok.content):
            key = ROMAN[m.group(1)]
            if key not in cites.tables:
                continue
            out.append(_text(tok.content[pos : m.start()]))
            out += _link("#" + cites.tables[key].anchor, [_text(m.group(0))])
            pos = m.end()
        out.append(_text(tok.content[pos:]))
    return [t for t in out if t.type != "text" or t.content]


def _text(content: str) -> Token:
    tok = Token("text", "", 0)
    tok.content = content
    return tok


def _row_cells(tokens: Sequence[Token], start: int) -> list[str]:
    cells = []
    for tok in tokens[start + 1 :]:
        if tok.type == "tr_close":
            break
        if tok.type == "inline":
            cells.append(_text_of(tok.children or []))
    return cells


def _html(content: str) -> Token:
    tok = Token("html_block", "", 0)
    tok.content = content
    return tok


def render_markdown(text: str, cites: Citations) -> str:
    md = MarkdownIt("commonmark", {"html": False}).enable("table")
    tokens = []
    for tok in md.parse(text):  # a wide table scrolls in its own box, never the page
        if tok.type == "th_open":
            tok.attrSet("scope", "col")
        if tok.type == "table_open":
            tokens.append(_html('<div class="scroll" role="region" tabindex="0">\n'))
        tokens.append(tok)
        if tok.type == "table_close":
            tokens.append(_html("</div>\n"))
    row_text = ""
    for i, tok in enumerate(tokens):
        if tok.type == "tr_open":
            row_text = " | ".join(_row_cells(tokens, i))
        if tok.type != "inline" or tok.children is None:
            continue
        children = list(tok.children)
        in_row = i > 0 and tokens[i - 1].type in ("td_open", "th_open")
        _rewrite_links(children, cites, row_text if in_row else "")
        in_cell = in_row
        has_link = any(c.type == "link_open" for c in children)
        key = cites.table_in(_text_of(children)) if in_cell and not has_link else None
        anchor = cites.resolve(key, _text_of(children)) if key is not None else None
        if anchor is not None and anchor != cites.tables[key].anchor:
            children = _link("#" + anchor, children)  # the cell names a row of the table
        else:
            children = _link_table_words(children, cites)
        tok.children = children
    return md.renderer.render(tokens, md.options, {})
