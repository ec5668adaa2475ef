"""The reports as a reader sees them: each page opened alone in headless Chromium at 1400 px.

The intrinsics, station, jig and sonar-corners reports are made on small inputs
(`_reports.write_reports`, about 20 s); each page is copied *alone* into an empty folder (no
PNG beside it) and opened in Debian's ``chromium`` with a 1400 × 900 window. The copy gets a
measuring script appended (the report itself has none: `external_references` checks that) that
writes into the DOM, which ``--dump-dom`` returns: the page's scroll width against its width,
the visible text, and every image's decoded size. The checks:

- the page does not scroll sideways at 1400 px (a table wider than its box scrolls inside it);
- no visible ``nan`` / ``inf`` (a missing value reads "not measured — <why>");
- every ``<img>`` is a ``data:`` URI (PNG, or JPEG for the diagnostics' views of the images) that
  decodes (the page opened alone shows every figure: issue 15, acceptance 4), and nothing refers
  to a file outside the page;
- a full-page PNG screenshot is written (into a temporary folder, or into
  ``$ULSCAL_SCREENSHOT_DIR`` when set).

Without ``chromium`` the tests fail (they do not skip): ``./dev setup`` installs it.
"""

from __future__ import annotations

import html as htmllib
import json
import os
import re
import shutil
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from _reports import NOT_A_NUMBER, external_references, write_reports

WIDTH_PX, HEIGHT_PX = 1400, 900
NAMES = ("intrinsics", "station", "jig", "corners")

#: Appended to the page's copy: the measurements, as JSON in a <pre> that --dump-dom returns.
_MEASURE = """<script>
addEventListener("load", function () {
  var d = document.documentElement, text = document.body.innerText;
  var imgs = Array.prototype.map.call(document.images, function (i) {
    return {data: new RegExp("^data:image/(png|jpeg);base64,").test(i.src), w: i.naturalWidth, h: i.naturalHeight,
            right: i.getBoundingClientRect().right};
  });
  var out = document.createElement("pre");
  out.id = "ulscal-measure";
  out.textContent = JSON.stringify({scrollWidth: d.scrollWidth, clientWidth: d.clientWidth,
                                    scrollHeight: d.scrollHeight, text: text, images: imgs});
  document.body.appendChild(out);
});
</script>"""


NO_CHROMIUM = ("Debian's chromium (the headless browser these tests open the reports in) is not installed: "
               "run ./dev setup (it installs the chromium package)")


def _find_chromium() -> str | None:
    return shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None)


def _chromium() -> str:
    exe = _find_chromium()
    if exe is None:
        pytest.fail(NO_CHROMIUM)
    return exe


def _run_chromium(args: list[str], profile: Path, timeout_s: float = 120.0) -> str:
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--hide-scrollbars", f"--user-data-dir={profile}", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, f"{' '.join(cmd)}: exit {r.returncode}\n{r.stderr[-2000:]}"
    return r.stdout


def _open_alone(name: str, page: Path, work: Path, shots: Path) -> dict:
    """The page copied alone into ``work/name``, measured and photographed in Chromium."""
    alone = work / name
    alone.mkdir(parents=True)
    html = page.read_text(encoding="utf-8")
    (alone / "report.html").write_text(html, encoding="utf-8")
    (alone / "measure.html").write_text(html.replace("</body>", _MEASURE + "</body>", 1), encoding="utf-8")
    dom = _run_chromium([f"--window-size={WIDTH_PX},{HEIGHT_PX}", "--virtual-time-budget=10000", "--dump-dom",
                         (alone / "measure.html").as_uri()], work / f"{name}.profile-m")
    m = re.search(r'<pre id="ulscal-measure">(.*?)</pre>', dom, re.S)
    assert m, f"{name}: the measuring script left nothing in the DOM:\n{dom[-1500:]}"
    found = json.loads(htmllib.unescape(m.group(1)))
    height = max(HEIGHT_PX, min(int(found["scrollHeight"]), 16000))
    shot = shots / f"{name}.png"
    _run_chromium([f"--window-size={WIDTH_PX},{height}", f"--screenshot={shot}", (alone / "report.html").as_uri()],
                  work / f"{name}.profile-s")
    found["screenshot"] = shot
    return found


