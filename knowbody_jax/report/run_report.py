"""``knowbody report RUN_DIR``: a static HTML report of a run, built from its
evidence store alone (plus ``summary.json`` when the run wrote one).

Layout written under ``OUT`` (default ``RUN_DIR/report``)::

    OUT/index.html          summary table (successes / attempts, Wilson 95 %
                            interval, mean rounds on successes, and any
                            interval the run's summary.json holds), plots,
                            the episodes, the run's manifests, record kinds
    OUT/evidence.html       every record: id (anchor), seq, kind, episode,
                            observation, created, cited sources
    OUT/episodes/EP.html    one page per episode, round by round (below)
    OUT/video/EP.mp4|webm   the episode's video (``report.video``)
    OUT/img/SHA.png         the stored PNG views (copied, hash-checked)
    OUT/plots/*.png         matplotlib plots
    OUT/body/...            the published body (``report.body_report``)
    OUT/REPORT.json         marker + what was written

Episode pages: records are grouped into rounds by their observation id (a
record without one joins the round of the first record it cites). Each round
shows the images the planner saw (the views its context listed, the
observation record's PNG blobs), the perception, the decision (status,
rationale, strategy, segments with expected effects, tool calls with their
answers, rejections), the executor's verdict (status, stage, every gate, the
first failed one marked), each verification (verdict, reason, objections,
resolved objections), the B / K versions in use and the clocks (i, t, e,
tau) of every record. Every item carries its evidence id as an anchor; cited
ids link to their anchors. Record kinds without a dedicated view are shown
generically (their top-level fields and JSON), so a record kind added later
is never dropped.

A store that fails verification (``store.verify_store``; with the heads the
run's summary.json recorded) is reported under a red banner naming the
first problem; records whose hashes fail are marked.

Nothing in the store is written. ``OUT`` must be a new or empty directory
or an earlier report (its REPORT.json marker); anything else is refused.

``write_report(run_dir)`` -> the path of ``index.html`` (what ``knowbody
run`` and the studies call at the end).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import re
import shutil
import sys
from collections import Counter, OrderedDict
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from knowbody_jax.report import html as H
from knowbody_jax.report.store_view import ReportError, StoreView, open_view
from knowbody_jax.stats import wilson_interval

__all__ = ["write_report", "locate_run", "main", "build_parser", "wilson_interval", "summary_from_records",
           "REPORT_MARKER", "ReportError"]

REPORT_MARKER = "REPORT.json"
REPORT_FORMAT = "knowbody-report"
_OWN_DIRS = ("episodes", "video", "img", "plots", "body")
_EP_RE = re.compile(r"^(?P<task>[^.]+)\.(?P<label>.+)\.(?P<trial>[tc]\d+)(?:\.e(?P<j>\d+))?$")


# ------------------------------------------------------------- statistics
def _label_of(content: Mapping, episode_id: str) -> tuple[str, str, str]:
    """(planner label, task, trial key) of an episode summary: the label is
    the one in the episode id (``task.label.tNN[.eJ]``, as ``knowbody run``
    names episodes), else the summary's planner field."""
    m = _EP_RE.match(episode_id)
    task = str(content.get("task") or (m.group("task") if m else "?"))
    if m:
        return m.group("label"), task, episode_id if m.group("j") is None else episode_id.rsplit(".e", 1)[0]
    return str(content.get("planner") or "?"), task, episode_id


def summary_from_records(records: Iterable) -> dict:
    """Per planner label and task, from the ``episode_summary`` records:
    successes, attempts (trials: the episodes of one task contract count
    once, success if any succeeded), mean rounds on successes, the Wilson
    95 % interval, and the episode ids."""
    trials: dict = OrderedDict()
    for rec in records:
        if rec.kind != "episode_summary" or not isinstance(rec.content, dict):
            continue
        c = rec.content
        eid = str(c.get("episode_id") or rec.episode_id or rec.record_id)
        label, task, key = _label_of(c, eid)
        t = trials.setdefault((label, task, key), {"success": False, "rounds": 0, "episodes": []})
        t["success"] = t["success"] or bool(c.get("success"))
        t["rounds"] += int(c.get("rounds") or 0)
        t["episodes"].append(eid)
    out: dict = OrderedDict()
    for (label, task, _), t in trials.items():
        d = out.setdefault(label, OrderedDict()).setdefault(task, {"successes": 0, "attempts": 0, "_rounds": [],
                                                                   "episode_ids": []})
        d["attempts"] += 1
        d["episode_ids"] += t["episodes"]
        if t["success"]:
            d["successes"] += 1
            d["_rounds"].append(t["rounds"])
    for per in out.values():
        for d in per.values():
            r = d.pop("_rounds")
            d["mean_rounds_on_successes"] = sum(r) / len(r) if r else None
            d["wilson95"] = wilson_interval(d["successes"], d["attempts"])
    return out


def _intervals_in(cell: Mapping) -> dict[str, tuple[float, float]]:
    """Interval-like fields of a summary.json cell: a key naming an interval
    (``*interval*``, ``*ci*``, ``wilson*``) holding [lo, hi] or {lo, hi}."""
    out = {}
    for k, v in cell.items():
        if not re.search(r"interval|(^|_)ci($|_|\d)|wilson|bounds", k, re.I):
            continue
        if isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v):
            out[k] = (float(v[0]), float(v[1]))
        elif isinstance(v, Mapping):
            lo = v.get("lo", v.get("low", v.get("lower")))
            hi = v.get("hi", v.get("high", v.get("upper")))
            if isinstance(lo, (int, float)) and isinstance(hi, (int, float)):
                out[k] = (float(lo), float(hi))
    return out


