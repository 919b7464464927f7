"""The one atomic write (issue 16/17): umask mode, links followed, non-regular targets refused,
nothing left behind on failure."""

import os
import stat

import pytest

from jaxsam.io.atomic import OutputError, atomic_write, check_writable


def _mode(p):
    return stat.S_IMODE(os.stat(p).st_mode)


def test_mode_follows_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        atomic_write(tmp_path / "a.txt", "x")
        os.umask(0o077)
        atomic_write(tmp_path / "b.txt", b"y")
    finally:
        os.umask(old)
    assert _mode(tmp_path / "a.txt") == 0o644 and _mode(tmp_path / "b.txt") == 0o600
    os.chmod(tmp_path / "a.txt", 0o640)  # an existing file keeps its mode
    atomic_write(tmp_path / "a.txt", "z")
    assert _mode(tmp_path / "a.txt") == 0o640 and (tmp_path / "a.txt").read_text() == "z"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]  # no temp files


def test_symlink_is_followed_and_fifo_refused(tmp_path):
    target = tmp_path / "real.g2o"
    target.write_text("old")
    link = tmp_path / "link.g2o"
    link.symlink_to(target)
    atomic_write(link, "new")
    assert link.is_symlink() and target.read_text() == "new"
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(OutputError, match="not a regular file"):
        atomic_write(fifo, "x")
    with pytest.raises(OutputError, match="it is a folder"):
        check_writable(tmp_path)
    with pytest.raises(OutputError, match="does not exist"):
        check_writable(tmp_path / "no" / "x.json")


def test_failed_writer_leaves_nothing(tmp_path):
    (tmp_path / "keep.png").write_bytes(b"old")

    def writer(tmp):
        with open(tmp, "wb") as f:
            f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_write(tmp_path / "keep.png", writer)
    assert (tmp_path / "keep.png").read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.png"]
