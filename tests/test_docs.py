"""The built documentation, as a reader's browser shows it (headless Chromium)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    missing = "headless Chromium is not installed (Debian: apt-get install chromium)"
    if os.environ.get("TRGPPO_REQUIRE_CHROMIUM"):  # .ci/run installs it: a skip is a failure
        pytest.fail(missing + "; TRGPPO_REQUIRE_CHROMIUM is set")
    pytest.skip(missing)


# appended to a built page: after load, every image's source, natural and rendered width
_IMAGE_PROBE = """<script>window.addEventListener("load", () => {
  const out = [...document.images].map(i =>
    [i.getAttribute("src"), i.naturalWidth, i.getBoundingClientRect().width]);
  const pre = document.createElement("pre");
  pre.id = "image-probe";
  pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});</script>"""


def _image_widths(chromium: str, page: Path, width: int = 1280) -> list:
    """``[src, natural width, rendered width]`` of each image of ``page`` in a window
    ``width`` pixels wide, as Chromium lays it out."""
    probe = page.with_name(page.stem + "-probe.html")
    probe.write_text(page.read_text().replace("</body>", _IMAGE_PROBE + "</body>"))
    result = subprocess.run(
        [chromium, "--headless=new", "--no-sandbox", "--disable-gpu",
         f"--window-size={width},1000", "--virtual-time-budget=20000", "--dump-dom",
         probe.as_uri()],
        capture_output=True, text=True, timeout=180, check=True,
    )  # fmt: skip
    found = re.search(r'<pre id="image-probe">(.*?)</pre>', result.stdout, re.S)
    assert found, "the image probe did not run"
    return json.loads(found.group(1).replace("&quot;", '"'))


def _rendered(chromium: str, page: Path) -> str:
    """The page's DOM after its scripts ran (MathJax typesets on load)."""
    result = subprocess.run(
        [chromium, "--headless=new", "--no-sandbox", "--disable-gpu",
         "--virtual-time-budget=20000", "--dump-dom", page.as_uri()],
        capture_output=True, text=True, timeout=180, check=True,
    )  # fmt: skip
    return result.stdout


@pytest.mark.slow
def test_the_docs_render_their_math_offline_and_list_the_api(tmp_path):
    chromium = _chromium()
    from sphinx.cmd.build import build_main

    out = tmp_path / "html"
    assert build_main(["-W", "--keep-going", "-q", "-b", "html", str(DOCS), str(out)]) == 0
    # the results' Markdown parsed: HTML tables, no Markdown table rows left as text, and
    # the stylesheet that lets a wide table scroll in its box
    results = (out / "results.html").read_text()
    assert results.count("<table") >= 2 and "|---|" not in results
    assert "_static/tables.css" in results
    # every figure of the results drawn at least at half its natural width in a 1280-px
    # window (the bandit maps' labels are 8 points at 110 dpi: readable from half size)
    images = _image_widths(chromium, out / "results.html")
    assert len(images) >= 6, images
    for src, natural, rendered in images:
        assert natural > 0, f"{src} did not load"
        assert rendered >= natural / 2, (src, natural, rendered)
    math_page = (out / "math.html").read_text()
    # typeset from the site's own copy of MathJax, no network
    assert re.search(r'src="_static/mathjax/[^"]+\.js"', math_page)
    assert "cdn.jsdelivr" not in math_page and "https://cdn" not in math_page
    formulas = math_page.count('class="math notranslate')
    dom = _rendered(chromium, out / "math.html")
    rendered = dom.count("<mjx-container")
    assert formulas >= 10 and rendered >= formulas, (formulas, rendered)
    assert "<mjx-merror" not in dom  # a formula MathJax could not parse
    api = _rendered(chromium, out / "api.html")
    assert api.count("<mjx-container") > 0
    names = ("TRGClipPPOLoss", "KLToClip", "gaussian_log_bounds", "discrete_log_bounds",
             "truncate_log_bounds", "gaussian_delta_from_epsilon",
             "discrete_delta_from_epsilon", "resolve_delta", "trgppo_log_bounds")  # fmt: skip
    for name in names:
        # each documented under its signature: its name as the entry's title
        assert f'<span class="pre">{name}</span></span><span class="sig-paren">' in api, name