# --------------------------------------------------------------- locating
def locate_run(path: str | Path) -> tuple[Path, dict | None, Path | None, Path]:
    """(store dir, summary.json content or None, summary path, default OUT)
    for a run directory (holding ``store/`` or a summary.json naming its
    store) or a store directory. ``ReportError`` says what to pass."""
    from knowbody_jax.store import is_store

    p = Path(path)
    if not p.exists():
        raise ReportError(f"{p} does not exist; pass the --out directory of `knowbody run` (it holds store/ "
                          "and summary.json) or a store directory")
    if not p.is_dir():
        raise ReportError(f"{p} is a file; pass the run directory (--out of `knowbody run`) or a store directory")

    def read_summary(f: Path) -> dict | None:
        try:
            d = json.loads(f.read_text())
        except (OSError, ValueError):
            return None
        return d if isinstance(d, dict) else None

    if is_store(p):
        f = p.parent / "summary.json"
        s = read_summary(f) if f.is_file() else None
        if s is not None and not _same_dir(s.get("store"), p, p.parent):
            s = None  # the summary of another store
        return p, s, (f if s is not None else None), p.parent / "report"
    f = p / "summary.json"
    s = read_summary(f) if f.is_file() else None
    candidates = [p / "store"]
    if s is not None and s.get("store"):
        candidates += [Path(s["store"]), p / Path(s["store"]).name]
    for c in candidates:
        if is_store(c):
            if s is not None and c != p / "store" and not _same_dir(s.get("store"), c, p):
                s = None
            return c, s, (f if s is not None else None), p / "report"
    raise ReportError(f"no knowbody store in {p} (looked for {', '.join(str(c) for c in candidates)}); pass the "
                      "--out directory of `knowbody run`, or the store directory itself (the one with STORE.json)")


def _same_dir(named: Any, store: Path, base: Path) -> bool:
    if not named:
        return False
    try:
        q = Path(str(named))
        return any(x.exists() and x.resolve() == store.resolve() for x in (q, base / q, base / q.name))
    except OSError:
        return False


def _prepare_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ReportError(f"--out {out} is a file; choose a directory")
    if out.is_dir() and any(out.iterdir()):
        marker = out / REPORT_MARKER
        try:
            ok = json.loads(marker.read_text()).get("format") == REPORT_FORMAT
        except (OSError, ValueError, AttributeError):
            ok = False
        if not ok:
            raise ReportError(f"--out {out} is a non-empty directory that holds no earlier report "
                              f"({REPORT_MARKER}); choose a new or empty directory")
        for d in _OWN_DIRS:  # only what an earlier report wrote
            if (out / d).is_dir():
                shutil.rmtree(out / d)
        for f in ("index.html", "evidence.html"):
            (out / f).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)


