"""The run report, the episode videos and the body page (``knowbody_jax.report``).

One ``knowbody run --quick --tasks duck_box`` store (two episodes: the
KnowBody and the native scripted planner) is made once per module; its report
is then checked:

- in headless Chromium (Debian's ``chromium``; skipped with the reason when
  the binary is absent): the index and an episode page load with no console
  message (the pages log only on failure: a video that cannot load), and the
  DOM's summary table holds the successes / attempts summary.json recorded;
- every <img>, <video>/<source> and <a href> target of every page exists on
  disk, and every #fragment names an id on its target page;
- an episode video has one frame per observation record with views, of the
  tiled size (OpenCV reads it back);
- ``knowbody body show`` on a declared-hardware B0 store writes its PNGs and
  page; an unknown body id is refused with the published ids;
- a store with a tampered record gets the warning banner naming it; a record
  of a kind the report does not know is shown generically; errors say what
  to pass.
"""

from __future__ import annotations

import json
import re
import shutil
import sqlite3
import subprocess
import sys
from collections import Counter
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import numpy as np
import pytest

from knowbody_jax.report import html as H
from knowbody_jax.report.run_report import main as report_main, wilson_interval, write_report
from knowbody_jax.report.body_report import main as body_main
from knowbody_jax.report.video import expected_frames

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "run"
    proc = subprocess.run([sys.executable, "-m", "knowbody_jax.cli", "run", "--quick", "--tasks", "duck_box",
                           "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def report(run_dir) -> Path:
    idx = write_report(run_dir)
    assert idx == run_dir / "report" / "index.html"
    return idx


class _Page(HTMLParser):
    """Links, ids and table cells of one page."""

    def __init__(self):
        super().__init__()
        self.links: list[tuple[str, str]] = []
        self.ids: set[str] = set()
        self.tables: dict[str, list[list[dict]]] = {}
        self._table: str | None = None
        self._cell: dict | None = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.add(a["id"])
        for key in ("src", "href"):
            if key in a and tag in ("img", "video", "source", "a", "link", "script"):
                self.links.append((tag, a[key]))
        if tag == "table":
            self._table = a.get("id", "")
            self.tables.setdefault(self._table, [])
        elif tag == "tr" and self._table is not None:
            self.tables[self._table].append([])
        elif tag == "td" and self._table is not None:
            self._cell = dict(a) | {"text": ""}
            self.tables[self._table][-1].append(self._cell)

    def handle_endtag(self, tag):
        if tag == "td":
            self._cell = None
        elif tag == "table":
            self._table = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell["text"] += data


def _parse(path: Path) -> _Page:
    p = _Page()
    p.feed(path.read_text())
    return p


def _chromium(url: str, *extra: str) -> tuple[str, list[str]]:
    """(DOM after load, console lines) of a page in headless Chromium."""
    proc = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr",
                           "--v=0", "--virtual-time-budget=4000", "--dump-dom", *extra, url],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    console = [ln for ln in proc.stderr.splitlines() if ":CONSOLE" in ln]
    return proc.stdout, console


def _summary_cells(page: _Page) -> dict[tuple[str, str], tuple[int, int]]:
    rows = page.tables.get("summary-table") or []
    out = {}
    for row in rows:
        cols = {c.get("data-col"): c for c in row}
        if "successes" in cols:
            out[(cols["planner"]["text"].strip(), cols["task"]["text"].strip())] = (
                int(cols["successes"]["data-successes"]), int(cols["successes"]["data-attempts"]))
    return out


# ---------------------------------------------------------------- tests
def test_wilson_interval_and_escaping():
    lo, hi = wilson_interval(0, 1)
    assert lo == 0.0 and hi == pytest.approx(1.959964**2 / (1 + 1.959964**2), rel=1e-6)
    lo, hi = wilson_interval(1, 1)
    assert lo == pytest.approx(1 - 0.793458, abs=1e-5) and hi == 1.0
    assert wilson_interval(0, 0) is None
    assert H.esc("<script>alert(1)</script>") == "&lt;script&gt;alert(1)&lt;/script&gt;"
    assert H.href("episodes/ep-a:b.html#ev_1") == "episodes/ep-a%3Ab.html#ev_1"  # never a URL scheme
    assert H.safe_name("task.kb:1") == "task.kb_1" and not H.safe_name("..x").startswith(".")


def test_summary_table_matches_summary_json(run_dir, report):
    summary = json.loads((run_dir / "summary.json").read_text())["summary"]
    cells = _summary_cells(_parse(report))
    want = {(pl, task): (d["successes"], d["attempts"]) for pl, per in summary.items() for task, d in per.items()}
    assert want and {k: v for k, v in cells.items() if k[1] != "all"} == want
    assert set(summary) == {"knowbody", "native"}


def test_episode_page_shows_each_round(run_dir, report):
    """Decisions with their segments and tool calls, every execution with
    its verdict (a rejected one names its first failed gate), every review,
    each under its evidence id."""
    from knowbody_jax.store import EvidenceStore

    meta = json.loads((report.parent / "REPORT.json").read_text())
    with EvidenceStore.open(run_dir / "store" / "evidence.sqlite", readonly=True, verify=False) as ev:
        recs = ev.find()
    seen = Counter()
    for r in recs:
        if r.episode_id is None or r.kind not in ("decision", "execution", "verification", "observation"):
            continue
        page = (report.parent / meta["episodes"][r.episode_id]).read_text()
        start = page.index(f'id="{r.record_id}"')
        item = page[start: page.find('<div class="item', start + 1)]
        if r.kind == "execution":
            assert f"<td>{r.content['status']}</td>" in item
            if r.content["status"] == "rejected":
                assert re.search(rf"first failed gate</td><td>{r.content['stage']}<", item), item[:2000]
                seen["rejected"] += 1
        elif r.kind == "decision" and r.content.get("status") == "valid":
            d = r.content["decision"]
            assert H.esc(d["rationale"]) in item
            for tc in r.content.get("tool_calls") or []:
                assert f"<td>{tc['name']}</td>" in item
            for seg in (d.get("plan") or {}).get("segments") or []:
                assert H.esc(seg["expected_effect"]) in item
        elif r.kind == "verification":
            assert r.content["verdict"] in item and H.esc(r.content["reason"]) in item
            for o in r.content.get("objections") or []:
                assert H.esc(o["text"]) in item
        elif r.kind == "observation":
            assert item.count("<img ") == sum(k.endswith("_rgb") for k in r.blobs)
        seen[r.kind] += 1
    # the quick duck episode may execute every plan (no rejection); a rejected execution, when present, is
    # checked above for its first failed gate
    assert seen["execution"] >= 1 and seen["verification"] >= 2 and seen["decision"] >= 4, seen


def test_every_link_resolves(report):
    root = report.parent
    pages = [report, root / "evidence.html", root / "body" / "index.html", *sorted((root / "episodes").glob("*.html"))]
    assert len(pages) >= 5
    parsed = {p.resolve(): _parse(p) for p in pages}
    n_links = n_frag = 0
    kinds = set()
    for page, doc in parsed.items():
        for tag, url in doc.links:
            parts = urlsplit(url)
            if parts.scheme in ("data", "http", "https"):
                continue
            assert parts.scheme == "", f"{page.name}: {url}"
            target = page if not parts.path else (page.parent / unquote(parts.path)).resolve()
            assert target.is_file(), f"{page.name}: <{tag}> {url} -> {target} missing"
            kinds.add(tag)
            n_links += 1
            if parts.fragment:
                tdoc = parsed.get(target) or _parse(target)
                assert unquote(parts.fragment) in tdoc.ids, f"{page.name}: {url}: no id {parts.fragment}"
                n_frag += 1
    assert {"img", "a", "source"} <= kinds and n_frag > 20, (kinds, n_frag)


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary (Debian package `chromium`; .ci/run installs it)")
def test_report_renders_in_chromium(run_dir, report):
    dom, console = _chromium(report.as_uri())
    assert not console, console
    cells = _summary_cells(_parse_text(dom))
    summary = json.loads((run_dir / "summary.json").read_text())["summary"]
    assert cells[("knowbody", "duck_box")] == (summary["knowbody"]["duck_box"]["successes"], 1)
    assert cells[("native", "duck_box")] == (summary["native"]["duck_box"]["successes"], 1)
    shot = report.parent / "screenshot.png"
    proc = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                           "--window-size=1200,1400", f"--screenshot={shot}", report.as_uri()],
                          capture_output=True, text=True, timeout=180)
    import cv2

    img = cv2.imread(str(shot))
    assert proc.returncode == 0 and img is not None and img.shape[:2] == (1400, 1200) and img.std() > 10
    shot.unlink()
    ep = next((report.parent / "episodes").glob("ep-duck_box.knowbody*.html"))
    dom, console = _chromium(ep.as_uri())
    assert not console, console  # the page logs when its video cannot load
    assert "<video" in dom and "Round 1" in dom
    # the check sees a video that does not load
    broken = ep.parent / "broken.html"
    broken.write_text(ep.read_text().replace('src="../video/', 'src="../nowhere/'))
    try:
        _, console = _chromium(broken.as_uri())
    finally:
        broken.unlink()
    assert any("video failed to load" in ln for ln in console), console


