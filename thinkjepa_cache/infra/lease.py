"""One writer at a time: a lease on a store (build, upgrade) or a run folder (fit, a grid cell).

A lease is a folder of numbered records, `<target>.lease/0000000001.json` beside a store (outside it,
so Zarr readers never meet it) or `<run>/.lease/` in a run folder. The highest number is the current
lease; each record says who holds it (owner id, host, pid and its start time, command) and when it last
beat. Taking the lease is the *exclusive creation* of the next number: a conditional put
(`If-None-Match: *`) on object storage, a hard link (fails if the name exists) locally. Of two writers
racing for the same number exactly one wins, so a takeover of a stale lease is as safe as a first
acquisition. A record is stale when its process is gone (same host: the pid is dead or was reused) or
its heartbeat is older than `stale_after`. A holder that finds a higher number than its own has lost the
lease (it was presumed dead) and must stop before its next commit: `check()` is that fence.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
import time
import uuid
from dataclasses import dataclass

from .errors import RuntimeFailure, UserError, storage_problem
from .jsonio import atomic_write

HEARTBEAT_S = 10.0
STALE_S = float(os.environ.get("THINKJEPA_LEASE_STALE_S", "120"))  # a heartbeat older than this: presumed dead
KEEP = 4  # older records kept for the audit trail


class Busy(RuntimeFailure):
    """The target is held by another live writer."""


def _stat(pid: int) -> list[str]:
    """/proc/<pid>/stat after the command name (Linux): [state, ppid, ...]; [] where there is none."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()
    except OSError:
        return []


def _started(fields: list[str]) -> str:
    """The process's start time in clock ticks since boot (from its stat fields), to tell a reused pid
    from its holder."""
    return fields[19] if len(fields) > 19 else ""


def _alive(pid: int, start: str) -> bool:
    """Whether the holder process still runs: not gone, not a zombie (killed, not yet reaped by its
    parent, e.g. a dask worker's nanny), and not another process that reuses its pid."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    fields = _stat(pid)
    if fields and fields[0] in ("Z", "X"):
        return False
    now = _started(fields)
    return not (start and now and now != start)


def _command() -> str:
    """This process's command line as the user typed it (`python -m thinkjepa_cache` shows as thinkjepa-cache)."""
    prog = os.path.basename(sys.argv[0]) if sys.argv else "python"
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if prog == "__main__.py" and spec is not None:
        prog = spec.name.removesuffix(".__main__").replace("_", "-")
    return " ".join([prog, *sys.argv[1:]])[:300]


@dataclass
class LeaseState:
    number: int
    doc: dict


class _Folder:
    """The few operations a lease needs, on a local folder or any fsspec URL."""

    def __init__(self, loc: str):
        if loc.startswith("process://"):  # a store held in this process (store/core.py): its lease in fsspec's memory
            loc = "memory://thinkjepa-process-leases/" + loc.removeprefix("process://")
        self.url = "://" in loc and not loc.startswith("file://")
        self.loc = loc.removeprefix("file://").rstrip("/")
        if self.url:
            import fsspec

            self.fs, self.path = fsspec.core.url_to_fs(self.loc)
        else:
            os.makedirs(self.loc, exist_ok=True)

    def names(self) -> list[str]:
        if self.url:
            self.fs.invalidate_cache(self.path)
            try:
                return sorted(p.rsplit("/", 1)[-1] for p in self.fs.ls(self.path, detail=False))
            except FileNotFoundError:
                return []
        return sorted(n for n in os.listdir(self.loc) if not n.startswith("."))

    def read(self, name: str) -> dict | None:
        try:
            raw = self.fs.cat_file(f"{self.path}/{name}") if self.url else open(f"{self.loc}/{name}", "rb").read()
            return json.loads(raw)
        except (FileNotFoundError, ValueError):
            return None

    def create(self, name: str, doc: dict) -> bool:
        """Exclusive creation with the full content: False when the name already exists."""
        data = json.dumps(doc).encode()
        if self.url:
            try:
                self.fs.pipe_file(f"{self.path}/{name}", data, mode="create")
                return True
            except FileExistsError:
                return False
            except (TypeError, NotImplementedError):
                raise UserError(f"{self.loc}: this filesystem has no exclusive create, so a single writer cannot be "
                                "enforced; use a local path or S3-compatible storage") from None
        tmp = f"{self.loc}/.{name}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
        with open(tmp, "wb") as f:
            f.write(data)
        try:
            os.link(tmp, f"{self.loc}/{name}")  # atomic, and fails if the name exists
            return True
        except FileExistsError:
            return False
        finally:
            os.unlink(tmp)

    def put(self, name: str, doc: dict) -> None:
        data = json.dumps(doc).encode()
        if self.url:
            self.fs.pipe_file(f"{self.path}/{name}", data)
        else:
            atomic_write(f"{self.loc}/{name}", data)

    def numbers(self) -> list[int]:
        """The lease record numbers present, ascending."""
        return sorted(int(n[:-5]) for n in self.names() if n.endswith(".json") and n[:-5].isdigit())

    def current(self) -> LeaseState | None:
        """The highest-numbered record: the current lease (an unreadable record reads as empty)."""
        nums = self.numbers()
        return LeaseState(nums[-1], self.read(f"{nums[-1]:010d}.json") or {}) if nums else None

    def remove(self, name: str) -> None:
        try:
            self.fs.rm_file(f"{self.path}/{name}") if self.url else os.unlink(f"{self.loc}/{name}")
        except FileNotFoundError:
            pass