# ----------------------------------------------------------------- writer
class _Report:
    def __init__(self, view: StoreView, out: Path, summary: dict | None, summary_path: Path | None,
                 videos: bool, body: bool):
        self.v, self.out, self.summary, self.summary_path = view, out, summary, summary_path
        self.videos, self.body = videos, body
        self.records = view.records
        self.by_id = view.by_id
        self.episode_of: dict[str, str] = {}  # record id -> episode page (relative to OUT)
        self.pages: dict[str, str] = OrderedDict()  # episode id -> page path
        self.images_written: dict[str, str | None] = {}
        self.video_info: dict[str, Any] = {}
        self.by_episode: dict[str, list] = OrderedDict()
        used: set[str] = set()
        for r in self.records:
            if r.episode_id is None:
                continue
            if r.episode_id not in self.pages:
                name = H.safe_name(r.episode_id, "ep-")
                while name in used:  # two ids that differ only in characters a file name cannot hold
                    name += "_"
                used.add(name)
                self.pages[r.episode_id] = f"episodes/{name}.html"
                self.by_episode[r.episode_id] = []
            self.by_episode[r.episode_id].append(r)
            self.episode_of[r.record_id] = self.pages[r.episode_id]

    # -- links --------------------------------------------------------
    def ev_link(self, rid: Any, here: str | None = None) -> str:
        """A link to a record's anchor (``here``: the page it is written on)."""
        rid = str(rid)
        if rid not in self.by_id:
            return f'<code title="not an evidence id of this store">{H.esc(rid)}</code>'
        page = self.episode_of.get(rid, "evidence.html")
        depth = "../" if here is not None and "/" in here else ""
        target = f"#{rid}" if page == here else f"{depth}{page}#{rid}"
        return f'<a class="ev" href="{H.href(target)}">{H.esc(rid)}</a>'

    def image(self, ref, here: str) -> str:
        """Copy a stored PNG into OUT/img (once) and return an <img>, or a
        note when the blob is missing or fails its hash."""
        sha = ref.sha256
        if sha not in self.images_written:
            try:
                data = self.v.evidence.blobs.get_bytes(sha, verify=True)
                (self.out / "img").mkdir(exist_ok=True)
                name = f"img/{sha}.png"
                (self.out / name).write_bytes(data)
                self.images_written[sha] = name
            except Exception as e:  # noqa: BLE001  (BlobMissing / BlobCorrupt: said on the page)
                self.images_written[sha] = None
                self.images_written[sha + ":why"] = str(e)
        name = self.images_written[sha]
        if name is None:
            return f'<span class="b bad">image unreadable</span> <span class="note">{H.esc(self.images_written.get(sha + ":why"))}</span>'
        return f'<img src="{H.href("../" + name if "/" in here else name)}" alt="{H.attr(sha[:12])}" loading="lazy">'

    # -- banner -------------------------------------------------------
    def banner(self) -> str | None:
        rep = self.v.verify
        if rep.ok and not self.v.registry_problem:
            return None
        first = rep.first_bad_record_id
        msg = [f"This store FAILED verification: {H.esc(rep.message)}"]
        if first:
            msg.append(f"First bad record: <code>{H.esc(first)}</code>.")
        if rep.registry_problems:
            msg.append("Registry: " + H.esc("; ".join(rep.registry_problems[:3])))
        if self.v.registry_problem:
            msg.append(H.esc(self.v.registry_problem))
        msg.append(f"What follows is read from a store that cannot be vouched for (check it with "
                   f"<code>knowbody evidence verify {H.esc(self.v.root)}</code>).")
        return " ".join(msg)

    # -- index --------------------------------------------------------
    def write(self) -> Path:
        banner = self.banner()
        (self.out / "episodes").mkdir(parents=True, exist_ok=True)
        eps = self.episode_rows()
        for eid, page in self.pages.items():
            self.write_episode(eid, page, banner)
        body_link = self.write_body()
        plots = self.write_plots()
        self.write_evidence_index(banner)
        idx = self.out / "index.html"
        idx.write_text(H.page(f"knowbody run report: {self.v.root}", self.index_body(eps, plots, body_link),
                              nav={"evidence records": "evidence.html"}, banner=banner))
        (self.out / REPORT_MARKER).write_text(json.dumps({
            "format": REPORT_FORMAT, "store": str(self.v.root), "summary": str(self.summary_path or ""),
            "verified": self.v.verify.ok, "verify_message": self.v.verify.message,
            "n_records": len(self.records), "episodes": dict(self.pages), "videos": self.video_info,
            "written_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}, indent=1, default=str))
        return idx

    def episode_rows(self) -> list[dict]:
        summaries = {r.episode_id: r for r in self.records if r.kind == "episode_summary"}
        judgements = {r.episode_id: r for r in self.records if r.kind == "judgement"}
        rows = []
        for eid in self.pages:
            s = summaries.get(eid)
            rows.append({"episode_id": eid, "summary": s, "judgement": judgements.get(eid),
                         "n": len(self.by_episode[eid])})
        return rows

    def summary_table(self) -> str:
        table = summary_from_records(self.records)
        recorded = (self.summary or {}).get("summary") if isinstance(self.summary, dict) else None
        recorded = recorded if isinstance(recorded, Mapping) else {}
        extra_keys: list[str] = []
        for per in recorded.values():
            for cell in (per.values() if isinstance(per, Mapping) else ()):
                if isinstance(cell, Mapping):
                    for k in _intervals_in(cell):
                        if k not in extra_keys:
                            extra_keys.append(k)
        rows, mismatches = [], []
        for label, per in table.items():
            for task, d in per.items():
                rc = (recorded.get(label) or {}).get(task) if isinstance(recorded.get(label), Mapping) else None
                if isinstance(rc, Mapping) and (rc.get("successes"), rc.get("attempts")) != (d["successes"],
                                                                                            d["attempts"]):
                    mismatches.append(f"{label}/{task}: store {d['successes']}/{d['attempts']}, summary.json "
                                      f"{rc.get('successes')}/{rc.get('attempts')}")
                w = d["wilson95"]
                cells = [
                    (H.esc(label), {"data-col": "planner"}), (H.esc(task), {"data-col": "task"}),
                    (f"{d['successes']}/{d['attempts']}", {"class": "num", "data-col": "successes",
                                                           "data-successes": d["successes"],
                                                           "data-attempts": d["attempts"]}),
                    (H.fmt(d["successes"] / d["attempts"], 3) if d["attempts"] else "-",
                     {"class": "num", "data-col": "rate"}),
                    ("-" if w is None else f"[{w[0]:.2f}, {w[1]:.2f}]", {"class": "num", "data-col": "wilson95"}),
                    (H.fmt(d["mean_rounds_on_successes"], 3), {"class": "num", "data-col": "mean_rounds"}),
                ]
                ivs = _intervals_in(rc) if isinstance(rc, Mapping) else {}
                for k in extra_keys:
                    iv = ivs.get(k)
                    cells.append(("-" if iv is None else f"[{iv[0]:.3g}, {iv[1]:.3g}]",
                                  {"class": "num", "data-col": k}))
                eps = " ".join(f'<a href="{H.href(self.pages[e])}">{H.esc(e)}</a>' for e in d["episode_ids"]
                               if e in self.pages)
                cells.append((eps, {"data-col": "episodes"}))
                rows.append(cells)
            tot_s = sum(d["successes"] for d in per.values())
            tot_n = sum(d["attempts"] for d in per.values())
            w = wilson_interval(tot_s, tot_n)
            rows.append([(H.esc(label), {"data-col": "planner"}), ("<b>all</b>", {"data-col": "task"}),
                         (f"<b>{tot_s}/{tot_n}</b>", {"class": "num", "data-col": "successes",
                                                      "data-successes": tot_s, "data-attempts": tot_n}),
                         (H.fmt(tot_s / tot_n, 3) if tot_n else "-", {"class": "num", "data-col": "rate"}),
                         ("-" if w is None else f"[{w[0]:.2f}, {w[1]:.2f}]", {"class": "num", "data-col": "wilson95"}),
                         ("", {})] + [("", {}) for _ in extra_keys] + [("", {})])
        if not rows:
            return '<p class="note">No episode_summary record in this store: no episode finished.</p>'
        head = (["planner", "task", "successes / attempts", "rate", "Wilson 95 %", "mean rounds on successes"]
                + [f"{k} (summary.json)" for k in extra_keys] + ["episodes"])
        note = ("<p class=\"note\">Success is the judge's verdict recorded in each episode_summary; a trial "
                "(task contract) counts once. Wilson 95 % interval computed here from the counts"
                + (f"; columns marked summary.json are the run's own intervals ({H.esc(self.summary_path)})"
                   if extra_keys else "") + ".</p>")
        if mismatches:
            note += ('<p class="b warn">The store and summary.json disagree (a resumed or extended store?): '
                     + H.esc("; ".join(mismatches)) + "</p>")
        return H.table(head, rows, tid="summary-table") + note

    def index_body(self, eps: list[dict], plots: list[str], body_link: str | None) -> str:
        v = self.v
        parts = ["<h2>Run</h2>"]
        kv = [("store", H.esc(v.root)), ("verification", (H.badge("intact", "ok") if v.verify.ok else
                                                          H.badge("FAILED", "bad")) + " " + H.esc(v.verify.message)),
              ("records", str(len(self.records))), ("evidence head", f"<code>{H.esc(v.verify.evidence_head)}</code>"),
              ("registry head", f"<code>{H.esc(v.verify.registry_head)}</code>")]
        if self.summary is not None:
            for k in ("device", "protocol", "planner", "seed", "wall_s", "note"):
                if k in self.summary:
                    kv.append((k, H.esc(H.fmt(self.summary[k]))))
            kv.append(("summary.json", H.esc(self.summary_path)))
        else:
            kv.append(("summary.json", '<span class="note">none (the table is built from the store)</span>'))
        parts.append(H.table(["", ""], [[H.esc(a), b] for a, b in kv], tid="run-facts"))
        parts.append("<h2>Summary</h2>")
        parts.append(self.summary_table())
        if plots:
            parts.append("<h2>Plots</h2>" + "".join(f'<p><img class="plot" src="{H.href(p)}" alt="{H.attr(p)}"></p>'
                                                   for p in plots))
        if self.summary_path is not None and (self.summary_path.parent / "summary.png").is_file():
            shutil.copyfile(self.summary_path.parent / "summary.png", self.out / "plots" / "run_summary.png")
            parts.append('<p>The run\'s own plot (summary.png):<br><img class="plot" src="plots/run_summary.png" '
                         'alt="summary.png"></p>')
        parts.append("<h2>Episodes</h2>")
        rows = []
        for e in eps:
            s = e["summary"].content if e["summary"] is not None and isinstance(e["summary"].content, dict) else {}
            vid = self.video_info.get(e["episode_id"]) or {}
            links = []
            if vid.get("webm"):
                links.append(f'<a href="{H.href(vid["webm"])}">webm</a>')
            if vid.get("mp4"):
                links.append(f'<a href="{H.href(vid["mp4"])}">mp4</a>')
            succ = s.get("success")
            rows.append([
                f'<a href="{H.href(self.pages[e["episode_id"]])}">{H.esc(e["episode_id"])}</a>',
                H.esc(s.get("task", "")), H.esc(s.get("planner", "")),
                (H.badge("success", "ok") if succ else H.badge("fail", "bad")) if e["summary"] is not None
                else H.badge("no summary", "warn"),
                H.esc(H.fmt(s.get("verifier_success"))), (H.esc(H.fmt(s.get("rounds"))), {"class": "num"}),
                H.esc(s.get("reason", "")), f'<code>{H.esc(s.get("body_id", ""))}</code>',
                f'<code>{H.esc(s.get("knowledge_id", ""))}</code>',
                (H.esc(H.fmt(s.get("wall_s"), 3)), {"class": "num"}), (str(e["n"]), {"class": "num"}),
                " ".join(links)])
        parts.append(H.table(["episode", "task", "planner", "judge", "reviewer: complete", "rounds", "reason",
                              "body", "knowledge", "wall s", "records", "video"], rows, tid="episodes-table"))
        if body_link:
            parts.append(f'<h2>Body</h2><p><a href="{H.href(body_link)}">the published body B (components, '
                         "provenance, response support, fingertip envelope, camera mount, attachments)</a></p>")
        parts.append(self.run_level())
        kinds = Counter(r.kind for r in self.records)
        from knowbody_jax.store import KNOWN_KINDS

        parts.append("<h2>Record kinds</h2>" + H.table(
            ["kind", "records", ""], [[H.esc(k), (str(n), {"class": "num"}),
                                      "" if k in KNOWN_KINDS or k in _VIEWS else '<span class="note">shown generically</span>']
                                     for k, n in sorted(kinds.items())], tid="kinds-table"))
        return "\n".join(parts)

    def run_level(self) -> str:
        recs = [r for r in self.records if r.episode_id is None and r.kind != "registry_anchor"]
        if not recs:
            return ""
        out = ["<h2>Run-level records</h2>"]
        for r in recs:
            c = r.content if isinstance(r.content, dict) else {"value": r.content}
            args = c.get("args") if isinstance(c.get("args"), dict) else {}
            flat = [(f"args.{k}", v) for k, v in args.items()] + [(k, v) for k, v in c.items() if k != "args"]

            def show(v) -> str:
                if isinstance(v, (dict, list)):
                    text = json.dumps(v, default=str)
                    return text if len(text) <= 300 else text[:300] + " ..."
                return H.fmt_vec(v)

            out.append(f'<div class="item" id="{H.attr(r.record_id)}"><b>{H.esc(r.kind)}</b> '
                       f'{self.ev_link(r.record_id, "index.html")} <span class="note">seq {r.seq} · '
                       f'{H.esc(r.created_at)}</span>'
                       + H.table(["field", "value"], [[H.esc(k), (H.esc(show(val)), {"class": "wrap"})]
                                                      for k, val in flat])
                       + H.json_details(c) + "</div>")
        return "\n".join(out)

    # -- evidence index -------------------------------------------------
    def write_evidence_index(self, banner: str | None) -> None:
        rows = []
        for r in self.records:
            page = self.episode_of.get(r.record_id)
            where = (f'<a href="{H.href(page + "#" + r.record_id)}">{H.esc(r.episode_id)}</a>' if page
                     else '<span class="note">run level</span>')
            bad = H.badge("fails verification", "bad") if r.record_id in self.v.bad_record_ids else ""
            rows.append([(f'<span id="{H.attr(r.record_id)}"></span><code>{H.esc(r.record_id)}</code> {bad}', {}),
                         (str(r.seq), {"class": "num"}), H.esc(r.kind), where, H.esc(r.observation_id or ""),
                         H.esc(r.created_at), " ".join(self.ev_link(s, "evidence.html") for s in r.source_ids),
                         H.esc(", ".join(sorted(r.blobs)))])
        body = (f"<p>{len(self.records)} records of <code>{H.esc(self.v.root)}</code> in append order. "
                "The whole record: <code>knowbody evidence show STORE ID</code>.</p>"
                + H.table(["evidence id", "seq", "kind", "episode", "observation", "created", "cites", "blobs"], rows,
                          tid="evidence-table"))
        (self.out / "evidence.html").write_text(H.page("evidence records", body, nav={"index": "index.html"},
                                                       banner=banner))

    # -- episode pages --------------------------------------------------
    def write_episode(self, eid: str, page: str, banner: str | None) -> None:
        recs = self.by_episode[eid]
        # blocks in append order: a round (records of one observation id, or citing one of them) or a
        # record of its own (task contract, a resume, the judgement, the summary ...), where it was appended
        blocks: list = []
        rounds: dict[str, list] = {}
        round_of: dict[str, str] = {}
        for r in recs:
            key = r.observation_id
            if key is None:
                key = next((round_of[s] for s in r.source_ids if s in round_of), None)
            if key is None:
                blocks.append(r)
                continue
            if key not in rounds:
                rounds[key] = []
                blocks.append((key, rounds[key]))
            rounds[key].append(r)
            round_of[r.record_id] = key
        if self.videos:
            from knowbody_jax.report.video import write_episode_video

            stem = self.out / "video" / Path(page).stem
            info = write_episode_video(self.v.evidence, eid, stem)
            self.video_info[eid] = {"mp4": None if info.mp4 is None else f"video/{info.mp4.name}",
                                    "webm": None if info.webm is None else f"video/{info.webm.name}",
                                    "n_frames": info.n_frames, "size": info.size, "fps": info.fps,
                                    "reason": info.reason, "views": list(info.views)}
        parts = [self.episode_header(eid, recs, page)]
        n = 0
        for b in blocks:
            if not isinstance(b, tuple):
                parts.append(self.item(b, page))
                continue
            oid, rs = b
            n += 1
            parts.append(f'<section class="round" id="{H.attr("round-" + oid)}"><h2>Round {n}: '
                         f"<code>{H.esc(oid)}</code></h2>")
            dec = next((x for x in rs if x.kind == "decision"), None)
            for r in rs:
                parts.append(self.item(r, page, decision=dec))
            parts.append("</section>")
        (self.out / page).write_text(H.page(f"episode {eid}", "\n".join(parts),
                                            nav={"index": "../index.html", "evidence": "../evidence.html"},
                                            banner=banner, video_js=True))

    def episode_header(self, eid: str, recs: list, page: str) -> str:
        out = []
        s = next((r for r in recs if r.kind == "episode_summary"), None)
        c = s.content if s is not None and isinstance(s.content, dict) else {}
        kv = [("episode", f"<code>{H.esc(eid)}</code>"), ("records", str(len(recs)))]
        if s is not None:
            kv += [("task", H.esc(c.get("task"))), ("planner", H.esc(c.get("planner"))),
                   ("judge (success)", H.badge("success", "ok") if c.get("success") else H.badge("fail", "bad")),
                   ("reviewer: complete", H.esc(H.fmt(c.get("verifier_success")))),
                   ("reason", H.esc(c.get("reason"))), ("rounds", H.esc(H.fmt(c.get("rounds")))),
                   ("wall / sim s", H.esc(f"{H.fmt(c.get('wall_s'), 3)} / {H.fmt(c.get('sim_s'), 3)}")),
                   ("resumed", H.esc(H.fmt(c.get("resumed")))), ("summary record", self.ev_link(s.record_id, page))]
        pin = None
        if self.v.registry is not None:
            try:
                pin = self.v.registry.pin(eid)
            except Exception:  # noqa: BLE001  (an evidence group that pinned no body, e.g. tau_0)
                pin = None
        if pin is not None:
            kv += [("pinned body B", f"<code>{H.esc(pin.body_id)}</code>"),
                   ("pinned knowledge K", f"<code>{H.esc(pin.knowledge_id)}</code>"),
                   ("configuration", f"<code>{H.esc(pin.config_id)}</code>"),
                   ("component versions", H.esc(", ".join(f"{k} {v}" for k, v in pin.component_versions.items()))),
                   ("pinned / ended", H.esc(f"{pin.begun_at} / {pin.ended_at or 'open'}"))]
        elif s is not None:
            kv += [("body B", f"<code>{H.esc(c.get('body_id'))}</code>"),
                   ("knowledge K", f"<code>{H.esc(c.get('knowledge_id'))}</code>")]
        out.append(H.table(["", ""], [[H.esc(a), b] for a, b in kv], tid="episode-facts"))
        vid = self.video_info.get(eid)
        if vid and (vid.get("webm") or vid.get("mp4")):
            srcs = ""
            if vid.get("webm"):
                srcs += f'<source src="{H.href("../" + vid["webm"])}" type="video/webm">'
            if vid.get("mp4"):
                srcs += f'<source src="{H.href("../" + vid["mp4"])}" type="video/mp4">'
            w, h = vid["size"]
            dl = " · ".join(f'<a href="{H.href("../" + vid[k])}">{k}</a>' for k in ("webm", "mp4") if vid.get(k))
            out.append(f'<h2>Video</h2><video controls preload="metadata" width="{w}" height="{h}" '
                       f'data-name="{H.attr(eid)}">{srcs}</video><p class="note">{vid["n_frames"]} frames '
                       f"({w}x{h}, {vid['fps']:g} fps; one per observation: {H.esc(', '.join(vid.get('views') or []))}). Files: {dl} "
                       "(the mp4 is MPEG-4 Part 2 / mp4v: VLC and ffmpeg play it, browsers may not).</p>")
        elif vid:
            out.append(f'<p class="note">No video: {H.esc(vid.get("reason"))}</p>')
        return "\n".join(out)

    # -- items ----------------------------------------------------------
    def item_head(self, r, page: str, title: str = "", extra: str = "") -> str:
        c = r.content if isinstance(r.content, dict) else {}
        clk = c.get("clocks") if isinstance(c.get("clocks"), dict) else None
        ck = ""
        if clk:
            calls = clk.get("calls") or {}
            ck = (" · clocks " + " ".join(f"{k}={clk[k]}" for k in ("i", "t", "e", "tau") if k in clk)
                  + (" calls " + ",".join(f"{k}:{v}" for k, v in calls.items()) if calls else ""))
        bad = " " + H.badge("fails verification", "bad") if r.record_id in self.v.bad_record_ids else ""
        srcs = (" · cites " + " ".join(self.ev_link(s, page) for s in r.source_ids)) if r.source_ids else ""
        return (f'<div><b>{H.esc(title or r.kind)}</b> {extra} <a class="ev" href="#{H.attr(r.record_id)}">'
                f'{H.esc(r.record_id)}</a>{bad} <span class="note">seq {r.seq} · {H.esc(r.created_at)}{H.esc(ck)}</span>'
                f"{srcs}</div>")

    def item(self, r, page: str, decision=None) -> str:
        fn = _VIEWS.get(r.kind, _generic)
        try:
            inner, cls = fn(self, r, page, decision)
        except Exception as e:  # noqa: BLE001  (a record of an unexpected shape: shown generically)
            inner, cls = _generic(self, r, page, decision)
            inner += f'<p class="note">(could not be shown as a {H.esc(r.kind)}: {H.esc(e)})</p>'
        return f'<div class="item {H.attr(r.kind)} {cls}" id="{H.attr(r.record_id)}">{inner}</div>'

    # -- body and plots -----------------------------------------------------
    def write_body(self) -> str | None:
        if not self.body or self.v.registry is None:
            return None
        from knowbody_jax.report.body_report import render_body

        try:
            head = self.v.registry.head()
        except Exception:  # noqa: BLE001
            head = None
        if head is None:
            return None
        try:
            render_body(self.v, head[0], self.out / "body")
        except Exception as e:  # noqa: BLE001  (the run report stands without it)
            (self.out / "body").mkdir(exist_ok=True)
            (self.out / "body" / "index.html").write_text(H.page("body", f"<p>The body page could not be made: "
                                                                         f"{H.esc(e)}</p>"))
        return "body/index.html"

    def write_plots(self) -> list[str]:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        (self.out / "plots").mkdir(exist_ok=True)
        table = summary_from_records(self.records)
        written = []
        if table:
            tasks = sorted({t for per in table.values() for t in per})
            fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(tasks) + 2), 3.4))
            width = 0.8 / max(len(table), 1)
            for j, (label, per) in enumerate(table.items()):
                xs, ys, lo, hi = [], [], [], []
                for i, t in enumerate(tasks):
                    d = per.get(t)
                    if not d or not d["attempts"]:
                        continue
                    p = d["successes"] / d["attempts"]
                    w = d["wilson95"]
                    xs.append(i + (j - (len(table) - 1) / 2) * width)
                    ys.append(p)
                    lo.append(p - w[0])
                    hi.append(w[1] - p)
                ax.bar(xs, ys, width, yerr=[lo, hi], capsize=3, label=label)
            ax.set_xticks(range(len(tasks)), tasks)
            ax.set_ylim(0, 1.05)
            ax.set_ylabel("success rate (Wilson 95 %)")
            ax.set_title("successes / attempts per task, from the store")
            ax.legend(fontsize=8)
            fig.tight_layout()
            fig.savefig(self.out / "plots" / "success.png", dpi=100)
            plt.close(fig)
            written.append("plots/success.png")
        sums = [r for r in self.records if r.kind == "episode_summary" and isinstance(r.content, dict)]
        if sums:
            fig, ax = plt.subplots(figsize=(max(5.0, 0.45 * len(sums) + 2), 3.4))
            names = [str(r.content.get("episode_id", r.episode_id)) for r in sums]
            rounds = [float(r.content.get("rounds") or 0) for r in sums]
            colors = ["#2e7d32" if r.content.get("success") else "#b3261e" for r in sums]
            ax.bar(range(len(sums)), rounds, color=colors)
            ax.set_xticks(range(len(sums)), names, rotation=60, ha="right", fontsize=7)
            ax.set_ylabel("reasoning rounds")
            ax.set_title("rounds per episode (green: judged success, red: not)")
            fig.tight_layout()
            fig.savefig(self.out / "plots" / "rounds.png", dpi=100)
            plt.close(fig)
            written.append("plots/rounds.png")
        return written


