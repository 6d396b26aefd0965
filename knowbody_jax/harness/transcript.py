"""Planner transcripts and their replay (``knowbody run --transcript DIR``,
``knowbody replay DIR``).

A transcript directory holds

- ``run.json``: the format tag and the ``knowbody run`` arguments that made
  it (base URL redacted, ``planners.redact_secrets``; no key is ever part of
  a request body);
- ``transcript.jsonl``: one line per HTTP try of the planner, in order:
  ``{"seq", "time", "binding": {"observation_id", "body_id", "attempt",
  "round"}, "try", "request": <the chat-completion request>, "response":
  {"status_code": 200, "text": <body>} | {"status_code": int | null,
  "error": str, ...}}``; the images of a request are replaced by
  ``{"type": "image_url", "image_url": {"sha256": H, "media_type": ...}}``;
- ``images/H.png``: each image's bytes, written once (H = sha256 of the
  bytes).

``ReplayPlanner`` is an ``OpenAIPlanner`` whose HTTP tries are answered from
the transcript, in order: it re-runs every tool call and every validation
(nothing is copied from the recorded decisions), so a replay reaches the same
decisions only if the harness asks the same questions. A try whose binding
(observation id, body id, attempt, tool round) or model differs from the
recorded one, or a try beyond the transcript's end, is refused
(``ReplayMismatch``; the planner is unavailable and the run exits non-zero).

``main`` (``knowbody replay DIR``) re-drives the recorded run (same tasks,
trials, seeds, body and planner options) with a ``ReplayPlanner`` and no
endpoint into a new store.
"""

from __future__ import annotations

import argparse
import base64
import copy
import datetime as _dt
import hashlib
import json
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from knowbody_jax.harness.planners import (
    ConnectionFailure,
    HTTPStatusFailure,
    OpenAIPlanner,
    ReplayMismatch,
    redact_secrets,
    redact_url,
)

__all__ = ["FORMAT", "TranscriptWriter", "TranscriptReader", "ReplayClient", "ReplayPlanner", "main", "RUN_JSON", "LINES",
           "transcript_problem"]

