"""Writing episodes into the on-disk dataset format (see :mod:`egg_agent.data.schema`).

Crash safety: each episode is written whole into a temp folder beside its final place and renamed in
(``egg_agent.atomic.atomic_path``); ``meta.json`` is rewritten atomically after every episode. A writer
killed at any point leaves every completed episode readable; a new writer on the same root removes stale
temp folders, re-indexes episode folders that were renamed in but not yet listed, and continues (callers
skip work already done with :meth:`EpisodeWriter.has`). One writer per dataset at a time.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Mapping
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from egg_agent.atomic import atomic_path, write_json
from egg_agent.data import schema as S
from egg_agent.errors import DataError

_ID_RE = re.compile(rf"^\d{{{S.ID_WIDTH}}}$")


def read_meta(root: str | os.PathLike) -> dict:
    """Read and check a dataset's ``meta.json`` (plain JSON; nothing is unpickled)."""
    path = Path(root) / S.META
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path}: missing (not an egg_agent dataset)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{path}:{getattr(e, 'lineno', 1)}: not valid JSON ({e.__class__.__name__})") from None
    if not isinstance(meta, dict) or meta.get("format") != S.FORMAT:
        raise DataError(f"{path}: expected \"format\": \"{S.FORMAT}\", found {meta.get('format') if isinstance(meta, dict) else type(meta).__name__!r}")
    if int(meta.get("version", -1)) > S.VERSION:
        raise DataError(f"{path}: dataset format version {meta.get('version')} is newer than this code's {S.VERSION}")
    return meta


def summarize(episodes: list[dict]) -> dict:
    """Dataset-level fields derived from the episode list (modalities present in every episode)."""
    common = None
    for e in episodes:
        ks = set(e.get("keys", []))
        common = ks if common is None else common & ks
    common = common or set()
    sizes = {tuple(e["image_size"]) for e in episodes if e.get("image_size")}
    return {
        "num_episodes": len(episodes),
        "num_steps": int(sum(int(e["length"]) for e in episodes)),
        "modalities": S.modalities_of(common),
        "image_size": list(next(iter(sizes))) if len(sizes) == 1 else None,
    }


def _leaf_keys(td: TensorDictBase) -> list:
    return list(td.keys(include_nested=True, leaves_only=True))


def prepare_episode(td: TensorDictBase, ep_id: int, image_size: tuple[int, int] | None = None) -> TensorDict:
    """Check an episode against the schema and return a contiguous CPU copy with the schema's dtypes,
    ``"episode"`` set to ``ep_id`` and end flags filled in where absent (terminated = done, or the last
    step; done = terminated | truncated; a last step that is not done is marked truncated). Non-tensor entries are dropped (they would need pickling)."""
    if not isinstance(td, TensorDictBase) or td.batch_dims != 1 or td.batch_size[0] < 1:
        raise ValueError(f"an episode is a TensorDict with batch size [T], T >= 1; got {getattr(td, 'batch_size', type(td))}")
    td = td.to("cpu")
    T = td.batch_size[0]
    out = TensorDict({}, batch_size=[T])
    for key in _leaf_keys(td):
        v = td.get(key)
        if not isinstance(v, torch.Tensor):
            continue
        out.set(key, v.contiguous().clone())
    for key, width in S.WIDTHS.items():
        if key in (S.JOINT, S.ACTION) and key not in out.keys(include_nested=True):
            raise DataError(f"episode: missing required key {S.key_str(key)}")
        if key in out.keys(include_nested=True):
            v = out.get(key)
            if v.shape != (T, width):
                raise DataError(f"episode: {S.key_str(key)} expected shape [{T}, {width}], found {list(v.shape)}")
            v = v.to(torch.float32)
            if not torch.isfinite(v).all():
                raise DataError(f"episode: non-finite value in {S.key_str(key)}")
            out.set(key, v)
    for view in S.VIEWS:
        k = S.image_key(view)
        if k in out.keys(include_nested=True):
            v = out.get(k)
            if v.dtype != torch.uint8 or v.dim() != 4 or v.shape[1] != 3:
                raise DataError(f"episode: {S.key_str(k)} expected uint8 [T, 3, H, W], found {v.dtype} {list(v.shape)}")
            if image_size is not None and tuple(v.shape[-2:]) != tuple(image_size):
                raise DataError(f"episode: {S.key_str(k)} is {v.shape[-2]}x{v.shape[-1]}, the dataset stores {image_size[0]}x{image_size[1]}")
        k = S.feature_key(view)
        if k in out.keys(include_nested=True):
            out.set(k, out.get(k).to(torch.float32))
    last = torch.zeros(T, 1, dtype=torch.bool)
    last[-1] = True
    for key in S.FLAGS:
        if key in out.keys(include_nested=True):
            out.set(key, out.get(key).to(torch.bool).reshape(T, 1))
    have = set(out.keys(include_nested=True))
    if S.TERMINATED not in have:
        out.set(S.TERMINATED, out.get(S.DONE).clone() if S.DONE in have else last.clone())
    if S.TRUNCATED not in have:
        out.set(S.TRUNCATED, torch.zeros(T, 1, dtype=torch.bool))
    if S.DONE not in have:
        out.set(S.DONE, out.get(S.TERMINATED) | out.get(S.TRUNCATED))
    if not out.get(S.DONE)[-1].item():  # a stored episode ends at its last step: mark it truncated there
        out.set(S.TRUNCATED, out.get(S.TRUNCATED) | last)
        out.set(S.DONE, out.get(S.DONE) | last)
    out.set(S.EPISODE, torch.full((T,), int(ep_id), dtype=torch.int64))
    return out