# ------------------------------------------------------------ record views
def _content(r) -> dict:
    return r.content if isinstance(r.content, dict) else {"value": r.content}


def _generic(rep: _Report, r, page: str, decision=None) -> tuple[str, str]:
    c = _content(r)

    def scalar_or_short(v) -> bool:
        return not isinstance(v, (dict, list)) or (
            isinstance(v, list) and len(v) <= 8 and not any(isinstance(x, (dict, list)) for x in v))

    flat = [[H.esc(k), H.esc(H.fmt_vec(v))] for k, v in c.items() if k != "clocks" and scalar_or_short(v)]
    return (rep.item_head(r, page) + (H.table(["field", "value"], flat[:24]) if flat else "")
            + H.json_details(c, max_chars=6000), "")


def _observation(rep: _Report, r, page: str, decision=None) -> tuple[str, str]:
    c = _content(r)
    sent = []
    if decision is not None and isinstance(decision.content, dict):
        ctx = decision.content.get("context") or {}
        sent = [im.get("camera_role") for im in (ctx.get("images") or []) if isinstance(im, dict)]
    figs = []
    views = sorted((k[:-4] for k in r.blobs if k.endswith("_rgb")),
                   key=lambda n: (["wrist", "left", "right"].index(n) if n in ("wrist", "left", "right") else 9, n))
    for v in views:
        cap = v + (" · sent to the planner" if v in sent else (" · not sent" if decision is not None else ""))
        figs.append(f"<figure>{rep.image(r.blobs[v + '_rgb'], page)}<figcaption>{H.esc(cap)}</figcaption></figure>")
    note = ""
    if decision is not None and not sent:
        note = '<p class="note">The planner\'s context listed no image for this observation (images off?).</p>'
    facts = [("label", c.get("label")), ("time_s", c.get("time_s")), ("opening_m", c.get("opening")),
             ("p_base_flange", c.get("p_base_flange")), ("q", c.get("q")),
             ("blobs", ", ".join(sorted(r.blobs)))]
    return (rep.item_head(r, page, "observation (what the planner saw)" if decision is not None else "observation")
            + (f'<div class="views">{"".join(figs)}</div>' if figs else '<p class="note">no RGB view stored</p>') + note
            + H.table(["telemetry", "value"], [[H.esc(k), H.esc(H.fmt_vec(v))] for k, v in facts if v is not None])
            + H.json_details(c, "observation JSON"), "")


