"""`staged_output`: a command's files appear in --out only when it succeeds."""

from __future__ import annotations

import pytest

from epcjax.cli import UsageError, check_output_dir, staged_output


def test_a_new_folder_appears_whole_on_success(tmp_path):
    target = tmp_path / "new" / "out"
    with staged_output(target) as stage:
        (stage / "a.txt").write_text("a")
        (stage / "sub").mkdir()
        (stage / "sub" / "b.txt").write_text("b")
        assert not target.exists()
    assert (target / "a.txt").read_text() == "a" and (target / "sub" / "b.txt").read_text() == "b"
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == ["out"]


def test_an_existing_folder_keeps_its_other_files(tmp_path):
    (tmp_path / "old.txt").write_text("old")
    (tmp_path / "a.txt").write_text("stale")
    with staged_output(tmp_path) as stage:
        (stage / "a.txt").write_text("fresh")
    assert (tmp_path / "old.txt").read_text() == "old" and (tmp_path / "a.txt").read_text() == "fresh"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "old.txt"]


def test_a_failure_leaves_nothing_behind(tmp_path):
    with pytest.raises(RuntimeError):
        with staged_output(tmp_path / "x" / "y" / "out") as stage:
            (stage / "half.npz").write_bytes(b"\0")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "keep.txt").write_text("k")
    with pytest.raises(KeyboardInterrupt):
        with staged_output(tmp_path) as stage:
            (stage / "keep.txt").write_text("overwritten?")
            raise KeyboardInterrupt
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"] and (tmp_path / "keep.txt").read_text() == "k"


def test_a_file_in_the_way_is_an_input_error(tmp_path):
    (tmp_path / "f").write_text("")
    for bad in (tmp_path / "f", tmp_path / "f" / "sub"):
        with pytest.raises(UsageError, match="not a directory"):
            check_output_dir(bad)
    assert check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()
