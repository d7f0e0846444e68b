"""An output folder fgloc writes into: it knows its own outputs, removes only those, refuses
to overwrite what it did not write, and is held by one run at a time.

- `DIR/.fgloc-outputs.jsonl` (the manifest) lists every file and folder fgloc created in DIR,
  one JSON line each (`{"path": "tum/a.tum", "group": "estimates"}`), appended *before* the
  file is created, so a kill at any moment leaves nothing of fgloc's unlisted. A run rewrites
  it atomically (temporary file, rename) when it starts, with what is left of earlier runs.
- A run names the *groups* it writes (`Product`: a group and the names it owns in DIR). At its
  start every entry of those groups the manifest lists is removed (a listed folder only once
  empty), and then nothing else: a user's file stays untouched.
- A run refuses (`UnsafeOutputError`, exit code 2) before touching anything: a file or folder
  with one of its output names that no manifest lists, and an input that sits at a path it
  would write or remove, or inside a folder fgloc made in DIR (`tum/`, a log's folder).
  An input elsewhere in DIR (`fgloc track D/log.jsonl --out D`) is allowed.
- `DIR/.fgloc.lock` is locked (`flock`) for the whole run: a second run on DIR says so and
  exits (`FolderInUseError`, exit code 2). The kernel drops the lock when the process ends,
  however it ends. In one process the lock is shared (the recording and the run's outputs
  take it both), and let go when the last holder closes it.
"""

from __future__ import annotations

import fcntl
import fnmatch
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from fgloc.core.errors import FolderInUseError, OutputError, UnsafeOutputError
from fgloc.io.names import FOLDER_FILES, LOCK_NAME, MANIFEST_NAME, Product

_declared: list[Path] = []  # the inputs of this process's command (`declare_inputs`)


def declare_inputs(*paths: Path | str | None) -> None:
    """The files a command reads (its logs, --config, --truth, --mapping): every output
    folder opened after this refuses to replace them. Each command sets its own, and clears
    them (no paths) when it ends."""
    _declared[:] = [Path(p) for p in paths if p is not None]


_LOCKS: dict[Path, _Lock] = {}  # this process's locks, by resolved folder


class _Lock:
    """One process's `flock` on a folder, shared by every holder in the process."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / LOCK_NAME
        try:
            self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as err:
            raise OutputError(f"cannot use output folder {folder}: {err}") from err
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self.fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(self.fd)
            raise FolderInUseError(
                f"{folder} is in use by another fgloc run (pid {holder}): wait for it to end, "
                "or choose another --out"
            ) from None
        except OSError as err:  # a file system without locks: no run is safe there
            os.close(self.fd)
            raise OutputError(f"cannot lock output folder {folder}: {err}") from err
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, f"{os.getpid()}\n".encode(), 0)
        self.users = 0

    @classmethod
    def take(cls, folder: Path) -> _Lock:
        key = folder.resolve()
        lock = _LOCKS.get(key)
        if lock is None:
            lock = _LOCKS[key] = _Lock(folder)
        lock.users += 1
        return lock

    def give_back(self) -> None:
        self.users -= 1
        if self.users == 0:
            for key, lock in list(_LOCKS.items()):
                if lock is self:
                    del _LOCKS[key]
            os.close(self.fd)  # the pid stays in the file: harmless, and no race


class OutputFolder:
    """DIR, locked, with its manifest: `open()` once per run, `add()` before each new file,
    `close()` at the end."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.entries: dict[str, str] = {}
        self._lock: _Lock | None = None
        self._journal: int | None = None

    def open(self, products: Sequence[Product], inputs: Iterable[Path | str] = ()) -> None:
        """Take the lock, check (refusing before anything is touched), then remove the
        earlier outputs of `products`' groups and rewrite the manifest."""
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise OutputError(f"cannot use output folder {self.path}: {err}") from err
        lock_was_there = os.path.lexists(self.path / LOCK_NAME)
        self._lock = _Lock.take(self.path)
        try:
            self.entries = read_manifest(self.path)
            stale = self._stale(products)
            self._check_inputs(products, stale, [*inputs, *_declared])
            self._check_unlisted(products)
        except UnsafeOutputError:
            # refused before touching anything: the lock file this call made goes too
            if not lock_was_there and self._lock.users == 1:
                (self.path / LOCK_NAME).unlink(missing_ok=True)
            self.close()
            raise
        except BaseException:
            self.close()
            raise
        try:
            self._remove(stale)
            self._rewrite_manifest()
        except BaseException:
            self.close()
            raise

    def add(self, relpath: str, group: str) -> None:
        """List `relpath` (`/`-separated, inside DIR) as fgloc's, before it is created."""
        if self.entries.get(relpath) == group:
            return
        self.entries[relpath] = group
        line = json.dumps({"path": relpath, "group": group}, ensure_ascii=False) + "\n"
        if self._journal is None:
            raise OutputError(f"{self.path}: output folder not open")
        try:
            os.write(self._journal, line.encode())
        except OSError as err:
            raise OutputError(f"cannot write {self.path / MANIFEST_NAME}: {err}") from err

    def close(self) -> None:
        if self._journal is not None:
            os.close(self._journal)
            self._journal = None
        if self._lock is not None:
            self._lock.give_back()
            self._lock = None

    def _stale(self, products: Sequence[Product]) -> list[str]:
        """The manifest's entries of these groups, and its entries at these names."""
        groups = {p.group for p in products}
        return [
            rel
            for rel, group in self.entries.items()
            if group in groups or any(_owns(p, rel) for p in products)
        ]

    def _check_inputs(
        self, products: Sequence[Product], stale: list[str], inputs: Iterable[Path | str]
    ) -> None:
        root = self.path.resolve()
        own_folders = {r for r in self.entries if "/" not in r and (self.path / r).is_dir()}
        for given in inputs:
            path = Path(given).resolve()
            if not path.is_relative_to(root) or path == root:
                continue
            rel = path.relative_to(root).as_posix()
            top = rel.split("/")[0]
            owned = any(_owns(p, rel) for p in products) or rel in stale
            inside = next((f for f in own_folders if rel.startswith(f + "/")), None)
            if inside is None and owned and "/" in rel:
                inside = top
            if inside is not None:
                raise UnsafeOutputError(
                    f"the input {given} is inside {self.path / inside}, a folder fgloc writes "
                    "in: move it out, or choose another --out"
                )
            if owned:
                raise UnsafeOutputError(
                    f"the input {given} is where this run writes its output: move it, or "
                    "choose another --out"
                )

    def _check_unlisted(self, products: Sequence[Product]) -> None:
        for name in _top_names(self.path):
            if name in self.entries or not any(_owns(p, name) for p in products):
                continue
            raise UnsafeOutputError(
                f"{self.path / name} was not written by fgloc and this run would replace it: "
                "move it, or choose another --out"
            )
        for product in products:
            for folder in product.folders:
                self._check_folder(folder)

    def _check_folder(self, folder: str) -> None:
        """A folder of fgloc's may hold a user's files (left as they are), but none with a
        name the run could write there."""
        pattern = FOLDER_FILES.get(folder, "*")
        for name in _top_names(self.path / folder):
            rel = f"{folder}/{name}"
            if rel not in self.entries and fnmatch.fnmatchcase(name, pattern):
                raise UnsafeOutputError(
                    f"{self.path / rel} was not written by fgloc and this run could write "
                    "there: move it, or choose another --out"
                )

    def _remove(self, stale: list[str]) -> None:
        """Files first, then folders deepest first, each only if empty."""
        root = self.path.resolve()
        stale = [r for r in stale if (self.path / r).parent.resolve() == (root / r).parent]
        try:  # (a listed path under a link that leaves DIR is never followed)
            for rel in stale:
                path = self.path / rel
                if path.is_symlink() or path.is_file():
                    path.unlink()
                elif path.is_dir() and (path / MANIFEST_NAME).exists():
                    _remove_folder(path)  # a log's own output folder, by its own manifest
            for rel in sorted(stale, key=lambda r: -r.count("/")):
                path = self.path / rel
                if path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
                    path.rmdir()
        except OSError as err:
            raise OutputError(
                f"cannot remove fgloc's earlier outputs in {self.path}: {err}"
            ) from err
        for rel in stale:
            if not os.path.lexists(self.path / rel):
                del self.entries[rel]

    def _rewrite_manifest(self) -> None:

        lines = [
            json.dumps({"path": r, "group": g}, ensure_ascii=False) + "\n"
            for r, g in self.entries.items()
        ]
        write_text_atomic(self.path / MANIFEST_NAME, "".join(lines))
        try:
            flags = os.O_WRONLY | os.O_APPEND | os.O_NOFOLLOW
            self._journal = os.open(self.path / MANIFEST_NAME, flags)
        except OSError as err:
            raise OutputError(f"cannot write {self.path / MANIFEST_NAME}: {err}") from err