def _perception(rep: _Report, r, page: str, decision=None) -> tuple[str, str]:
    c = _content(r)
    rows = [[H.esc(it.get("object")), H.esc(it.get("status")), H.esc(H.fmt_vec(it.get("p_base"))),
             H.esc(H.fmt(it.get("error_m"))), H.esc(it.get("camera")), H.esc(it.get("reason"))]
            for it in (c.get("items") or []) if isinstance(it, dict)]
    st = c.get("state") if isinstance(c.get("state"), dict) else {}
    return (rep.item_head(r, page)
            + (H.table(["object", "status", "p_base (m)", "error (m)", "cameras", "why"], rows) if rows else "")
            + (f'<p class="note">held: {H.esc(st.get("held_object"))} · {H.esc(st.get("held_reason", ""))}</p>'
               if st else "") + H.json_details(c, "perception JSON"), "")


def _decision(rep: _Report, r, page: str, decision=None) -> tuple[str, str]:
    c = _content(r)
    d = c.get("decision") if isinstance(c.get("decision"), dict) else {}
    status = c.get("status")
    tone = "ok" if status == "valid" else "bad"
    out = [rep.item_head(r, page, "decision", H.badge(status, tone) + " " + H.badge(d.get("kind", "-"), "info"))]
    kv = [("model", c.get("model")), ("attempts", c.get("attempts")), ("elapsed s", c.get("elapsed_s")),
          ("http requests", c.get("http_requests")), ("reason", c.get("reason")),
          ("body_id in decision", d.get("body_id")), ("rationale", d.get("rationale")),
          ("previous outcome", d.get("previous_outcome")), ("expected observation", d.get("expected_observation")),
          ("reobserve condition", d.get("reobserve_condition")), ("blocker", d.get("blocker")),
          ("evidence request", d.get("evidence_request")), ("release assessment", d.get("release_assessment"))]
    plan = d.get("plan") if isinstance(d.get("plan"), dict) else {}
    if plan:
        kv.append(("strategy", plan.get("strategy")))
    out.append(H.table(["", ""], [[H.esc(k), H.esc(H.fmt_vec(v) if not isinstance(v, (dict, list)) else
                                                    json.dumps(v, default=str))] for k, v in kv if v not in (None, "")]))
    if d.get("cited_evidence_ids"):
        out.append("<p>cites: " + " ".join(rep.ev_link(x, page) for x in d["cited_evidence_ids"]) + "</p>")
    segs = plan.get("segments") or []
    if segs:
        rows = []
        for k, s in enumerate(segs):
            tgt = s.get("target") or {}
            fc = s.get("functional_contract") or {}
            rows.append([str(k), H.esc(s.get("phase")), H.esc(s.get("frame")), H.esc(tgt.get("kind")),
                         H.esc(H.fmt_vec(tgt.get("position_m") or tgt.get("translation_m") or tgt.get("delta_m"), 3)),
                         H.esc(H.fmt_vec((s.get("gripper") or {}).get("opening_m"), 3)),
                         H.esc(s.get("expected_effect")), H.esc(H.fmt(s.get("observe_after"))),
                         H.esc(fc.get("relation", "") + (f" ({fc.get('functional_part')})" if fc.get("functional_part")
                                                         else "") if fc else "")])
        out.append("<h3>Segments</h3>" + H.table(["#", "phase", "frame", "target", "position (m)", "opening (m)",
                                                   "expected effect", "observe after", "functional contract"], rows))
    calls = c.get("tool_calls") or []
    if calls:
        rows = []
        for tc in calls:
            res = tc.get("result") if isinstance(tc.get("result"), dict) else {"value": tc.get("result")}
            st = res.get("status", "")
            rows.append([H.esc(tc.get("name")), H.esc(tc.get("call_id")), H.esc(tc.get("attempt")),
                         H.badge(st or "-", "ok" if st == "supported" else "warn"),
                         H.json_details(_maybe_json(tc.get("arguments")), "arguments", 4000)
                         + H.json_details(res, "answer", 8000)])
        out.append("<h3>Tool calls</h3>" + H.table(["tool", "call id", "attempt", "status", "arguments / answer"], rows))
    rej = c.get("rejections") or []
    if rej:
        out.append("<h3>Rejections</h3><ul>" + "".join(f"<li>{H.esc(json.dumps(x, default=str)[:600])}</li>"
                                                       for x in rej) + "</ul>")
    ctx = c.get("context") if isinstance(c.get("context"), dict) else None
    if ctx:
        out.append(f'<p class="note">context: {H.esc(ctx.get("n_chars"))} chars in '
                   f'{len(ctx.get("blocks") or [])} blocks, {len(ctx.get("images") or [])} images; body '
                   f'<code>{H.esc(ctx.get("body_id"))}</code>, knowledge bundle <code>{H.esc(ctx.get("bundle_id"))}</code>'
                   f'{"; over target" if ctx.get("over_target") else ""}</p>')
    out.append(H.json_details({k: v for k, v in c.items() if k != "context"}, "decision JSON"))
    return "\n".join(out), "" if status == "valid" else "fail"


