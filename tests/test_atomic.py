"""Atomic writes: a failed write leaves the old file (or none), never a partial one."""

import pytest

from stage_env.atomic import atomic_write, atomic_write_json


def test_atomic_write_replaces_whole_or_not_at_all(tmp_path):
    p = tmp_path / "result.json"
    atomic_write_json(p, {"a": 1})
    assert p.read_text() == '{\n "a": 1\n}'
    atomic_write(p, b"second")
    assert p.read_bytes() == b"second"

    def broken(path):
        path.write_text("half of it")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        atomic_write(p, broken)
    assert p.read_bytes() == b"second"  # the old file is intact
    assert sorted(x.name for x in tmp_path.iterdir()) == ["result.json"]  # no temporary left
