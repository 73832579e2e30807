"""Run-folder files written atomically get the permissions a plain ``open()`` gives, not the
private 0o600 of a temporary file (others' viewers read shared run folders)."""

from __future__ import annotations

import os
import stat
import sys

import pytest

from studio.checkpoint import atomic_torch_save, atomic_write_bytes


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX permissions")
def test_atomic_writes_get_the_mode_of_a_plain_open(tmp_path):
    plain = tmp_path / "plain.bin"
    with open(plain, "wb") as f:  # the reference: what the umask gives any new file
        f.write(b"x")
    want = stat.S_IMODE(os.stat(plain).st_mode)
    a = atomic_write_bytes(tmp_path / "run" / "metrics.json", b"{}")
    b = atomic_torch_save({"x": 1}, tmp_path / "run" / "session.pt")
    assert stat.S_IMODE(os.stat(a).st_mode) == want
    assert stat.S_IMODE(os.stat(b).st_mode) == want
    atomic_write_bytes(a, b"{\"a\": 1}")  # an overwrite: same mode, new bytes, no temporary left
    assert stat.S_IMODE(os.stat(a).st_mode) == want and a.read_bytes() == b"{\"a\": 1}"
    assert sorted(p.name for p in a.parent.iterdir()) == ["metrics.json", "session.pt"]