def _maybe_json(x):
    if isinstance(x, str):
        try:
            return json.loads(x)
        except ValueError:
            return x
    return x


def _execution(rep: _Report, r, page: str, decision=None) -> tuple[str, str]:
    c = _content(r)
    status = c.get("status")
    from knowbody_jax.harness.executor import STAGES  # the executor's gate order (stored JSON sorts keys)

    gates = ((c.get("planned") or {}).get("gates") or {}) if isinstance(c.get("planned"), dict) else {}
    gates = dict(sorted(gates.items(), key=lambda kv: (STAGES.index(kv[0]) if kv[0] in STAGES else len(STAGES),
                                                       kv[0])))
    first_failed = None
    rows = []
    for name, g in gates.items():
        g = g if isinstance(g, dict) else {"value": g}
        passed = g.get("passed")
        if passed is None and "status" in g:
            res = g.get("result") or {}
            passed = g.get("status") == "supported" and bool(res.get("endpoint_reachable", True)) and bool(
                res.get("path_feasible", True))
        if passed is False and first_failed is None:
            first_failed = name
        detail = {k: v for k, v in g.items() if k not in ("result", "limitations", "passed")}
        res = g.get("result") if isinstance(g.get("result"), dict) else {}
        if res.get("first_failed_stage") not in (None, "none"):
            detail["first_failed_stage"] = res.get("first_failed_stage")
        rows.append([H.esc(name), H.badge("pass", "ok") if passed else (H.badge("FAIL", "bad") if passed is False
                                                                        else H.badge("-", "")),
                     (H.esc(json.dumps(detail, default=str)[:400]), {"class": "wrap"})])
    if status != "executed" and c.get("stage"):
        first_failed = c.get("stage")  # the executor stops at its first failed gate: the stage it stopped in
    tone = {"executed": "ok", "rejected": "bad", "failed": "bad"}.get(status, "warn")
    out = [rep.item_head(r, page, "execution (executor verdict)", H.badge(status, tone))]
    kv = [("status", status), ("stage", c.get("stage")), ("reason", c.get("reason")),
          ("first failed gate", first_failed), ("failed segment", c.get("failed_segment")),
          ("moved", c.get("moved")), ("stopped after segment", c.get("stopped_after")), ("wall s", c.get("wall_s"))]
    out.append(H.table(["", ""], [[H.esc(k), H.esc(H.fmt(v))] for k, v in kv if v is not None], tid=""))
    if rows:
        out.append("<h3>Gates (in the executor's order)</h3>" + H.table(["gate", "result", "details"], rows))
    segs = c.get("segments") or []
    if segs:
        out.append(H.table(["segment", "phase", "status", "reason"],
                           [[H.esc(s.get("segment")), H.esc(s.get("phase")), H.esc(s.get("status")),
                             H.esc(s.get("reason"))] for s in segs if isinstance(s, dict)]))
    ach = [a for a in (c.get("achieved") or []) if isinstance(a, dict)]
    if ach:
        out.append(H.table(["segment", "phase", "position error to plan (m)", "rotation error (rad)"],
                           [[H.esc(a.get("segment")), H.esc(a.get("phase")), H.esc(H.fmt(a.get("pos_error_to_plan_m"))),
                             H.esc(H.fmt(a.get("rot_error_to_plan_rad")))] for a in ach]))
    out.append(H.json_details(c, "execution JSON"))
    return "\n".join(out), "" if status == "executed" else "fail"


