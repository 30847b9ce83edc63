"""The published results page (reports/site/index.html) in headless Chromium (issue 26).

Skipped when Selenium, Chromium or chromedriver is missing (`.ci/run` installs them). The
screenshots go to $TRAJBENCH_SITE_SCREENSHOTS (default: the test's temporary folder) and
their paths are printed.
"""

from __future__ import annotations

import base64
import json
import math
import os
import shutil
from pathlib import Path

import pytest

webdriver = pytest.importorskip("selenium.webdriver")

from selenium.webdriver.chrome.options import Options  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import Select  # noqa: E402

REPORTS = Path(__file__).resolve().parents[1] / "reports"
PAGE = REPORTS / "site" / "index.html"
BROWSER = next((p for n in ("chromium", "chromium-browser") if (p := shutil.which(n))), None)
DRIVER = shutil.which("chromedriver")

pytestmark = pytest.mark.skipif(
    not (BROWSER and DRIVER and PAGE.is_file()),
    reason="needs chromium and chromedriver (apt-get install chromium chromium-driver)",
)

# every leaderboard cell of the per-agent board, as the browser shows it
CELLS_JS = """
return Array.from(document.querySelectorAll('#lb-table1_compare-table tbody tr')).map(tr => ({
  row: tr.dataset.row, source: tr.dataset.source,
  cells: Array.from(tr.querySelectorAll('td[data-column]')).map(td => ({
    column: td.dataset.column, metric: td.dataset.metric, value: td.dataset.value,
    std: td.dataset.std, n: td.dataset.n, text: td.textContent, title: td.title}))
}));
"""


def _driver(width: int, *, scripts: bool = True):
    opts = Options()
    opts.binary_location = BROWSER
    # scrollbars hidden: the layout is then exactly the width asked for, in a screenshot too
    args = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage")
    for arg in (*args, "--hide-scrollbars"):
        opts.add_argument(arg)
    opts.add_argument("--window-size=1280,1000")
    if not scripts:
        opts.add_experimental_option(
            "prefs", {"profile.managed_default_content_settings.javascript": 2}
        )
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    # the viewport exactly (a headless window has a minimum width above 400)
    metrics = {"width": width, "height": 1000, "deviceScaleFactor": 1, "mobile": False}
    driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", metrics)
    driver.get(PAGE.as_uri())
    assert driver.execute_script("return window.innerWidth") == width
    return driver