def _episode_entry(td: TensorDict, ep_id: int, rel_path: str, meta: Mapping) -> dict:
    keys = sorted(S.key_str(k) for k in _leaf_keys(td))
    img = None
    for view in S.VIEWS:
        k = S.image_key(view)
        if k in td.keys(include_nested=True):
            img = list(td.get(k).shape[-2:])
    entry = {"id": int(ep_id), "path": rel_path, "length": int(td.batch_size[0]), "keys": keys, "image_size": img}
    for k, v in meta.items():
        if k not in entry:
            entry[k] = v
    json.dumps(entry)  # must be plain JSON (raises TypeError otherwise)
    return entry


class EpisodeWriter:
    """Append whole episodes to a dataset directory (created if needed), resumably.

    >>> w = EpisodeWriter("data/demos")
    >>> for key in plan:
    ...     if w.has(key):
    ...         continue              # done by an earlier, interrupted run
    ...     td = run_episode(key)     # TensorDict [T] in the schema
    ...     w.append(td, {"key": key, "source": "sim", "ingredient": "plain", "heat": 190, "seed": 3})

    ``image_size``: if given, images must be that size (H, W) (an int means square). ``extra``: fields
    stored at the top level of ``meta.json`` (e.g. the collection's config).
    """

    def __init__(self, root: str | os.PathLike, image_size: int | tuple[int, int] | None = None,
                 source: str = "sim", extra: Mapping | None = None):
        self.root = Path(root)
        self.episodes_dir = self.root / S.EPISODES_DIR
        self.episodes_dir.mkdir(parents=True, exist_ok=True)
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        self.image_size = tuple(image_size) if image_size is not None else None
        self.source = source
        self._remove_stale()
        self.meta = self._reconcile(dict(extra or {}))
        if self.image_size is None and self.meta.get("image_size"):
            self.image_size = tuple(self.meta["image_size"])
        self._write_meta()

    # -- resume support --
    def _remove_stale(self) -> None:
        """Temp folders/files of a killed writer (``.NAME.*.tmp``, see ``atomic_path``)."""
        for parent in (self.episodes_dir, self.root):
            for p in parent.iterdir():
                if p.name.startswith(".") and p.name.endswith(".tmp"):
                    shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)

    def _reconcile(self, extra: dict) -> dict:
        meta_path = self.root / S.META
        old = read_meta(self.root) if meta_path.exists() else {}
        external = [e for e in old.get("episodes", []) if e.get("external")]
        local = {}
        for p in sorted(self.episodes_dir.iterdir()):
            if p.is_dir() and _ID_RE.match(p.name) and (p / S.EPISODE_META).exists():
                entry = json.loads((p / S.EPISODE_META).read_text())
                local[int(entry["id"])] = entry
        episodes = sorted(external + list(local.values()), key=lambda e: int(e["id"]))
        meta = {k: v for k, v in old.items() if k not in ("episodes",)}
        meta.update(extra)
        meta.update({"format": S.FORMAT, "version": S.VERSION, "episodes": episodes})
        return meta

    def _write_meta(self) -> None:
        self.meta.update(summarize(self.meta["episodes"]))
        if self.image_size is not None:
            self.meta["image_size"] = list(self.image_size)
        write_json(self.root / S.META, self.meta)

    def done_keys(self) -> set[str]:
        return {e["key"] for e in self.meta["episodes"] if e.get("key") is not None}

    def has(self, key: str) -> bool:
        return key in self.done_keys()

    def __len__(self) -> int:
        return len(self.meta["episodes"])

    @property
    def next_id(self) -> int:
        return 1 + max((int(e["id"]) for e in self.meta["episodes"]), default=-1)

    # -- writing --
    def append(self, td: TensorDictBase, meta: Mapping | None = None) -> int:
        """Write one episode (TensorDict [T]) with its metadata; returns its id."""
        meta = dict(meta or {})
        meta.setdefault("source", self.source)
        if meta.get("key") is not None and self.has(meta["key"]):
            raise ValueError(f"episode key {meta['key']!r} already in {self.root}")
        ep_id = self.next_id
        td = prepare_episode(td, ep_id, self.image_size)
        name = S.episode_dirname(ep_id)
        entry = _episode_entry(td, ep_id, f"{S.EPISODES_DIR}/{name}", meta)
        with atomic_path(self.episodes_dir / name) as tmp:
            td.memmap(prefix=tmp)
            # inside the temp folder: becomes visible only with the folder's rename
            (Path(tmp) / S.EPISODE_META).write_text(json.dumps(entry, indent=1) + "\n")
        del td
        if self.image_size is None and entry["image_size"]:
            self.image_size = tuple(entry["image_size"])
        self.meta["episodes"].append(entry)
        self._write_meta()
        return ep_id

    def append_reference(self, episode_dir: str | os.PathLike, entry: Mapping) -> int:
        """List an episode stored elsewhere (another dataset, read in place) under a new id."""
        ep_id = self.next_id
        e = dict(entry)
        e.update({"id": ep_id, "path": str(Path(episode_dir).resolve()), "external": True,
                  "origin_id": entry.get("id")})
        if self.image_size and e.get("image_size") and tuple(e["image_size"]) != self.image_size:
            raise DataError(f"{episode_dir}: images are {e['image_size'][0]}x{e['image_size'][1]}, "
                            f"expected {self.image_size[0]}x{self.image_size[1]} (data.image_size)")
        if self.image_size is None and e.get("image_size"):
            self.image_size = tuple(e["image_size"])
        self.meta["episodes"].append(e)
        self._write_meta()
        return ep_id

    def set_fields(self, **fields) -> None:
        """Set top-level ``meta.json`` fields (written atomically)."""
        self.meta.update(fields)
        self._write_meta()

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
