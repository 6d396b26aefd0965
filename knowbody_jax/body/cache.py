"""B0 cache: a published B0 for the same robot instance, seed and code is
reused instead of re-initialized (issue #18, "No compile after start").

Paper: section "Body Representation and Initialization" (B0 = C(tau_0, H)
from one off-task trajectory). The initialization records tau_0 into E,
fits and publishes: about a minute, the same result every time for the same
hardware H, seed and code. The cache keeps the store that initialization
wrote and hands a copy to the next run, so the copy's evidence chain is the
original one, record for record (every hash, the registry journal and its
anchors), and ``knowbody evidence verify`` checks it as it would a fresh B0.

Key (``b0_key``): sha256 of the canonical JSON of

* ``hardware``: the robot instance - ``sim.hardware.HardwareSample.digest()``
  where the caller has one, else a plain string or mapping (canonical JSON);
* ``config``: ``body.init.InitConfig`` (seed, camera modes, survey, noise);
* ``assets``: sha256 of the MJCF files (``sim.assets.ASSET_DIR/*.xml``);
* ``code``: the package version, ``CODE_VERSION`` (bump it when a change
  must invalidate every entry), a sha256 of the source of the modules B0
  depends on (``SOURCE_PACKAGES``: body, estimators, kinematics, sim, store,
  and the package's top-level modules), and the jax / jaxlib / mujoco /
  numpy versions and the x64 flag (the fit's numbers depend on them).

Layout: ``ROOT/<key>/ENTRY.json`` (format, key, the key parts, body and
knowledge ids, the evidence and registry heads, the InitResult fields) and
``ROOT/<key>/store/`` (the store as initialization left it, B0 only). ROOT
is ``cache_root()``: ``$KNOWBODY_B0_CACHE``, else ``~/.cache/knowbody-jax/b0``;
a run passes its own.

A hit is checked before use: the entry parses, is this format and version,
carries this key, and its store verifies (``store.verify_store``, full)
ending exactly at the recorded evidence and registry heads with the
recorded body published. Anything else (a truncated copy, an edited
record, another key's files) is refused with the reason, removed, and B0
rebuilt and cached again. Entries are written to a temporary directory and
renamed into place, so a crashed or concurrent writer never leaves a
half-written entry under a key; concurrent lookups of one key (the
ablation's workers on the level-none instances) wait on a lock file
(``fcntl.flock``), so B0 is recorded once and the others copy it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import fcntl
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["CODE_VERSION", "ENTRY_FORMAT", "SOURCE_PACKAGES", "CacheLookup", "cache_root", "b0_key", "key_parts",
           "hardware_digest", "assets_digest", "source_digest", "check_entry", "get_or_init", "lookup"]

CODE_VERSION = "b0-cache/1"
ENTRY_FORMAT = "knowbody-b0-cache"
ENTRY_VERSION = 1
ENTRY_FILE = "ENTRY.json"
CACHE_ENV = "KNOWBODY_B0_CACHE"
#: Subpackages whose source enters the key (what B0's recording and fit run).
SOURCE_PACKAGES = ("body", "estimators", "kinematics", "sim", "store")
_PKG = Path(__file__).resolve().parents[1]


def cache_root(cache_dir: str | os.PathLike | None = None) -> Path:
    """The cache directory: ``cache_dir`` when given, else ``$KNOWBODY_B0_CACHE``,
    else ``~/.cache/knowbody-jax/b0``."""
    if cache_dir:
        return Path(cache_dir)
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / ".cache" / "knowbody-jax" / "b0"


def _canonical(x: Any) -> str:
    from knowbody_jax.wire import jsonable

    return json.dumps(jsonable(x, unknown="str"), sort_keys=True, separators=(",", ":"), allow_nan=False)


def _sha(text: str | bytes) -> str:
    return hashlib.sha256(text.encode() if isinstance(text, str) else text).hexdigest()


def hardware_digest(hardware: Any) -> str:
    """The robot instance's digest: ``hardware.digest()`` when it has one
    (``sim.hardware.HardwareSample``), a string as given, a mapping as the
    sha256 of its canonical JSON. None (no hardware sample: the declared
    simulated FR3) is the string ``"declared"``."""
    if hardware is None:
        return "declared"
    digest = getattr(hardware, "digest", None)
    if callable(digest):
        return str(digest())
    if isinstance(hardware, str):
        if not hardware:
            raise ValueError("the hardware key is an empty string")
        return hardware
    if isinstance(hardware, Mapping):
        return _sha(_canonical(dict(hardware)))
    raise TypeError(f"hardware key must be a HardwareSample, str or mapping, got {type(hardware).__name__}")


def assets_digest(asset_dir: str | os.PathLike | None = None) -> str:
    """sha256 over the MJCF files (name and bytes, sorted by name)."""
    from knowbody_jax.sim.assets import ASSET_DIR

    root = Path(asset_dir) if asset_dir is not None else ASSET_DIR
    h = hashlib.sha256()
    files = sorted(root.glob("*.xml"))
    if not files:
        raise FileNotFoundError(f"no MJCF files (*.xml) in {root}")
    for f in files:
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def source_digest() -> str:
    """sha256 over the source of ``SOURCE_PACKAGES`` and the package's
    top-level modules (relative path and bytes, sorted)."""
    h = hashlib.sha256()
    files = sorted([*_PKG.glob("*.py")] + [f for p in SOURCE_PACKAGES for f in (_PKG / p).rglob("*.py")])
    for f in files:
        h.update(str(f.relative_to(_PKG)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def key_parts(hardware: Any, config) -> dict:
    """The parts of the key (module docstring), JSON-ready."""
    from importlib import metadata

    import knowbody_jax

    def ver(name):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    import jax

    cfg = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else config
    return {"hardware": hardware_digest(hardware), "config": cfg, "assets": assets_digest(),
            "code": {"package": knowbody_jax.__version__, "code_version": CODE_VERSION, "source": source_digest(),
                     "jax": ver("jax"), "jaxlib": ver("jaxlib"), "mujoco": ver("mujoco"), "numpy": ver("numpy"),
                     "x64": bool(jax.config.jax_enable_x64)}}


def b0_key(hardware: Any, config) -> str:
    """sha256 of the canonical JSON of ``key_parts``."""
    return _sha(_canonical(key_parts(hardware, config)))


@dataclasses.dataclass
class CacheLookup:
    """What ``lookup`` did: ``hit``; ``key``; ``entry`` (its directory);
    ``refused`` (why an existing entry was not used, else None); ``seconds``
    (the whole call: check and copy on a hit, initialization and caching on
    a miss); ``result`` (the InitResult)."""

    result: Any
    hit: bool
    key: str
    entry: Path
    refused: str | None
    seconds: float


def _read_entry(entry: Path) -> dict:
    meta = json.loads((entry / ENTRY_FILE).read_text())
    if not isinstance(meta, dict):
        raise ValueError(f"{ENTRY_FILE} is not a JSON object")
    return meta


def check_entry(entry: str | os.PathLike, key: str) -> str | None:
    """Why the cache entry at ``entry`` cannot serve ``key`` (None when it can)."""
    from knowbody_jax.store import Store, verify_store

    entry = Path(entry)
    try:
        meta = _read_entry(entry)
    except FileNotFoundError:
        return f"entry {entry} has no {ENTRY_FILE}"
    except (OSError, ValueError) as e:
        return f"entry {entry}: {ENTRY_FILE} does not parse ({e})"
    if meta.get("format") != ENTRY_FORMAT or meta.get("version") != ENTRY_VERSION:
        return (f"entry {entry} is format {meta.get('format')!r} version {meta.get('version')!r}, not "
                f"{ENTRY_FORMAT!r} version {ENTRY_VERSION}")
    if meta.get("key") != key:
        return f"entry {entry} belongs to key {str(meta.get('key'))[:16]}..., not {key[:16]}... (a foreign entry)"
    rep = verify_store(entry / "store", "full", expected_head=meta.get("evidence_head"),
                       expected_registry_head=meta.get("registry_head"))
    if not rep.ok:
        return f"entry {entry}: its store fails verification: {rep.message}"
    with Store.open(entry / "store") as s:
        head = s.registry.head()
    if head is None or head[0] != meta.get("body_id"):
        return f"entry {entry}: the published body is {None if head is None else head[0]}, not {meta.get('body_id')}"
    return None


def _result_json(r) -> dict:
    from knowbody_jax.wire import jsonable

    return jsonable({"body_id": r.body_id, "knowledge_id": r.knowledge_id, "response_stats": r.response_stats,
                     "fingertip": r.fingertip, "record_counts": r.record_counts,
                     "observation_ids": list(r.observation_ids),
                     "transition_record_ids": list(r.transition_record_ids)}, unknown="str")


def _result_of(store, meta: dict):
    """The InitResult of a cached B0 (the body read from the copied store)."""
    from knowbody_jax.body.init import InitResult

    d = meta["init"]
    body = store.registry.get_body(d["body_id"])
    return InitResult(d["body_id"], d["knowledge_id"], body, body.provenance, dict(d["response_stats"]),
                      dict(d["fingertip"]), dict(d["record_counts"]), tuple(d["observation_ids"]),
                      tuple(d["transition_record_ids"]))


def _copy_store(src: Path, dst: Path) -> None:
    """The store files of ``src`` into ``dst`` (created, or one without store files)."""
    from knowbody_jax.store.facade import STORE_FILES, STORE_MARKER

    dst.mkdir(parents=True, exist_ok=True)
    for name in STORE_FILES:
        if name == STORE_MARKER:
            continue
        p = src / name
        if p.is_dir():
            shutil.copytree(p, dst / name)
        elif p.is_file():
            shutil.copy2(p, dst / name)
    shutil.copy2(src / STORE_MARKER, dst / STORE_MARKER)  # the marker last, as the store writes it


def _fresh_dir_problem(store_dir: Path) -> str | None:
    """Why B0 cannot go into ``store_dir`` (a new store: no store files there;
    other files are left alone, as ``Store.open(create=True)`` does)."""
    from knowbody_jax.store.facade import STORE_FILES

    if store_dir.exists() and not store_dir.is_dir():
        return f"{store_dir} is a file: B0 goes into a new store directory"
    held = [n for n in STORE_FILES if (store_dir / n).exists()]
    if held:
        return f"{store_dir} already holds store files ({', '.join(held)}): B0 goes into a new store"
    return None


def lookup(store_dir: str | os.PathLike, hardware: Any, config=None, init_fn: Callable | None = None, *,
           cache_dir: str | os.PathLike | None = None, on_refuse: Callable[[str], None] | None = None) -> CacheLookup:
    """``get_or_init`` with the details (``CacheLookup``)."""
    from knowbody_jax.body.init import InitConfig, initialize_body

    t0 = time.perf_counter()
    config = InitConfig() if config is None else config
    init_fn = initialize_body if init_fn is None else init_fn
    store_dir = Path(store_dir)
    why = _fresh_dir_problem(store_dir)
    if why:
        raise ValueError(why)
    key = b0_key(hardware, config)
    root = cache_root(cache_dir)
    with _key_lock(root, key):  # concurrent misses of one key (ablation workers): one records, the others copy
        return _lookup_locked(store_dir, hardware, config, init_fn, key, root, on_refuse, t0)


@contextlib.contextmanager
def _key_lock(root: Path, key: str):
    """An exclusive advisory lock (``fcntl.flock``) on ``root/.lock-<key>``
    for the check / record / put of one key; released when the holder
    exits, also when it crashes."""
    root.mkdir(parents=True, exist_ok=True)
    with open(root / f".lock-{key[:32]}", "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _lookup_locked(store_dir: Path, hardware, config, init_fn, key: str, root: Path, on_refuse, t0: float):
    from knowbody_jax.store import Store

    entry = root / key
    refused = None
    if entry.exists():
        refused = check_entry(entry, key)
        if refused is None:
            meta = _read_entry(entry)
            _copy_store(entry / "store", store_dir)
            with Store.open(store_dir) as s:  # verified on open
                res = _result_of(s, meta)
            return CacheLookup(res, True, key, entry, None, time.perf_counter() - t0)
        if on_refuse is not None:
            on_refuse(refused)
        shutil.rmtree(entry, ignore_errors=True)  # our own entry (named by the key under the cache root)
    with Store.open(store_dir, create=True) as s:
        res = init_fn(s, config)
        ev_seq, ev_head = s.evidence.head()
        reg_head = s.registry.journal_head()[1]
    _put(root, key, store_dir, res, ev_head, ev_seq, reg_head, hardware, config)
    return CacheLookup(res, False, key, entry, refused, time.perf_counter() - t0)


def _put(root: Path, key: str, store_dir: Path, res, ev_head, ev_seq, reg_head, hardware, config) -> None:
    """Copy the initialized store into the cache under ``key`` (atomic rename)."""
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".tmp-{key[:16]}-{os.getpid()}-{time.time_ns()}"
    try:
        _copy_store(store_dir, tmp / "store")
        meta = {"format": ENTRY_FORMAT, "version": ENTRY_VERSION, "key": key, "parts": key_parts(hardware, config),
                "body_id": res.body_id, "knowledge_id": res.knowledge_id, "evidence_head": ev_head,
                "evidence_seq": ev_seq, "registry_head": reg_head, "init": _result_json(res),
                "created_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "source_store": str(store_dir)}
        (tmp / ENTRY_FILE).write_text(json.dumps(meta, indent=1, allow_nan=False))
        try:
            os.rename(tmp, root / key)
        except OSError:  # another writer cached the same key first: keep theirs
            pass
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def get_or_init(store_dir: str | os.PathLike, hardware_key: Any, config=None, init_fn: Callable | None = None, *,
                cache_dir: str | os.PathLike | None = None,
                on_refuse: Callable[[str], None] | None = None) -> tuple[Any, bool]:
    """B0 in the new store ``store_dir`` (absent, or a directory without store files):
    a verified copy of the cached store for the key of (``hardware_key``,
    ``config``, the assets, the code) when there is one (hit), else
    ``init_fn(store, config)`` (default ``body.init.initialize_body``) on a
    new store there, then cached (miss). A cached entry that fails its
    checks is refused (``on_refuse(reason)``), removed and rebuilt.

    Returns (InitResult, hit). The store is closed on return; open it with
    ``Store.open(store_dir)`` and append the run after B0.
    """
    r = lookup(store_dir, hardware_key, config, init_fn, cache_dir=cache_dir, on_refuse=on_refuse)
    return r.result, r.hit
