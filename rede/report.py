"""A self-contained HTML report page: sections of text, tables and figures, written atomically.

Pure string builders (:func:`table`, :func:`figure`, :func:`gallery`, :func:`section`) and one
writer (:func:`write_page`); images are referenced by paths relative to the page, so a report
folder can be moved or zipped as a whole.  :func:`local_references` lists the files a page
refers to (``src=`` / ``href=`` that are not URLs), to check that a folder is complete.

    html = section("Accuracy", table(["object", "AUC"], [["can", "81.2"]]) +
                   figure("plots/accuracy.png", "ADD-S accuracy against the threshold"))
    write_page(folder / "report.html", "Demo", [html])
"""
from __future__ import annotations

import html as _html
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222;
       padding: 0 1em; }
h1 { margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: 0.2em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f2f2f2; } td:first-child, th:first-child { text-align: left; }
tr.summary td { font-weight: bold; background: #fafafa; }
figure { display: inline-block; margin: 0.5em 1em 0.5em 0; vertical-align: top; }
figcaption { font-size: 0.85em; color: #555; max-width: 640px; }
img { max-width: 100%; border: 1px solid #ddd; }
pre { background: #f7f7f7; padding: 0.6em; overflow-x: auto; font-size: 0.85em; }
.note { color: #555; font-size: 0.9em; }
"""


def esc(value) -> str:
    """HTML-escaped text of any value."""
    return _html.escape(str(value), quote=True)


def cell(value, digits: int = 2) -> str:
    """A table cell's text: floats with ``digits`` decimals, None as '-'."""
    if value is None:
        return "-"
    if isinstance(value, float):
        return "-" if value != value else f"{value:.{digits}f}"
    return str(value)


def table(header: Sequence[str], rows: Iterable[Sequence], summary_rows: Iterable[Sequence] = (),
          digits: int = 2) -> str:
    """An HTML table: ``header`` (C,) labels, ``rows`` of C values, then ``summary_rows`` in
    bold; floats with ``digits`` decimals."""
    out = ["<table>", "<tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr>"]
    for cls, group in (("", rows), (' class="summary"', summary_rows)):
        for row in group:
            out.append(f"<tr{cls}>" + "".join(f"<td>{esc(cell(v, digits))}</td>" for v in row)
                       + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def figure(src: str, caption: str = "", width: int | None = None) -> str:
    """An image (``src`` relative to the page) with a caption."""
    w = f' width="{int(width)}"' if width else ""
    cap = f"<figcaption>{esc(caption)}</figcaption>" if caption else ""
    return f'<figure><img src="{esc(src)}" alt="{esc(caption or src)}"{w}>{cap}</figure>'


def gallery(items: Iterable[tuple[str, str]], width: int | None = None) -> str:
    """Figures side by side: ``items`` of (src, caption)."""
    return "<div>" + "".join(figure(s, c, width) for s, c in items) + "</div>"


def paragraph(text: str, note: bool = False, html_tail: str = "") -> str:
    """A paragraph of escaped ``text`` followed by ``html_tail`` (HTML, e.g. links); ``note``:
    in small grey type."""
    cls = ' class="note"' if note else ""
    return f"<p{cls}>{esc(text)}{html_tail}</p>"


def preformatted(text: str) -> str:
    return f"<pre>{esc(text)}</pre>"


def link(href: str, text: str | None = None) -> str:
    return f'<a href="{esc(href)}">{esc(text or href)}</a>'


def section(title: str, body: str) -> str:
    return f"<section><h2>{esc(title)}</h2>\n{body}\n</section>"


def page(title: str, sections: Iterable[str], subtitle: str = "") -> str:
    """The whole HTML document."""
    sub = f'<p class="note">{esc(subtitle)}</p>' if subtitle else ""
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(title)}</title><style>{_STYLE}</style></head>\n<body>\n"
            f"<h1>{esc(title)}</h1>{sub}\n" + "\n".join(sections) + "\n</body></html>\n")


def write_page(path: str | Path, title: str, sections: Iterable[str], subtitle: str = "") -> Path:
    """Write :func:`page` to ``path`` atomically -> path."""
    from rede.core.bop import atomic_write_bytes

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, page(title, sections, subtitle).encode("utf-8"))
    return path


_REF = re.compile(r"""(?:src|href)\s*=\s*"([^"]*)\"""")


def local_references(html_text: str) -> list[str]:
    """The relative file paths an HTML text refers to (``src`` / ``href``; URLs, anchors and
    ``data:`` URIs left out), unescaped, in order of appearance, without repeats."""
    out: list[str] = []
    for ref in _REF.findall(html_text):
        ref = _html.unescape(ref)
        if not ref or ref.startswith(("#", "data:", "mailto:")) or re.match(r"^[a-z]+://", ref):
            continue
        if ref not in out:
            out.append(ref)
    return out