FORMAT = "knowbody-transcript/1"
RUN_JSON = "run.json"
LINES = "transcript.jsonl"
IMAGES = "images"
_MEDIA_EXT = {"image/png": "png", "image/jpeg": "jpg", "image/webp": "webp", "image/gif": "gif"}


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def transcript_problem(path: Path, *, resume: bool) -> str | None:
    """Why ``--transcript path`` cannot be used (None: it can): an existing
    transcript is only appended to when the run is resumed."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        return f"--transcript {path}: exists and is not a directory"
    if (path / LINES).exists() and not resume:
        return f"--transcript {path} already holds a transcript: choose another directory"
    return None


class TranscriptWriter:
    """Appends every planner HTTP try to ``DIR/transcript.jsonl`` (module
    docstring); ``write_run(args)`` writes ``DIR/run.json``."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        (self.path / IMAGES).mkdir(parents=True, exist_ok=True)
        self._lines = self.path / LINES
        self.seq = sum(1 for _ in self._lines.open()) if self._lines.exists() else 0
        self._fh = self._lines.open("a", encoding="utf-8")

    def write_run(self, run_args: Mapping[str, Any]) -> None:
        meta = {"format": FORMAT, "created_at": _now(), "run_args": _redact_args(run_args)}
        tmp = self.path / (RUN_JSON + ".tmp")
        tmp.write_text(json.dumps(meta, indent=1, sort_keys=True))
        os.replace(tmp, self.path / RUN_JSON)

    def _image_ref(self, url: str) -> dict:
        head, _, data = url.partition(",")
        media = head[5:].split(";")[0] if head.startswith("data:") else "application/octet-stream"
        raw = base64.b64decode(data)
        h = hashlib.sha256(raw).hexdigest()
        f = self.path / IMAGES / f"{h}.{_MEDIA_EXT.get(media, 'bin')}"
        if not f.exists():
            tmp = f.with_suffix(f.suffix + ".tmp")
            tmp.write_bytes(raw)
            os.replace(tmp, f)
        return {"sha256": h, "media_type": media}

    def record(self, entry: Mapping[str, Any]) -> None:
        entry = copy.deepcopy(dict(entry))
        req = entry.get("request") or {}
        for m in req.get("messages") or ():
            if isinstance(m.get("content"), list):
                for p in m["content"]:
                    url = (p.get("image_url") or {}).get("url") if p.get("type") == "image_url" else None
                    if isinstance(url, str) and url.startswith("data:"):
                        p["image_url"] = {**{k: v for k, v in p["image_url"].items() if k != "url"},
                                          **self._image_ref(url)}
        resp = entry.get("response") or {}
        if "error" in resp:
            resp["error"] = redact_secrets(resp["error"])
        self.seq += 1
        line = {"seq": self.seq, "time": _now(), **entry}
        self._fh.write(json.dumps(line, sort_keys=True, ensure_ascii=False) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def _redact_args(args: Mapping[str, Any]) -> dict:
    out = {}
    for k, v in args.items():
        out[k] = redact_url(v) if k == "base_url" else (str(v) if isinstance(v, Path) else v)
    return out


class TranscriptReader:
    """A transcript read back: ``run`` (run.json), ``entries`` (the lines, in
    order) and a cursor ``next_entry()`` shared by every ``ReplayPlanner``
    of a replay."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        try:
            self.run = json.loads((self.path / RUN_JSON).read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"{self.path}: no readable {RUN_JSON} ({e})") from None
        if not isinstance(self.run, dict) or self.run.get("format") != FORMAT:
            raise ValueError(f"{self.path}/{RUN_JSON}: not a {FORMAT} transcript")
        self.entries: list[dict] = []
        try:
            with (self.path / LINES).open(encoding="utf-8") as fh:
                for n, line in enumerate(fh, 1):
                    if line.strip():
                        e = json.loads(line)
                        if not isinstance(e, dict) or not isinstance(e.get("response"), dict):
                            raise ValueError(f"line {n} is not a transcript entry")
                        self.entries.append(e)
        except (OSError, ValueError) as e:
            raise ValueError(f"{self.path}/{LINES}: {e}") from None
        self.cursor = 0

    @property
    def remaining(self) -> int:
        return len(self.entries) - self.cursor

    def next_entry(self) -> dict:
        if self.cursor >= len(self.entries):
            raise ReplayMismatch(f"the run asked more than the transcript's {len(self.entries)} recorded tries")
        e = self.entries[self.cursor]
        self.cursor += 1
        return e

    def image(self, sha256: str) -> bytes:
        for f in (self.path / IMAGES).glob(f"{sha256}.*"):
            return f.read_bytes()
        raise KeyError(sha256)


_BINDING_KEYS = ("observation_id", "body_id", "attempt", "round")


class ReplayClient:
    """The transport of a replay: answers each HTTP try from the transcript
    (module docstring), sharing ``reader``'s cursor across episodes."""

    def __init__(self, reader: TranscriptReader):
        self.reader = reader

    def send(self, kwargs: Mapping[str, Any], binding: Mapping[str, Any]) -> str:
        e = self.reader.next_entry()
        rec = e.get("binding") or {}
        seq = e.get("seq")
        diff = [f"{k}: recorded {rec.get(k)!r}, asked {binding.get(k)!r}" for k in _BINDING_KEYS
                if rec.get(k) != binding.get(k)]
        rmodel = (e.get("request") or {}).get("model")
        if rmodel != kwargs.get("model"):
            diff.append(f"model: recorded {rmodel!r}, asked {kwargs.get('model')!r}")
        if diff:
            raise ReplayMismatch(f"transcript entry {seq}: " + "; ".join(diff))
        r = e["response"]
        if r.get("status_code") == 200 and "text" in r:
            return r["text"] if isinstance(r["text"], str) else ""
        if r.get("status_code") is None:
            raise ConnectionFailure(str(r.get("error", "connection error")), timeout=bool(r.get("timeout")))
        raise HTTPStatusFailure(int(r["status_code"]), str(r.get("error", "")), r.get("retry_after"))


def ReplayPlanner(reader: TranscriptReader, model: str, **kwargs) -> OpenAIPlanner:  # noqa: N802 (a planner maker)
    """An ``OpenAIPlanner`` answered from a transcript (``ReplayClient``;
    module docstring): the same class, so the store a replay writes (the
    checkpoints name the planner class) equals the recorded run's. Backoff
    delays are not slept; nothing is recorded."""
    kwargs.setdefault("sleep", lambda s: None)
    kwargs.pop("transcript", None)
    return OpenAIPlanner(model, client=ReplayClient(reader), **kwargs)


# ------------------------------------------------------------------ CLI
#: ``knowbody run`` options a replay takes from the recorded arguments.
_VALUE_OPTS = ("protocol", "max_attempts", "seed", "deviation", "hardware_seed", "body", "model", "timeout",
               "max_retries", "max_tool_calls", "max_tool_rounds", "max_decision_attempts", "temperature",
               "response_format", "max_consecutive_failures", "warmup", "report_videos")
_FLAG_OPTS = ("no_images", "no_strips", "no_report")


def replay_argv(run_args: Mapping[str, Any], transcript: Path, out: Path, *, store: Path | None = None,
                overwrite: bool = False, quiet: bool = False, cache_dir: str | None = None) -> list[str]:
    """The ``knowbody run`` arguments that re-drive a recorded run from its
    transcript (``--planner replay --replay-from DIR``)."""
    argv = ["--planner", "replay", "--replay-from", str(transcript), "--out", str(out),
            "--tasks", *[str(t) for t in run_args["tasks"]], "--trials", str(run_args["trials"])]
    for k in _VALUE_OPTS:
        v = run_args.get(k)
        if v is not None:
            argv += ["--" + k.replace("_", "-"), str(v)]
    argv += ["--" + k.replace("_", "-") for k in _FLAG_OPTS if run_args.get(k)]
    if run_args.get("variant"):  # roles: the recorded variants, in order
        argv += ["--variant", *[str(v) for v in run_args["variant"]]]
    if store is not None:
        argv += ["--store", str(store)]
    if overwrite:
        argv.append("--overwrite")
    if quiet:
        argv.append("--quiet")
    if cache_dir is not None:
        argv += ["--cache-dir", cache_dir]
    return argv


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="knowbody replay",
                                description="Re-drive a `knowbody run --planner openai --transcript DIR` run from "
                                            "its transcript, with no endpoint, into a new store.")
    p.add_argument("dir", type=Path, help="transcript directory (written by knowbody run --transcript)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default DIR/replay)")
    p.add_argument("--store", type=Path, default=None, help="evidence store directory (default OUT/store)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing store (as knowbody run)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--cache-dir", default=None, help="JAX persistent compilation cache (as knowbody run)")
    args = p.parse_args(argv)
    try:
        reader = TranscriptReader(args.dir)
        run_args = reader.run["run_args"]
        rargv = replay_argv(run_args, args.dir, args.out or (args.dir / "replay"), store=args.store,
                            overwrite=args.overwrite, quiet=args.quiet, cache_dir=args.cache_dir)
    except (ValueError, KeyError, TypeError) as e:
        print(f"knowbody replay: error: {e}", file=sys.stderr)
        return 2
    from knowbody_jax import run as run_mod

    return int(run_mod.main(rargv) or 0)


if __name__ == "__main__":
    sys.exit(main())