def _parse_text(text: str) -> _Page:
    p = _Page()
    p.feed(text)
    return p


def test_video_frames_and_size(run_dir, report):
    import cv2

    from knowbody_jax.store import EvidenceStore

    meta = json.loads((report.parent / "REPORT.json").read_text())
    eid = next(e for e in meta["episodes"] if e.startswith("duck_box.knowbody"))
    info = meta["videos"][eid]
    with EvidenceStore.open(run_dir / "store" / "evidence.sqlite", readonly=True, verify=False) as ev:
        n = expected_frames(ev, eid)
        obs = ev.find(kind="observation", episode=eid)
        views = [k for k in obs[0].blobs if k.endswith("_rgb")]
        h, w = obs[0].blobs[views[0]].shape[:2]
    assert n == len(obs) >= 2
    for key in ("mp4", "webm"):
        cap = cv2.VideoCapture(str(report.parent / info[key]))
        assert cap.isOpened(), key
        frames = []
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame)
        cap.release()
        assert len(frames) == n, (key, len(frames), n)
        assert frames[0].shape[1] == len(views) * w and frames[0].shape[0] == (h + 22) // 2 * 2
        assert frames[0].std() > 5  # not a blank frame
    assert tuple(info["size"]) == (frames[0].shape[1], frames[0].shape[0])


