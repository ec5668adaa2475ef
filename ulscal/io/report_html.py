"""The one builder of ulscal's HTML reports: a jinja2 page template, tables, figures, numbers.

The intrinsics and station reports (`ulscal.calib.report`, `ulscal.calib.station`), the jig
report (`ulscal.metrology.report`) and the sonar corners page (`ulscal.msis.corners_report`)
build their pages from these pieces, so every report looks alike and obeys the same rules:

- **self-contained**: every figure is embedded as a ``data:image/png;base64`` URI (`figure`;
  photographs as ``data:image/jpeg``, `thumbnails` linking to full-size figures of the same
  page), the CSS is inline and there is no script: a page mailed alone shows everything;
- **fits a laptop screen**: the body is at most 80 em wide, images scale down to it, and a
  table wider than its box scrolls inside the box instead of widening the page;
- **numbers with units and σ**: `num` formats a value, its 1-σ and unit alike everywhere;
- **no ``nan`` shown to a reader**: `num` turns NaN, ±inf (and ``None`` given a reason) into
  ``"not measured — <reason>"`` (`not_measured`); ``None`` without a reason, "not
  applicable", is a dash.

The templates (``ulscal/io/templates/*.j2``) are package data; ``page`` renders
``report_page.html.j2`` and the block helpers call the macros of ``report_blocks.html.j2``.
Strings are escaped by the template; pass `markupsafe.Markup` for cells that hold HTML.
"""

from __future__ import annotations

import base64
import io
import math
from collections.abc import Iterable, Sequence
from functools import lru_cache
from typing import Any

import numpy as np
from markupsafe import Markup, escape

__all__ = ["Markup", "escape", "DASH", "NBSP", "NOT_MEASURED", "is_missing", "not_measured", "num", "vec", "table",
           "kv_table", "matrix_table", "figure", "thumbnails", "data_uri", "png_bytes", "page", "TEMPLATE_FILES"]

#: What a cell shows for "not applicable" (no tolerance on an untoleranced feature, …).
DASH = "—"
#: What a cell shows for a quantity that has no value (NaN, ±inf, or None with a reason).
NOT_MEASURED = "not measured"
#: The templates, in ``ulscal/io/templates/`` (shipped as package data).
TEMPLATE_FILES = ("report_page.html.j2", "report_blocks.html.j2", "report.css")


def is_missing(x: Any) -> bool:
    """True for ``None`` and a non-finite real number (NaN, ±inf); False for anything else (text too)."""
    if x is None:
        return True
    if isinstance(x, (bool, np.bool_, str)):
        return False
    try:
        return not math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def not_measured(why: str | None = None) -> str:
    """``"not measured — <why>"`` (``"not measured"`` without a reason)."""
    why = (why or "").strip()
    return f"{NOT_MEASURED} — {why}" if why else NOT_MEASURED


def _number(x: Any, digits: int, decimals: int | None) -> str:
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    x = float(x)
    if decimals is not None:
        text = f"{x:.{decimals}f}"
        return text[1:] if text.startswith("-") and float(text) == 0.0 else text       # no "-0.000"
    if x == 0.0:
        return "0"
    text = f"{x:.{digits}g}"
    if abs(x) >= 1e4 or abs(x) < 1e-3 or "e" in text:   # "e": rounded up to 1e4 (9999.7 at 4 digits)
        return f"{x:.{max(digits - 1, 0)}e}"
    return text


_NO_SIGMA = object()
#: Between a number, its ± σ and its unit: a value never wraps inside.
NBSP = "\u00a0"


def num(x: Any, digits: int = 4, *, decimals: int | None = None, unit: str = "", sigma: Any = _NO_SIGMA,
        sigma_digits: int = 2, why: str | None = None) -> str:
    """A number as a reader sees it: ``"12.35 ± 0.02 mm"``.

    Parameters
    ----------
    x : int, float, bool, numpy scalar, str or None
        Integers print as they are, booleans as yes/no, reals to ``digits`` significant digits
        (scientific notation outside 1e-3 ≤ |x| < 1e4) or, with ``decimals``, to that many
        fixed decimals; a string as it is (a serial number ``"0123"`` stays text).
    unit : str
        Appended after a space (and after the σ).
    sigma : float or None, optional
        The 1-σ of ``x``, printed as ``± σ`` (to ``decimals`` fixed decimals, else
        ``sigma_digits`` significant digits); a missing σ prints as ``(σ not measured)``.
        Number, σ and unit are joined by no-break spaces: a value never wraps.
    why : str, optional
        Why ``x`` may have no value. NaN and ±inf always give `not_measured` (with ``why``, or
        "no finite value"); ``None`` gives ``not_measured(why)`` when ``why`` is given and the
        dash of "not applicable" otherwise. Never the text ``nan`` or ``inf``.
    """
    if x is None:
        return DASH if why is None else not_measured(why)
    if isinstance(x, str):
        return _joined(x, unit)
    if is_missing(x):
        return not_measured(why or "no finite value")
    try:
        text = _number(x, digits, decimals)
    except (TypeError, ValueError):
        return str(x)
    if sigma is not _NO_SIGMA:
        if is_missing(sigma):
            return _joined(text, unit) + " (σ not measured)"
        text += f"{NBSP}±{NBSP}" + _number(float(sigma), sigma_digits, decimals)
    return _joined(text, unit)


def _joined(text: str, unit: str) -> str:
    return f"{text}{NBSP}{unit}" if unit else text


