"""Static HTML building blocks for the reports (plain strings, ``html.escape``).

Every piece of text that comes from a store (record contents, ids, reasons,
model output) goes through ``esc`` or ``attr``: a planner's rationale that
holds ``<script>`` is shown as text, never run. Links are relative, so a
report folder opens from disk (``file://``) and can be moved as a whole.

No JavaScript is needed to read a page; the only script is a few lines that
report a video that fails to load on the browser console (so a headless
check sees it).
"""

from __future__ import annotations

import html
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any
from urllib.parse import quote

__all__ = ["esc", "attr", "href", "page", "table", "json_details", "fmt", "fmt_vec", "badge", "safe_name",
           "evidence_anchor", "CSS"]

CSS = """
body{font:14px/1.45 system-ui,-apple-system,'DejaVu Sans',sans-serif;margin:0;color:#1d2330;background:#f6f7f9}
header.top{background:#1f3a5f;color:#fff;padding:10px 24px}
header.top a{color:#cfe3ff}
main{padding:12px 24px 48px;max-width:1500px}
h1{font-size:20px;margin:4px 0}
h2{font-size:17px;margin:22px 0 8px;border-bottom:1px solid #d5d9e0;padding-bottom:3px}
h3{font-size:15px;margin:14px 0 6px}
table{border-collapse:collapse;margin:6px 0 12px;background:#fff}
th,td{border:1px solid #d5d9e0;padding:3px 7px;text-align:left;vertical-align:top;overflow-wrap:break-word}
td.wrap{overflow-wrap:anywhere;max-width:520px}
th{background:#eef1f5;font-weight:600}
td.num{text-align:right;font-variant-numeric:tabular-nums}
code,pre{font-family:'DejaVu Sans Mono',monospace;font-size:12px}
pre{background:#fff;border:1px solid #d5d9e0;padding:6px;overflow:auto;max-height:420px;white-space:pre-wrap}
.banner{background:#b3261e;color:#fff;padding:10px 24px;font-weight:600}
.banner code{color:#fff}
.note{color:#5a6372;font-size:12px}
.round{background:#fff;border:1px solid #cfd5de;border-radius:6px;margin:14px 0;padding:6px 14px}
.item{border-left:4px solid #9aa7b8;margin:8px 0;padding:2px 10px}
.item.decision{border-color:#3a6ea5}.item.execution{border-color:#7a5c99}
.item.verification{border-color:#2e7d32}.item.observation{border-color:#888}
.item.fail{background:#fff4f3}
.views img{height:180px;margin:2px 4px 2px 0;border:1px solid #ccd}
.views figure{display:inline-block;margin:0 6px 0 0}
.views figcaption{font-size:11px;color:#5a6372}
.b{display:inline-block;padding:0 6px;border-radius:3px;font-size:12px;font-weight:600;color:#fff;background:#777}
.b.ok{background:#2e7d32}.b.bad{background:#b3261e}.b.warn{background:#b26a00}.b.info{background:#3a6ea5}
a.ev{font-family:'DejaVu Sans Mono',monospace;font-size:12px}
img.plot{max-width:100%;border:1px solid #ccd;background:#fff}
details>summary{cursor:pointer;color:#3a6ea5}
"""

_VIDEO_JS = """
document.querySelectorAll('video').forEach(function (v) {
  v.addEventListener('error', function () {
    console.error('video failed to load: ' + (v.currentSrc || v.getAttribute('data-name')));
  }, true);
});
"""

_SAFE = re.compile(r"[^A-Za-z0-9_.-]")


def esc(x: Any) -> str:
    """Text content, escaped (None -> empty)."""
    return "" if x is None else html.escape(str(x), quote=False)


def attr(x: Any) -> str:
    """An attribute value, escaped with quotes."""
    return html.escape("" if x is None else str(x), quote=True)


def href(path: str) -> str:
    """A relative link target: percent-encoded (so an id with ':' is never
    read as a URL scheme) and attribute-escaped."""
    frag = ""
    if "#" in path:
        path, frag = path.split("#", 1)
        frag = "#" + quote(frag, safe="")
    return attr(quote(path, safe="/._-") + frag)


def safe_name(name: str, prefix: str = "") -> str:
    """A file name for an id (episode ids may hold ':'): [A-Za-z0-9_.-] only,
    never starting with a dot."""
    s = _SAFE.sub("_", str(name))
    return prefix + (s if not s.startswith(".") else "_" + s)


def evidence_anchor(record_id: str) -> str:
    return attr(record_id)


def fmt(x: Any, digits: int = 4) -> str:
    """A number compactly (None / NaN -> '-'); other values as text."""
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        if not math.isfinite(x):
            return "-"
        return f"{x:.{digits}g}"
    return str(x)


def fmt_vec(v: Any, digits: int = 4) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(fmt_vec(x, digits) for x in v) + "]"
    return fmt(v, digits)


def badge(text: Any, tone: str = "") -> str:
    return f'<span class="b {attr(tone)}">{esc(text)}</span>'


def table(header: Sequence[str], rows: Iterable[Sequence[str]], *, cls: str = "", tid: str = "",
          raw: bool = True) -> str:
    """A table; ``rows`` hold ready HTML (``raw``) or text to escape.
    A cell may be ``(html, {"class": ..., "data-x": ...})``."""
    out = [f'<table{f" id={chr(34)}{attr(tid)}{chr(34)}" if tid else ""}'
           f'{f" class={chr(34)}{attr(cls)}{chr(34)}" if cls else ""}>',
           "<thead><tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr></thead><tbody>"]
    for row in rows:
        cells = []
        for c in row:
            attrs = ""
            if isinstance(c, tuple):
                c, a = c
                attrs = "".join(f' {k}="{attr(v)}"' for k, v in a.items())
            cells.append(f"<td{attrs}>{c if raw else esc(c)}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def json_details(obj: Any, summary: str = "record JSON", max_chars: int = 20000, open_: bool = False) -> str:
    """A collapsible, escaped, pretty JSON block (cut at ``max_chars``)."""
    try:
        text = json.dumps(obj, indent=1, sort_keys=True, allow_nan=True, default=str)
    except (TypeError, ValueError):
        text = repr(obj)
    cut = ""
    if len(text) > max_chars:
        cut = f"\n... ({len(text) - max_chars} more characters; the whole record: knowbody evidence show STORE ID)"
        text = text[:max_chars]
    return (f"<details{' open' if open_ else ''}><summary>{esc(summary)}</summary>"
            f"<pre>{esc(text + cut)}</pre></details>")


def page(title: str, body: str, *, nav: Mapping[str, str] | None = None, banner: str | None = None,
         video_js: bool = False) -> str:
    """A whole HTML document (UTF-8, inline CSS, optional warning banner)."""
    links = " · ".join(f'<a href="{href(u)}">{esc(t)}</a>' for t, u in (nav or {}).items())
    ban = f'<div class="banner" id="verify-banner" role="alert">{banner}</div>' if banner else ""
    js = f"<script>{_VIDEO_JS}</script>" if video_js else ""
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<link rel=\"icon\" href=\"data:,\">"
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body>"
            f"<header class=\"top\"><h1>{esc(title)}</h1>{links}</header>{ban}<main>{body}</main>{js}"
            f"</body></html>\n")
