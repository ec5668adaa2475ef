"""The report builder without a browser: numbers never read ``nan``, pages refer to no file.

`ulscal.io.report_html` formats every number of every report; these tests hold it to "no
``nan`` / ``inf`` shown to a reader" over arbitrary floats, and check that the pages made with
it (intrinsics report, sonar corners page, the jig report's boss rows) are self-contained.
tests/test_reports_browser.py opens the full reports in Chromium.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from _reports import NOT_A_NUMBER, corners_doc, external_references, intrinsics_result
from ulscal.io.report_html import DASH, Markup, figure, kv_table, not_measured, num, page, table, vec

floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.none(), st.integers(-10**12, 10**12),
                   st.sampled_from([np.float32("nan"), np.float64("-inf"), np.int64(7), True]))


@settings(max_examples=400, deadline=None)
@given(x=floats, sigma=floats, digits=st.integers(1, 10), decimals=st.one_of(st.none(), st.integers(0, 8)),
       unit=st.sampled_from(["", "mm", "px", "°"]), why=st.one_of(st.none(), st.just("face not seen")))
def test_num_never_reads_nan_or_inf(x, sigma, digits, decimals, unit, why):
    for text in (num(x, digits, decimals=decimals, unit=unit, why=why),
                 num(x, digits, decimals=decimals, unit=unit, sigma=sigma, why=why),
                 vec([x, sigma], digits, decimals=decimals, unit=unit, why=why)):
        assert isinstance(text, str) and not NOT_A_NUMBER.search(text), text
        assert "None" not in text
        if x is not None and not isinstance(x, bool) and not math.isfinite(float(x)):
            assert text.startswith("not measured")


def test_missing_values_say_not_measured_and_why():
    assert num(float("nan"), why="face not seen") == "not measured — face not seen"
    assert num(float("inf")) == "not measured — no finite value"
    assert num(None) == DASH                                   # not applicable
    assert num(None, why="too few points") == not_measured("too few points") == "not measured — too few points"
    assert num(1.5, decimals=2, unit="mm", sigma=float("nan")) == "1.50\u00a0mm (σ not measured)"
    assert vec([1.0, float("nan"), 2.0], why="edge not confined") == "not measured — edge not confined"


def test_numbers_units_and_sigma():
    assert num(12.3456, decimals=2, unit="mm", sigma=0.0234) == "12.35\u00a0±\u00a00.02\u00a0mm"
    assert num(419.93703, 8) == "419.93703" and num(6.39e-5, 4) == "6.390e-05" and num(0.0) == "0"
    assert num(np.int64(54)) == "54" and num(True) == "yes"
    assert num(-0.0001, decimals=3) == "0.000"                 # no "-0.000"
    assert num("0123") == "0123"                               # a serial number stays text
    assert vec([0.285, -0.00004, 0.0], decimals=3, unit="mm") == "(0.285,\u00a00.000,\u00a00.000)\u00a0mm"


def test_blocks_escape_text_and_keep_markup():
    t = table(("a<b", "v"), [("<script>", Markup("<b>1</b>"))])
    assert "&lt;script&gt;" in t and "<b>1</b>" in t and "a&lt;b" in t
    assert '<td class="l">' in t and '<td class="r">' in t
    html = page("T & co", [("s1", "One", kv_table([("k", "v")])),
                           ("s2", "Two", figure(b"\x89PNG", "cap", file="f.png"))])
    assert "<title>T &amp; co</title>" in html and 'href="#s1"' in html
    assert 'src="data:image/png;base64,iVBORw=="' in html and "(f.png)" in html
    assert external_references(html) == []


def test_the_self_containment_check_catches_references():
    assert external_references('<img src="plot.png"><a href="report.json">x</a>') == ["plot.png", "report.json"]
    assert external_references('<link rel="stylesheet" href="x.css">')[-1] == "<link>"
    assert external_references("<style>body { background: url(bg.png) }</style>") == ["url(bg.png)"]
    assert external_references('<script>1</script><a href="#top">top</a>') == ["<script>"]


def test_the_intrinsics_report_is_self_contained(tmp_path):
    from ulscal.calib.report import write_intrinsics_report

    html_path, _ = write_intrinsics_report(tmp_path, intrinsics_result(n_views=6), meta={"serial_number": "0123"},
                                           detection_rejected={"b.png": "no corners"})
    html = html_path.read_text(encoding="utf-8")
    assert external_references(html) == []
    assert html.count('src="data:image/png;base64,') == 8          # 4 plots + the projection-uncertainty map
    #                                                                   + 3 diagnostics (poses, regions, leave-one-out)
    assert html.count('src="data:image/jpeg;base64,') == 2 * 6      # per view: its thumbnail and full-size image
    assert html.count("<img ") == 8 + 12
    assert "0123" in html and not NOT_A_NUMBER.search(html.split("</style>", 1)[1])


def test_the_corners_page_embeds_its_image(tmp_path):
    from _reports import write_corners_page

    html = write_corners_page(tmp_path).read_text(encoding="utf-8")
    assert external_references(html) == [] and html.count('src="data:image/png;base64,') == 1
    assert "<table>" in html and "not measured — no covariance" in html and "not measured — no finite value" in html
    assert corners_doc()["recording"] in html


def test_a_boss_face_with_an_undetermined_edge_reads_not_measured():
    """The jig report printed ``nan × 30.14`` when one x edge of a boss face was not confined;
    the size along x now reads "not measured" with the edge and its reason."""
    from ulscal.metrology.report import _boss_rows

    edge = {"offset_mm": 0.1, "sigma_mm": 0.08, "n_points": 50, "n_wall_points": 25, "ok": True, "message": ""}
    loose = {**edge, "offset_mm": 2.7, "sigma_mm": 2.8, "n_wall_points": 0, "ok": False,
             "message": "edge not confined (σ 2.83 mm, 0% of the posterior at the window's ends)"}
    boss = {"ok": True, "message": "", "centre_minus_nominal_mm": [0.003, -0.074, -0.116],
            "centre_sigma_jig_mm": [0.07, 0.07, 0.09], "face_rms_mm": 0.58, "n_face_points": 80,
            "width_mm": {"y": 30.14, "sigma_y": 0.35}, "edges": {"+x": edge, "-x": loose, "+y": edge, "-y": edge}}
    failed = {"ok": False, "message": "face plane: too few points", "edges": {}}
    doc = {"features": [{"name": "L_near_H1", "details": {"bosses": {"b1": boss, "b2": failed}}}]}
    (r1, r2) = _boss_rows(doc)
    face = str(r1[5])
    assert "x not measured — -x edge: edge not confined (σ 2.83 mm" in face and "y 30.14\u00a0±\u00a00.35" in face
    assert "-x\u00a0not\u00a0determined" in str(r1[4])
    assert r2[-1] == "not measured — face plane: too few points"
    assert not any(NOT_A_NUMBER.search(str(c)) for c in r1 + r2)


def test_a_number_that_rounds_up_to_ten_thousand_keeps_its_digits():
    from ulscal.io.report_html import num

    assert num(9999.7) == "1.000e+04" and num(9999.7, unit="px") == "1.000e+04\u00a0px"
    assert num(9999.4) == "9999" and num(12345.0) == "1.234e+04" and num(0.5) == "0.5"