def _verification(rep: _Report, r, page: str, decision=None) -> tuple[str, str]:
    c = _content(r)
    verdict = c.get("verdict") or c.get("s")
    tone = {"PASS": "ok", "FAIL": "bad"}.get(str(verdict), "warn")
    out = [rep.item_head(r, page, "verification (reviewer)", H.badge(verdict, tone))]
    kv = [("scope", c.get("scope") or c.get("q")), ("verdict", verdict), ("reason", c.get("reason") or c.get("r")),
          ("assessment", c.get("assessment")), ("observations", c.get("I")),
          ("resolved objections", c.get("I_resolved")), ("missing", c.get("m"))]
    out.append(H.table(["", ""], [[H.esc(k), H.esc(H.fmt_vec(v))] for k, v in kv if v not in (None, [], "")]))
    obj = [o for o in (c.get("objections") or []) if isinstance(o, dict)]
    if obj:
        out.append("<h3>Objections</h3>" + H.table(["id", "key", "text"], [[H.esc(o.get("id")), H.esc(o.get("key")),
                                                                          H.esc(o.get("text"))] for o in obj]))
    out.append(H.json_details(c, "verification JSON"))
    return "\n".join(out), "" if verdict == "PASS" else "fail"


def _summary(rep: _Report, r, page: str, decision=None) -> tuple[str, str]:
    c = _content(r)
    v = c.get("verdicts") or []
    rows = [[H.esc(x[0]), H.esc(x[1]), H.esc(x[2])] for x in v if isinstance(x, list) and len(x) == 3]
    inner, _ = _generic(rep, r, page)
    return inner + (("<h3>Verdicts</h3>" + H.table(["round", "event", "verdict"], rows)) if rows else ""), ""


