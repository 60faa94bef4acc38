"""Crash-safe writes and the output-folder lock."""
import json
import os
import re
import socket
import subprocess
import sys

import numpy as np
import pytest

from anfc_jax import files

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_interrupted_write_keeps_the_complete_file(tmp_path, monkeypatch):
    path = str(tmp_path / "metrics.json")
    files.write_json(path, {"a": 1})

    def boom(src, dst):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(files.os, "replace", boom)
    for write in (lambda: files.write_json(path, {"a": 2}), lambda: files.write_text(path, "x" * 10_000),
                  lambda: files.write_npz(path, a=np.ones(3))):
        with pytest.raises(OSError, match="simulated"):
            write()
        assert json.load(open(path)) == {"a": 1}
        assert sorted(os.listdir(tmp_path)) == ["metrics.json"]  # no temporary file left behind


def test_writes_round_trip(tmp_path):
    files.write_npz(str(tmp_path / "t.npz"), x=np.arange(4.0))
    assert np.load(tmp_path / "t.npz")["x"].tolist() == [0.0, 1.0, 2.0, 3.0]
    files.write_text(str(tmp_path / "a.txt"), "é\n")
    assert (tmp_path / "a.txt").read_text(encoding="utf-8") == "é\n"


def test_library_writes_only_through_the_atomic_path():
    """No module of the packages opens a file for writing except anfc_jax/files.py."""
    pat = re.compile(r"""open\([^)]*['"][wax]b?\+?['"]|\.savez\(|\.savefig\(|\.write_text\(|\.write_bytes\(""")
    offenders = []
    for pkg in ("anfc_jax", "tuning"):
        for dirpath, _, names in os.walk(os.path.join(ROOT, pkg)):
            for f in names:
                p = os.path.join(dirpath, f)
                if f.endswith(".py") and os.path.relpath(p, ROOT) != os.path.join("anfc_jax", "files.py"):
                    for n, line in enumerate(open(p, encoding="utf-8"), 1):
                        if pat.search(line) and not re.search(r"\b(io|files)\.", line.split("(")[0]):
                            offenders.append(f"{os.path.relpath(p, ROOT)}:{n}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def test_lock_refuses_a_second_holder_and_releases(tmp_path):
    out = str(tmp_path / "out")
    with files.OutLock(out, "compare"):
        lock = json.load(open(os.path.join(out, files.LOCK_NAME)))
        assert lock["pid"] == os.getpid() and lock["host"] == socket.gethostname()
        with pytest.raises(ValueError, match=r"is in use by another process \(pid \d+, compare\)"):
            files.OutLock(out, "sweep").acquire()
    assert not os.path.exists(os.path.join(out, files.LOCK_NAME))
    with files.OutLock(out):  # free again
        pass


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    (out / files.LOCK_NAME).write_text(json.dumps({"host": socket.gethostname(), "pid": int(dead), "what": "x"}))
    with files.OutLock(str(out)) as lk:
        assert json.load(open(lk.path))["pid"] == os.getpid()


def test_lock_of_another_host_is_never_taken_over(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / files.LOCK_NAME).write_text(json.dumps({"host": "elsewhere.invalid", "pid": 1, "what": "study"}))
    with pytest.raises(ValueError, match=r"on host 'elsewhere.invalid'.*delete .*\.anfc\.lock"):
        files.OutLock(str(out)).acquire()
    assert json.load(open(out / files.LOCK_NAME))["host"] == "elsewhere.invalid"


def test_check_out_refuses_a_file_and_the_old_module_name_is_gone(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match=r"^--out '.*f' exists and is not a directory$"):
        files.check_out(str(tmp_path / "f"))
    assert files.check_out(str(tmp_path / "new")) == str(tmp_path / "new") and not (tmp_path / "new").exists()
    with pytest.raises(ImportError):
        from anfc_jax import io  # noqa: F401  (shadowed the standard library's io; removed with issue 15)
