"""Whole-or-nothing writes (chddp_opt.files.atomic_path): permissions, clean-up, no umask flip."""

from __future__ import annotations

import os
import stat
import threading

import pytest

from chddp_opt.files import atomic_path, write_text_atomic


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_new_files_get_what_open_gives_them_and_an_exact_mode_when_asked(tmp_path, monkeypatch):
    """0644 less the umask, as a plain open() would give; mode= is exact whatever the umask. The
    process umask is never changed (threads share it): a call to os.umask fails the test."""
    old = os.umask(0o027)
    try:
        monkeypatch.setattr(os, "umask", lambda *_: pytest.fail("the umask was changed"))
        write_text_atomic(tmp_path / "a.json", "{}")
        write_text_atomic(tmp_path / "b.yaml", "x: 1", mode=0o600)
        with open(tmp_path / "plain", "w"):
            pass
    finally:
        monkeypatch.undo()
        os.umask(old)
    assert _mode(tmp_path / "a.json") == 0o640 == _mode(tmp_path / "plain") & 0o644
    assert _mode(tmp_path / "b.yaml") == 0o600
    assert (tmp_path / "a.json").read_text() == "{}"


def test_a_failed_write_keeps_the_old_file_and_leaves_nothing(tmp_path):
    target = tmp_path / "sub" / "figure.gif"
    write_text_atomic(target, "old")
    with pytest.raises(RuntimeError), atomic_path(target, suffix=".gif") as tmp:
        assert tmp.parent == target.parent and tmp.name.startswith(".") and tmp.suffix == ".gif"
        tmp.write_text("half")
        raise RuntimeError("writer died")
    assert target.read_text() == "old"
    assert sorted(p.name for p in target.parent.iterdir()) == ["figure.gif"]


def test_concurrent_writers_leave_one_whole_version(tmp_path):
    target = tmp_path / "t.txt"
    texts = [str(i) * 5000 for i in range(8)]
    threads = [threading.Thread(target=write_text_atomic, args=(target, t)) for t in texts]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert target.read_text() in texts
    assert [p.name for p in tmp_path.iterdir()] == ["t.txt"]