def vec(xs: Iterable[Any] | None, digits: int = 4, *, decimals: int | None = None, unit: str = "",
        why: str | None = None) -> str:
    """A vector ``"(x, y, z) unit"`` (that does not wrap); `not_measured` if it or any of its
    components has no value."""
    if xs is None:
        return DASH if why is None else not_measured(why)
    xs = list(xs)
    if any(is_missing(v) for v in xs):
        return not_measured(why or "no finite value")
    return _joined(f"({f',{NBSP}'.join(num(v, digits, decimals=decimals) for v in xs)})", unit)


@lru_cache(maxsize=1)
def _env():
    import jinja2

    return jinja2.Environment(loader=jinja2.PackageLoader("ulscal.io", "templates"),
                              autoescape=jinja2.select_autoescape(default=True, default_for_string=True),
                              undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True,
                              keep_trailing_newline=True)


def _blocks():
    return _env().get_template("report_blocks.html.j2").module


def table(header: Sequence[Any] | None, rows: Iterable[Sequence[Any]], *, align: str = "", cls: str = "",
          caption: str = "") -> Markup:
    """A table in a box that scrolls sideways when it is wider than the page.

    ``align`` gives each column's alignment, one letter a column (``l`` left, ``r`` right,
    ``w`` left and at least 15 em wide: long text such as reasons); columns past
    its end are right-aligned but for the first one (left): labels left, numbers right. Cells
    are text (escaped) or `Markup`.
    """
    rows = [list(r) for r in rows]
    ncol = max([len(header or ())] + [len(r) for r in rows] + [1])
    al = [align[k] if k < len(align) else ("l" if k == 0 else "r") for k in range(ncol)]
    return _blocks().table(list(header or ()), rows, al, cls, caption)


def kv_table(rows: Iterable[Sequence[Any]], *, cls: str = "kv", caption: str = "") -> Markup:
    """A two-column table of labels and values (no header row), both left-aligned."""
    return table(None, rows, align="ll", cls=cls, caption=caption)


def matrix_table(M: Any, *, decimals: int = 6, note: str = "") -> Markup:
    """A matrix (e.g. a 4 × 4 transform) as a table of numbers without a header, ``note`` (what
    its parts are, their units) in a line above it."""
    rows = [[num(v, decimals=decimals) for v in row] for row in M]
    above = Markup('<p class="small">{}</p>').format(note) if note else Markup("")
    return above + table(None, rows, align="r" * (len(rows[0]) if rows else 1), cls="matrix")


def data_uri(data: bytes, mime: str = "image/png") -> str:
    """``data:<mime>;base64,…`` of ``data`` (an embedded image)."""
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def figure(png: bytes, caption: str, *, file: str = "", alt: str | None = None, mime: str = "image/png",
           id: str = "") -> Markup:
    """A ``<figure>`` with ``png`` embedded (a data: URI) and its caption; ``file`` names the
    PNG written beside the page (shown in the caption, not linked). ``mime`` is the image's
    type (``"image/jpeg"`` for a photograph); ``id`` makes the figure a link target."""
    return _blocks().figure(data_uri(png, mime), caption, file, caption if alt is None else alt, id)


def thumbnails(items: Iterable[tuple[str, bytes, str]], *, mime: str = "image/jpeg", id: str = "") -> Markup:
    """A wrapping grid of small embedded images, each a link to an element of the page.

    Parameters
    ----------
    items : iterable of (target_id, image_bytes, label)
        Each thumbnail links to ``#target_id`` (e.g. a `figure` with that ``id`` further down,
        the full-size image: "click for full size" without a script) and shows ``label`` under it.
    mime : str
        The images' type.
    id : str
        The grid's own id (a link back to it).
    """
    rows = [{"target": t, "src": data_uri(b, mime), "alt": label, "label": label} for t, b, label in items]
    return _blocks().thumbnails(rows, id)


def png_bytes(fig, dpi: int = 110, **savefig) -> bytes:
    """A matplotlib figure as PNG bytes (``bbox_inches="tight"`` unless given); the figure is closed."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    savefig.setdefault("bbox_inches", "tight")
    fig.savefig(buf, format="png", dpi=dpi, **savefig)
    plt.close(fig)
    return buf.getvalue()


def page(title: str, sections: Iterable[tuple[str, str, Any]], *, heading: Any = None,
         intro: Iterable[Any] = (), header_table: Any = "", toc: bool = True, footer: Any = "") -> str:
    """The whole HTML page of a report.

    Parameters
    ----------
    title : str
        The browser title (``<title>``) and, without ``heading``, the ``<h1>``.
    sections : iterable of (id, title, body)
        Each becomes ``<section id=…><h2>title</h2>body</section>``; ``body`` is `Markup`
        (tables, figures, paragraphs) or text.
    heading : str or Markup, optional
        The ``<h1>`` when it differs from ``title`` (e.g. with a coloured verdict).
    intro : iterable of str or Markup
        Paragraphs under the heading.
    header_table : Markup
        A table under the intro (what the report is of: device, files, verdict).
    toc : bool
        A list of links to the sections (when there are two or more).
    footer : str or Markup
        A last paragraph.
    """
    secs = [{"id": i, "title": t, "body": b} for i, t, b in sections]
    return _env().get_template("report_page.html.j2").render(
        title=title, heading=title if heading is None else heading, intro=list(intro), header_table=header_table,
        sections=secs, toc=toc and len(secs) > 1, footer=footer)