def test_body_show_on_declared_b0_store(tmp_path, capsys):
    import cv2

    from knowbody_jax.body.init import declared_body
    from knowbody_jax.store import Knowledge, Store

    with Store.open(tmp_path / "store", create=True) as s:
        body = declared_body()
        bid = s.registry.publish(body, Knowledge(), note="B0 (declared, test)")
    out = tmp_path / "body"
    assert body_main([str(tmp_path / "store"), "--out", str(out)]) == 0
    for f in ("response.png", "fingertip.png", "camera_mount.png"):
        img = cv2.imread(str(out / f))
        assert img is not None and img.shape[0] > 100 and img.std() > 5, f
    page = (out / "index.html").read_text()
    for name in "CGRDV":
        assert getattr(body, name).version in page
    assert "declared_hardware" in page and bid in page
    info = json.loads((out / "body.json").read_text())
    assert info["response"]["rank"] == 3
    assert info["mount"]["response_rotation"]["angle_to_C_deg"] < 1e-3  # R is C's pinhole response
    assert info["mount"]["sigma_p_m"] > 0
    assert info["attachments_episode"] is None
    capsys.readouterr()
    assert body_main([str(tmp_path / "store"), "body_nope", "--out", str(tmp_path / "x")]) == 2
    assert bid in capsys.readouterr().err
    assert body_main([str(tmp_path / "nothing")]) == 2
    assert "STORE.json" in capsys.readouterr().err


def test_tampered_store_gets_the_banner(run_dir, report, tmp_path, capsys):
    store = tmp_path / "store"
    shutil.copytree(run_dir / "store", store)
    con = sqlite3.connect(store / "evidence.sqlite")
    rid, eid, content = con.execute("SELECT record_id, episode_id, content_json FROM records WHERE kind='decision' "
                                    "ORDER BY seq LIMIT 1").fetchone()
    con.execute("DROP TRIGGER records_no_update")
    con.execute("UPDATE records SET content_json=? WHERE record_id=?",
                (content.replace("scripted planner", "forged planner"), rid))
    con.commit()
    con.close()
    assert report_main([str(store), "--out", str(tmp_path / "rep"), "--no-videos", "--no-body"]) == 1
    page = (tmp_path / "rep" / "index.html").read_text()
    assert 'id="verify-banner"' in page and rid in page and "FAILED verification" in page
    assert 'id="verify-banner"' not in report.read_text()
    meta = json.loads((tmp_path / "rep" / "REPORT.json").read_text())
    assert meta["verified"] is False
    ep = (tmp_path / "rep" / meta["episodes"][eid]).read_text()
    assert f'id="{rid}"' in ep and "fails verification" in ep and "forged planner" in ep


def test_unknown_kinds_and_errors(run_dir, tmp_path, capsys):
    from knowbody_jax.store import Store

    store = tmp_path / "store"
    shutil.copytree(run_dir / "store", store)
    with Store.open(store) as s:
        eid = s.evidence.find(kind="episode_summary")[0].episode_id
        rec = s.evidence.append("hardware_sample", {"gpu_util": 0.5, "note": "<b>not bold</b>"}, episode_id=eid)
    idx = write_report(store, out=tmp_path / "rep", videos=False, body=False)
    meta = json.loads((idx.parent / "REPORT.json").read_text())
    page = (idx.parent / meta["episodes"][eid]).read_text()
    assert f'id="{rec.record_id}"' in page and "gpu_util" in page and "&lt;b&gt;not bold&lt;/b&gt;" in page
    assert "hardware_sample" in idx.read_text()
    # a rerun into the same report folder replaces it; a foreign folder is refused
    assert write_report(store, out=tmp_path / "rep", videos=False, body=False) == idx
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert report_main([str(store), "--out", str(tmp_path / "foreign")]) == 2
    assert "holds no earlier report" in capsys.readouterr().err
    assert (tmp_path / "foreign" / "notes.txt").read_text() == "mine"
    assert report_main([str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert report_main([str(tmp_path / "empty")]) == 2
    assert re.search(r"no knowbody store in .*empty", capsys.readouterr().err)
    assert np.isfinite(meta["n_records"])