def holder_text(doc: dict) -> str:
    age = time.time() - float(doc.get("heartbeat", 0))
    return (f"{doc.get('command', '?')} (pid {doc.get('pid')} on {doc.get('host')}, since {doc.get('since_iso', '?')}, "
            f"last heartbeat {age:.0f} s ago)")


def lost_error(target: str, doc: dict) -> "Busy":
    return Busy(f"{target}: lost the lease to {holder_text(doc)} (this process was presumed dead); "
                "stopping before the next commit")


class Lease:
    """`with Lease(folder, target): ...` holds the lease for the block; `check()` fences commits."""

    def __init__(self, folder: str, target: str, command: str | None = None, stale_after: float | None = None,
                 heartbeat: float = HEARTBEAT_S):
        self.folder, self.target = folder, target
        self.stale_after = STALE_S if stale_after is None else stale_after
        self.heartbeat = heartbeat
        pid = os.getpid()
        self.doc = {"owner": uuid.uuid4().hex, "host": socket.gethostname(), "pid": pid, "pid_start": _started(_stat(pid)),
                    "command": command or _command(),
                    "since": time.time(), "since_iso": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "target": target}
        self.number: int | None = None
        self.lost: dict | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._dir: _Folder | None = None

    # ---- reading the current state ------------------------------------------------------
    def _free(self, doc: dict) -> bool:
        """Released, ours, or presumed dead: a dead pid on this host, or a heartbeat older than the bound."""
        if not doc or doc.get("released") or doc.get("owner") == self.doc["owner"]:
            return True
        if doc.get("host") == self.doc["host"] and not _alive(int(doc.get("pid", 0)), str(doc.get("pid_start", ""))):
            return True
        return time.time() - float(doc.get("heartbeat", 0)) > self.stale_after

    # ---- taking, keeping, giving back ------------------------------------------------------
    def acquire(self, wait: float = 0.0, poll: float = 0.5) -> "Lease":
        """Take the lease, taking over a stale one; a live holder: wait up to `wait` s, then Busy."""
        try:
            return self._acquire(wait, poll)
        except (RuntimeFailure, UserError):
            raise
        except Exception as e:  # unreachable storage, no bucket, no credentials: the same line as every command's
            line = storage_problem(e, self.target)
            if line is None:
                raise
            raise RuntimeFailure(line) from e

    def _acquire(self, wait: float, poll: float) -> "Lease":
        self._dir = _Folder(self.folder)
        t0 = time.monotonic()
        while True:
            cur = self._dir.current()
            if cur is not None and not self._free(cur.doc):
                if time.monotonic() - t0 >= wait:
                    raise Busy(f"{self.target}: in use by {holder_text(cur.doc)}; wait for it to finish, or stop it "
                               f"(a dead holder's lease is taken over at once on its host, elsewhere after "
                               f"{self.stale_after:.0f} s without a heartbeat)")
                time.sleep(poll)
                continue
            n = (cur.number if cur else 0) + 1
            self.doc["took_over"] = cur.doc.get("owner") if cur and not cur.doc.get("released") else None
            if self._dir.create(f"{n:010d}.json", {**self.doc, "heartbeat": time.time()}):
                self.number = n
                break  # else another writer took number n first: look again
        for old in [m for m in self._dir.numbers() if m <= n - KEEP]:
            self._dir.remove(f"{old:010d}.json")
        self._thread = threading.Thread(target=self._beat, daemon=True, name="thinkjepa-lease")
        self._thread.start()
        return self

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat):
            try:
                cur = self._dir.current()
                if cur is not None and cur.number != self.number:
                    self.lost = cur.doc
                    return
                self._dir.put(f"{self.number:010d}.json", {**self.doc, "heartbeat": time.time()})
            except Exception:  # a missed beat is retried; check() reports a lost lease
                continue

    def check(self) -> None:
        """Fence: raise if another writer has taken the lease since (this one was presumed dead)."""
        if self.lost is None:
            cur = self._dir.current()
            if cur is not None and cur.number != self.number:
                self.lost = cur.doc
        if self.lost is not None:
            raise lost_error(self.target, self.lost)

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.number is None:
            return
        try:
            cur = self._dir.current()
            if cur is not None and cur.number == self.number:
                self._dir.put(f"{self.number:010d}.json", {**self.doc, "heartbeat": time.time(), "released": True})
        finally:
            self.number = None

    def __enter__(self) -> "Lease":
        return self if self.number is not None else self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def store_lease(loc: str, wait: float = 0.0) -> Lease:
    """The lease of a store, held beside it (`<store>.lease/`), taken."""
    loc = str(loc).rstrip("/")
    if "://" in loc and not loc.startswith("file://") and "/" not in loc.split("://", 1)[1]:
        raise UserError(f"{loc}: a store on object storage needs a key prefix (e.g. s3://bucket/name.zarr), not a bare bucket")
    return Lease(store_lease_folder(loc), loc).acquire(wait)


def run_lease(run, wait: float = 0.0) -> Lease:
    """The lease of a run folder (`<run>/.lease/`), taken."""
    run = os.path.realpath(str(run))  # keyed by the folder itself, not the path typed
    return Lease(os.path.join(run, ".lease"), run).acquire(wait)


def fence(folder: str, number: int, target: str) -> None:
    """From a process that does not hold the lease itself (a dask shard task working for the holder):
    raise unless lease `number` is still the current one."""
    cur = _Folder(folder).current()
    if cur is not None and cur.number != number:
        raise lost_error(target, cur.doc)


def store_lease_folder(loc: str) -> str:
    loc = str(loc).rstrip("/")
    if "://" not in loc or loc.startswith("file://"):  # one store, one lease, whichever path (symlink, ..) names it
        loc = os.path.realpath(loc.removeprefix("file://"))
    return loc + ".lease"
