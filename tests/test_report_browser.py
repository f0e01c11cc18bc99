"""`hordewatch reproduce`'s report.html in a real browser (Playwright driving Debian's chromium):
every figure, and every panel of it, draws visible marks (bars, boxes, lines at least a pixel
wide or high), and plotly warns about nothing (the histograms once drew 0.01 px wide bars on
their log axes, and a shared axis was ignored with ``yaxis2.matches ignored``).

The browser is /usr/bin/chromium (`apt-get install chromium`); it is never downloaded, and its
absence fails the test rather than skipping it. The report is ``--tiny``'s (seconds to make);
its figures are built by the same code as ``--quick``'s and ``--full``'s. To check another
report, e.g. ``--quick``'s: ``HORDEWATCH_REPORT_HTML=DIR/report.html python3 -m pytest
tests/test_report_browser.py`` (the smoke-test label is then not expected).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from engine.paper.cli import main

CHROMIUM = Path("/usr/bin/chromium")

#: For every plotly graph: its title, and per subplot (plot group, e.g. "xy", "x2y2") the number of
#: marks with a drawn extent (bars and boxes at least 1 px by 1 px; lines at least 1 px long).
_COUNT_MARKS = """
() => Array.from(document.querySelectorAll('.plotly-graph-div')).map(graph => {
  const title = (graph._fullLayout.title && graph._fullLayout.title.text) || '';
  const subplots = {};
  graph._fullLayout._subplots.cartesian.forEach(name => { subplots[name] = 0; });
  const marks = graph.querySelectorAll('.scatterlayer path.js-line, .scatterlayer .points path, '
                                       + '.barlayer .point path, .boxlayer path.box');
  marks.forEach(path => {
    const d = path.getAttribute('d');
    if (!d || d === 'M0,0Z') return;
    const box = path.getBBox();
    const isLine = path.classList.contains('js-line');
    if (!(isLine ? (box.width >= 1 || box.height >= 1) : (box.width >= 1 && box.height >= 1))) return;
    let node = path.parentNode;  // the trace's subplot: the nearest group named like xy, x2y2
    while (node && !(node.getAttribute && /^x\\d*y\\d*$/.test(node.getAttribute('class') || ''))) node = node.parentNode;
    if (node) subplots[node.getAttribute('class')] += 1;
  });
  const bars = Array.from(graph.querySelectorAll('.barlayer .point path')).map(p => p.getBBox().width);
  return {title, subplots, bars: bars.length, thinBars: bars.filter(w => w < 1).length};
})
"""


#: A report to check instead of a fresh ``--tiny`` one.
GIVEN_REPORT = os.environ.get("HORDEWATCH_REPORT_HTML")


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    if GIVEN_REPORT:
        return Path(GIVEN_REPORT).resolve()
    out = tmp_path_factory.mktemp("report")
    assert main(["--tiny", "--out", str(out)]) == 0
    return out / "report.html"


@pytest.fixture(scope="module")
def rendered(report):
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: install Debian's chromium (apt-get install -y --no-install-recommends "
                    "chromium). The browser test never downloads a browser.")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        # --no-sandbox: CI runs as root, where chromium's sandbox refuses to start.
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        messages: list[str] = []
        page.on("console", lambda message: messages.append(f"{message.type}: {message.text}"))
        page.on("pageerror", lambda error: messages.append(f"uncaught: {error}"))
        page.goto(report.as_uri())
        page.wait_for_function("() => Array.from(document.querySelectorAll('.plotly-graph-div'))"
                               ".every(g => g._fullLayout && g.querySelector('.cartesianlayer'))", timeout=60_000)
        figures = page.evaluate(_COUNT_MARKS)
        text = page.inner_text("body")
        browser.close()
    return figures, messages, text


def test_the_report_has_its_five_figures(rendered):
    figures, _, _ = rendered
    titles = [figure["title"] for figure in figures]
    assert len(figures) == 5, titles
    for word in ("data stream", "Experiment 1 (Table 2", "snapshots", "Experiments 2 and 3", "Experiment 4"):
        assert any(word in title for title in titles), (word, titles)


def test_every_panel_of_every_figure_shows_its_data(rendered):
    figures, _, _ = rendered
    for figure in figures:
        assert figure["subplots"], figure["title"]
        empty = [name for name, marks in figure["subplots"].items() if marks == 0]
        assert not empty, f"{figure['title']}: panels {empty} draw nothing ({figure['subplots']})"


def test_the_histograms_bars_are_wide_enough_to_see(rendered):
    figures, _, _ = rendered
    histograms = [f for f in figures if "step sizes" in f["title"]]
    assert len(histograms) == 2
    for figure in histograms:
        assert figure["bars"] >= len(figure["subplots"]) and figure["thinBars"] == 0, figure


def test_plotly_warns_about_nothing(rendered):
    _, messages, _ = rendered
    # plotly's own warnings come as console.trace "WARN: ..." (e.g. "WARN: ignored yaxis2.matches")
    assert [m for m in messages if "WARN" in m or m.startswith(("error", "uncaught"))] == []


def test_the_page_says_it_is_a_smoke_test_and_which_normalisation(rendered):
    _, _, text = rendered
    if GIVEN_REPORT:
        assert "SMOKE TEST" not in text and "claims tested hold" in text
    else:
        assert "SMOKE TEST" in text and "claims tested hold" not in text
    assert "healthy-range" in text and "per-stream" in text