@pytest.fixture(scope="module")
def pages(tmp_path_factory):
    return write_reports(tmp_path_factory.mktemp("reports"))


@pytest.fixture(scope="module")
def seen(pages, tmp_path_factory):
    """What Chromium saw of each page, opened alone (two pages at a time); None without Chromium
    (each test then fails with `NO_CHROMIUM`)."""
    if _find_chromium() is None:
        return None
    work = tmp_path_factory.mktemp("browser")
    shots = Path(os.environ.get("ULSCAL_SCREENSHOT_DIR") or work / "screenshots")
    shots.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {n: pool.submit(_open_alone, n, pages[n], work, shots) for n in NAMES}
        return {n: f.result() for n, f in futures.items()}


def _seen(seen) -> dict:
    if seen is None:
        pytest.fail(NO_CHROMIUM)
    return seen


@pytest.mark.parametrize("name", NAMES)
def test_the_page_refers_to_no_file_and_has_no_script(pages, name):
    html = pages[name].read_text(encoding="utf-8")
    assert external_references(html) == [], name
    assert html.count("<img ") == (html.count('src="data:image/png;base64,')
                                   + html.count('src="data:image/jpeg;base64,')), name


@pytest.mark.parametrize("name", NAMES)
def test_fits_1400_px_shows_every_figure_and_no_nan(seen, name):
    s = _seen(seen)[name]
    assert s["clientWidth"] <= WIDTH_PX and s["scrollWidth"] <= s["clientWidth"], \
        f"{name}: the page is {s['scrollWidth']} px wide in a {s['clientWidth']} px window"
    assert s["images"], f"{name}: no figure"
    for k, img in enumerate(s["images"]):
        assert img["data"] and img["w"] > 0 and img["h"] > 0, f"{name}: image {k} does not show: {img}"
        assert img["right"] <= s["clientWidth"] + 0.5, f"{name}: image {k} runs past the window: {img}"
    bad = sorted({m.group(0) for m in NOT_A_NUMBER.finditer(s["text"])})
    assert not bad, f"{name}: the reader sees {bad}"
    assert "None" not in re.findall(r"\bNone\b", s["text"]), f"{name}: a Python None reached the page"
    png = s["screenshot"].read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_the_station_page_is_titled_and_complete_on_its_own(pages, seen):
    """Issue 15, acceptance 4: the station report opened alone shows every figure — the four
    intrinsics plots and the laser-plane residuals, and since issue 16 the intrinsics'
    projection-uncertainty map and that map with the stripes, and the diagnostics' three plots
    with a thumbnail and a full-size image of every intrinsics view — and its laser plane and
    head geometry are tables with units and σ, not JSON dumps."""
    html = pages["station"].read_text(encoding="utf-8")
    text = _seen(seen)["station"]["text"]
    assert re.search(r"<title>Station calibration — ULS100-SIM-0001</title>", html)
    n_views = json.loads((pages["station"].parent / "report.json").read_text())["sections"]["intrinsics"]["n_views_used"]
    assert n_views == 7                                              # 6 boards and the rig's home view
    assert len(seen["station"]["images"]) == 7 + 3 + 2 * n_views
    assert "<pre" not in html and '{"normal_cam"' not in html
    for label in ("Station verdict", "Laser plane", "Head geometry", "Camera intrinsics", "unit normal n, camera frame",
                  "zero offset", "gear backlash", "T_head_cam", "intrinsics verdict",
                  "3-D point uncertainty where the stripe falls", "Diagnostics", "Board poses relative to the camera",
                  "Views that most change the result (leave-one-out)"):
        assert label in text, label
    assert re.search(r"offset d \(n · p = d\), camera frame\s+[\d.]+\s+mm\s+[\d.]+\s+mm", text)


def test_the_jig_page_says_not_measured_and_why(pages, seen):
    """The 1° scan leaves some boss faces with an undetermined edge: their size along that axis
    reads "not measured — <which edge and why>", where the old page showed nan."""
    text = _seen(seen)["jig"]["text"]
    assert re.search(r"[xy] not measured — [+-][xy] edge: edge not confined", text)
    assert "not measured — see note" in text
