import os

from robotd.storage import atomic_write_bytes, atomic_write_text, quarantine


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "sub" / "f.yaml"
    atomic_write_text(p, "one")
    atomic_write_bytes(p, b"two")
    assert p.read_bytes() == b"two"
    assert [x.name for x in p.parent.iterdir()] == ["f.yaml"]


def test_failed_write_keeps_the_old_file(tmp_path):
    p = tmp_path / "f"
    atomic_write_text(p, "old")

    try:
        atomic_write_bytes(p, object())  # type: ignore[arg-type]  # write() raises TypeError
    except TypeError:
        pass
    assert p.read_text() == "old"
    assert os.listdir(tmp_path) == ["f"]


def test_quarantine_moves_aside(tmp_path):
    p = tmp_path / "objects.sqlite"
    p.write_bytes(b"garbage")
    dest = quarantine(p, "not a database")
    assert not p.exists() and dest.read_bytes() == b"garbage" and "corrupt" in dest.name
