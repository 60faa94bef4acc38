"""Crash-safe output and exclusive use of an output folder (``anfc_jax.files``; its old name,
``anfc_jax.io``, shadowed the standard library's ``io`` and is gone).

Every file is written to a temporary name in the same folder, flushed and fsync-ed, then
renamed into place (``os.replace`` is atomic on POSIX), and the folder is fsync-ed so the
rename itself survives a power cut: an interrupted write never leaves a half file where a
complete one was. ``OutLock`` keeps two processes from writing the same ``--out`` folder.
"""
from __future__ import annotations

import json
import os
import socket
import time

import numpy as np

LOCK_NAME = ".anfc.lock"

__all__ = ["LOCK_NAME", "OutLock", "check_out", "read_text", "save_figure", "write_bytes", "write_json", "write_npz",
           "write_text"]


def _tmp(path: str) -> str:
    return f"{path}.tmp{os.getpid()}"


def read_text(path: str, what: str) -> str:
    """The UTF-8 text of a user's file, or ValueError("cannot read <what> 'path': reason")."""
    try:
        with open(path, "rb") as fh:
            return fh.read().decode("utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read {what} {path!r}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ValueError(f"cannot read {what} {path!r}: not UTF-8 text") from None


def _fsync_dir(path: str) -> None:
    try:
        fd = os.open(os.path.dirname(os.path.abspath(path)), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _commit(tmp: str, path: str) -> None:
    """fsync ``tmp``, rename it onto ``path``, fsync the folder."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    _fsync_dir(path)


def _atomic(path: str, tmp: str, write) -> None:
    """``write(tmp)``, then commit; on any failure the temporary file is removed and ``path``
    keeps its previous content."""
    try:
        write(tmp)
        _commit(tmp, path)
    except BaseException:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise


def write_bytes(path: str, data: bytes) -> None:
    def write(tmp):
        with open(tmp, "wb") as fh:
            fh.write(data)
    _atomic(path, _tmp(path), write)


def write_text(path: str, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str, obj) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def write_npz(path: str, **arrays) -> None:
    # np.savez appends .npz to names without it
    _atomic(path, _tmp(path) + ".npz", lambda tmp: np.savez(tmp, **{k: np.asarray(v) for k, v in arrays.items()}))


def save_figure(fig, path: str, **kw) -> None:
    root, ext = os.path.splitext(path)
    _atomic(path, f"{root}.tmp{os.getpid()}{ext}", lambda tmp: fig.savefig(tmp, **kw))


# ------------------------------------------------------------------------------ exclusive use

def check_out(path: str, option: str = "--out") -> str:
    """``path`` unless it exists and is not a folder (ValueError naming ``option``); nothing is created."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"{option} {path!r} exists and is not a directory")
    return path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


class OutLock:
    """Exclusive use of an output folder by one process (a context manager).

    ``DIR/.anfc.lock`` is created with O_CREAT|O_EXCL and holds the owner's host, pid, command
    and start time. A second process finding it is refused with a message naming the owner;
    a lock whose owner is gone (same host, pid no longer running: a crashed or killed run) is
    stale and taken over, so a crash never leaves the folder locked for ever. A lock from
    another host is never taken over automatically: the message says which file to delete.
    Only the holder removes the lock, on exit.
    """

    def __init__(self, folder: str, what: str = "this run"):
        self.folder = folder
        self.path = os.path.join(folder, LOCK_NAME)
        self.what = what
        self.held = False

    def _owner(self) -> dict:
        try:
            with open(self.path) as fh:
                return json.load(fh)
        except (OSError, ValueError):
            return {}

    def acquire(self) -> "OutLock":
        os.makedirs(self.folder, exist_ok=True)
        me = {"host": socket.gethostname(), "pid": os.getpid(), "what": self.what, "started": time.time()}
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = self._owner()
                same_host = owner.get("host") == me["host"]
                pid = owner.get("pid")
                if not owner:  # being written right now, or empty/corrupt: look again
                    if time.time() - os.path.getmtime(self.path) > 10.0:
                        os.remove(self.path)  # corrupt and old: stale
                    else:
                        time.sleep(0.2)
                    continue
                if same_host and isinstance(pid, int) and not _alive(pid):
                    try:
                        os.remove(self.path)  # stale: its owner is gone
                    except FileNotFoundError:
                        pass
                    continue
                where = f"pid {pid}" + ("" if same_host else f" on host {owner.get('host')!r}")
                hint = "" if same_host else f"; if that run is gone, delete {self.path}"
                raise ValueError(f"--out {self.folder!r} is in use by another process ({where}, "
                                 f"{owner.get('what', 'a run')}){hint}; wait for it or choose another --out")
            with os.fdopen(fd, "w") as fh:
                json.dump(me, fh)
                fh.flush()
                os.fsync(fh.fileno())
            self.held = True
            return self
        raise ValueError(f"--out {self.folder!r}: cannot take the lock {self.path}")

    def release(self) -> None:
        if self.held:
            self.held = False
            try:
                if self._owner().get("pid") == os.getpid():
                    os.remove(self.path)
            except FileNotFoundError:
                pass

    def __enter__(self) -> "OutLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