_VIEWS = {"observation": _observation, "perception": _perception, "decision": _decision, "execution": _execution,
          "verification": _verification, "episode_summary": _summary}


# ------------------------------------------------------------------ entry
def write_report(run_dir: str | Path, *, out: str | Path | None = None, videos: bool = True,
                 body: bool = True) -> Path:
    """Write the HTML report of the run at ``run_dir`` (a ``knowbody run``
    output directory, or a store directory); returns ``index.html``'s path.
    ``ReportError`` (with what to do) when there is no store or ``out`` is
    not ours to write."""
    store_dir, summary, summary_path, default_out = locate_run(run_dir)
    out = Path(out) if out is not None else default_out
    _prepare_out(out)
    heads = {}
    if summary is not None:
        if isinstance(summary.get("evidence_head"), str):
            heads["expected_head"] = summary["evidence_head"]
        if isinstance(summary.get("registry_head"), str):
            heads["expected_registry_head"] = summary["registry_head"]
    with open_view(store_dir, **heads) as view:
        return _Report(view, out, summary, summary_path, videos, body).write()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="knowbody report",
        description="Write a static HTML report of a run from its evidence store (opens from disk, no server): "
                    "the summary table, plots, one page per episode (round by round: the images the planner "
                    "saw, decisions, tool calls, executor gates, reviews, B/K versions, clocks; every item "
                    "linked to its evidence id), a video per episode and the published body. A store that "
                    "fails verification is reported under a warning banner.",
        epilog="Exit status: 0 written; 1 written, but the store failed verification (the banner says why); "
               "2 nothing written (no store, or --out is not ours to write).")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR",
                   help="the --out directory of `knowbody run` (holds store/ and summary.json), or a store directory")
    p.add_argument("--out", type=Path, default=None,
                   help="report directory (default RUN_DIR/report); must be new, empty or an earlier report")
    p.add_argument("--no-videos", action="store_true", help="do not write the episode videos")
    p.add_argument("--no-body", action="store_true", help="do not write the body page")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        idx = write_report(args.run_dir, out=args.out, videos=not args.no_videos, body=not args.no_body)
    except ReportError as e:
        print(f"knowbody report: error: {e}", file=sys.stderr)
        return 2
    print(f"report: {idx}")
    try:
        if json.loads((idx.parent / REPORT_MARKER).read_text()).get("verified") is False:
            print("knowbody report: warning: the store failed verification (the report says why)", file=sys.stderr)
            return 1
    except (OSError, ValueError):
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