def _shot(driver, name: str, folder: Path) -> Path:
    """A screenshot of the whole page (not only the viewport)."""
    shot = driver.execute_cdp_cmd(
        "Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True}
    )
    path = folder / f"{name}.png"
    path.write_bytes(base64.b64decode(shot["data"]))
    print(f"screenshot: {path}")
    return path


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    folder = Path(os.environ.get("TRAJBENCH_SITE_SCREENSHOTS") or tmp_path_factory.mktemp("site"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _json_rows() -> tuple[dict, list]:
    doc = json.loads((REPORTS / "tables" / "table1_compare.json").read_text("utf-8"))
    keys: list[tuple[str, str]] = []
    for rec in doc["records"]:
        if (rec["row"], rec["source"]) not in keys:
            keys.append((rec["row"], rec["source"]))
    return doc, keys


def _ordered(values: list[float | None], descending: bool) -> bool:
    numbers = [v for v in values if v is not None]
    # rows without a number go last in either direction
    tail_ok = all(v is None for v in values[len(numbers) :])
    return tail_ok and numbers == sorted(numbers, reverse=descending)


def _column(driver, board: str, key: str) -> list[float | None]:
    """One column's numbers, in the order the rows are shown (one round trip)."""
    column, metric = key.split("-")
    sel = f'#lb-{board}-table tbody tr td[data-column="{column}"][data-metric="{metric}"]'
    values = driver.execute_script(
        "return Array.from(document.querySelectorAll(arguments[0])).map(td => td.dataset.value)",
        sel,
    )
    return [float(v) if v else None for v in values]


def test_table1_sorting_and_details_in_chromium(shots: Path) -> None:
    driver = _driver(1280)
    try:
        doc, keys = _json_rows()
        shown = driver.execute_script(CELLS_JS)
        assert [(r["row"], r["source"]) for r in shown] == keys
        records = {(r["row"], r["source"], r["column"], r["metric"]): r for r in doc["records"]}
        for row, display in zip(shown, doc["rows"], strict=True):
            assert len(row["cells"]) == 12
            for i, cell in enumerate(row["cells"]):
                rec = records[(row["row"], row["source"], cell["column"], cell["metric"])]
                if rec["value"] is None:
                    assert cell["value"] == ""
                else:
                    assert math.isclose(float(cell["value"]), rec["value"], rel_tol=0, abs_tol=0)
                assert (float(cell["std"]) if cell["std"] else None) == rec["std"]
                assert int(cell["n"]) == rec["n"]
                parts = display[1 + i // 2].split(" / ")
                assert cell["text"] == (parts[i % 2] if len(parts) == 2 else parts[0])
                assert cell["title"]  # the ± and the seeds behind the cell, on hover
        quoted = driver.find_elements(By.CSS_SELECTOR, "#lb-table1_compare-table tr.reported")
        assert len(quoted) == sum(source == "reported" for _, source in keys)
        assert all("quoted" in tr.text for tr in quoted)

        # a header button sorts (ascending, then descending); the select sorts too
        button = driver.find_element(
            By.CSS_SELECTOR, '#lb-table1_compare-table th[data-sort="eth-fde"] button'
        )
        button.click()
        assert _ordered(_column(driver, "table1_compare", "eth-fde"), descending=False)
        button.click()
        assert _ordered(_column(driver, "table1_compare", "eth-fde"), descending=True)
        form = driver.find_element(By.ID, "sort-controls")
        assert form.is_displayed()
        Select(form.find_element(By.NAME, "column")).select_by_value("zara1")
        Select(form.find_element(By.NAME, "mode")).select_by_value("joint")
        joint = driver.find_element(By.ID, "lb-best_of_k-table")
        assert joint.is_displayed()
        assert not driver.find_element(By.ID, "lb-table1_compare-table").is_displayed()
        assert _ordered(_column(driver, "best_of_k", "zara1-ade"), descending=False)
        _shot(driver, "site-1280-joint-sorted", shots)

        # a model's name opens its details
        Select(form.find_element(By.NAME, "mode")).select_by_value("per-agent")
        link = driver.find_element(By.CSS_SELECTOR, "#lb-table1_compare-table a[data-open]")
        target = link.get_attribute("data-open")
        details = driver.find_element(By.ID, target)
        assert details.get_attribute("open") is None
        link.click()
        assert details.get_attribute("open") is not None
        prov = details.find_element(By.CSS_SELECTOR, "dl.prov")
        assert prov.is_displayed() and "Commit" in prov.text and "Eval protocol" in prov.text
        assert driver.execute_script(
            "return document.documentElement.scrollWidth <= document.documentElement.clientWidth"
        )
        _shot(driver, "site-1280-details", shots)
    finally:
        driver.quit()


def test_narrow_and_without_scripts(shots: Path) -> None:
    driver = _driver(400, scripts=False)
    try:
        # no page-wide sideways scrolling at 400 px; wide tables scroll in their own box
        assert driver.execute_script(
            "return document.documentElement.scrollWidth <= document.documentElement.clientWidth"
        )
        # without scripts: both leaderboards shown, the sort form (a script's) hidden
        assert driver.find_element(By.ID, "lb-table1_compare-table").is_displayed()
        assert driver.find_element(By.ID, "lb-best_of_k-table").is_displayed()
        assert not driver.find_element(By.ID, "sort-controls").is_displayed()
        summary = driver.find_element(By.CSS_SELECTOR, "details.model > summary")
        summary.click()  # <details> opens without scripts
        details = summary.find_element(By.XPATH, "..")
        assert details.get_attribute("open") is not None
        _shot(driver, "site-400-noscript", shots)
    finally:
        driver.quit()
