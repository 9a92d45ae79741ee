"""Atomic writers: permissions like a plain open(), old file kept on failure."""

import os
import stat

import pytest

from tunnelgraph.io.atomic import write_atomic, write_text_atomic


def test_written_files_get_the_umask_permissions(tmp_path):
    mask = os.umask(0o022)
    try:
        p = write_text_atomic(tmp_path / "a.txt", "x")
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
    finally:
        os.umask(mask)


def test_a_failing_writer_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    p = write_text_atomic(tmp_path / "a.txt", "old")

    def boom(f):
        f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_atomic(p, boom)
    assert p.read_text() == "old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.txt"]


def test_atomic_file_renames_on_success_and_cleans_up_on_failure(tmp_path):
    import os

    from tunnelgraph.io.atomic import atomic_file

    target = tmp_path / "sub" / "clip.avi"
    with atomic_file(target) as tmp:
        assert tmp.suffix == ".avi" and tmp.parent == target.parent
        tmp.write_bytes(b"frames")
    assert target.read_bytes() == b"frames"
    mask = os.umask(0)
    os.umask(mask)
    assert (target.stat().st_mode & 0o777) == 0o666 & ~mask
    try:
        with atomic_file(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("writer failed")
    except RuntimeError:
        pass
    assert target.read_bytes() == b"frames"  # the old file stays
    assert sorted(p.name for p in target.parent.iterdir()) == ["clip.avi"]