def _owns(product: Product, rel: str) -> bool:
    top = rel.split("/")[0]
    return any(fnmatch.fnmatchcase(top, name) for name in product.names)


def _top_names(folder: Path) -> list[str]:
    try:
        return sorted(os.listdir(folder))
    except FileNotFoundError:
        return []
    except OSError as err:
        raise OutputError(f"cannot read output folder {folder}: {err}") from err


def read_manifest(folder: Path) -> dict[str, str]:
    """The entries `folder`'s manifest lists (path -> group); a torn last line (a kill in
    its write) is left out; a listed path that leaves DIR is never believed."""
    try:
        text = (folder / MANIFEST_NAME).read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return {}
    except OSError as err:
        raise OutputError(f"cannot read {folder / MANIFEST_NAME}: {err}") from err
    entries: dict[str, str] = {}
    for line in text.splitlines():
        try:
            row = json.loads(line)
            rel, group = str(row["path"]), str(row["group"])
        except (ValueError, KeyError, TypeError):
            continue
        parts = rel.split("/")
        if rel and "\0" not in rel and not any(p in ("", ".", "..") for p in parts):
            entries[rel] = group
    return entries


def _remove_folder(folder: Path) -> None:
    """Remove what `folder`'s own manifest lists, then (nothing else left) the manifest, its
    lock and the folder; a user's file keeps the folder and a manifest of what is left."""
    inner = OutputFolder(folder)
    inner._lock = _Lock.take(folder)
    try:
        inner.entries = read_manifest(folder)
        inner._remove(list(inner.entries))
        if any(n not in (MANIFEST_NAME, LOCK_NAME) for n in _top_names(folder)):
            inner._rewrite_manifest()
            return
        (folder / MANIFEST_NAME).unlink(missing_ok=True)
    finally:
        inner.close()
    (folder / LOCK_NAME).unlink(missing_ok=True)
    folder.rmdir()


def write_text_atomic(path: Path, text: str) -> None:
    """Replace `path` with `text` so that a reader sees the old file or the new, never half."""
    write_bytes_atomic(path, text.encode("utf-8"))


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Replace `path` with `data` so that a reader sees the old file or the new, never half."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o644)
        with open(fd, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except OSError as err:
        raise OutputError(f"cannot write {path}: {err}") from err
