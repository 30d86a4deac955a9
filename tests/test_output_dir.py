"""Output folders are complete or marked incomplete, never mixed (cosim/analysis/output_dir.py)."""

from __future__ import annotations

import json
import os

import pytest

from cosim.analysis.output_dir import MARKER, OutputFolder
from cosim.errors import InputError


def _write_run(folder, completed: bool, tag: str) -> None:
    (folder / "results.csv").write_text(f"time,x\n0,{tag}\n")
    (folder / "results.meta.json").write_text(json.dumps({"completed": completed, "tag": tag}))


def _tag(folder) -> str:
    return json.loads((folder / "results.meta.json").read_text())["tag"]


def test_a_complete_run_replaces_the_folder_and_leaves_nothing_beside_it(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    _write_run(out, True, "old")
    (out / "stale_figure.png").write_text("from an older run")
    with OutputFolder(out) as staged:
        assert (staged.path / MARKER).exists() and not (out / MARKER).exists()
        _write_run(staged.path, True, "new")
        staged.commit(completed=True)
    assert staged.final == out and _tag(out) == "new"
    assert not (out / "stale_figure.png").exists()  # nothing of the older run mixed in
    assert not (out / MARKER).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging, no lock file left


def test_a_second_writer_of_the_same_folder_is_refused(tmp_path):
    out = tmp_path / "out"
    with OutputFolder(out) as first:
        with pytest.raises(InputError, match="another run is writing"):
            with OutputFolder(out):
                pass
        _write_run(first.path, True, "first")
        first.commit(completed=True)
    assert _tag(out) == "first"
    with OutputFolder(out) as again:  # the lock is released with the first run
        _write_run(again.path, True, "second")
        again.commit(completed=True)
    assert _tag(out) == "second"


def test_an_early_stop_does_not_replace_a_complete_run(tmp_path):
    out = tmp_path / "out"
    with OutputFolder(out) as s:
        _write_run(s.path, True, "complete")
        s.commit(completed=True)
    with OutputFolder(out) as s:
        _write_run(s.path, False, "partial")
        final = s.commit(completed=False, reason="interrupted")
    assert final == tmp_path / "out.incomplete"
    assert _tag(out) == "complete" and _tag(final) == "partial"
    assert "interrupted" in (final / MARKER).read_text()
    with OutputFolder(out, replace_complete=True) as s:  # unless asked
        _write_run(s.path, False, "partial2")
        assert s.commit(completed=False, reason="SIGTERM") == out
    assert _tag(out) == "partial2" and (out / MARKER).exists()


def test_an_error_while_writing_keeps_what_was_written_marked_incomplete(tmp_path):
    out = tmp_path / "out"
    with OutputFolder(out) as s:
        _write_run(s.path, True, "complete")
        s.commit(completed=True)
    with pytest.raises(OSError):
        with OutputFolder(out) as s:
            (s.path / "results.csv").write_text("time\n0\n")
            raise OSError(28, "No space left on device")
    assert _tag(out) == "complete"  # the previous complete run is untouched
    assert "No space left" in (tmp_path / "out.incomplete" / MARKER).read_text()


@pytest.mark.parametrize("bad", ["", "  "])
def test_empty_output_path_is_refused(bad):
    with pytest.raises(InputError, match="empty"):
        OutputFolder(bad)


def test_symlink_file_and_impossible_folder_are_refused_before_the_run(tmp_path):
    target = tmp_path / "elsewhere"
    target.mkdir()
    link = tmp_path / "link"
    os.symlink(target, link)
    with pytest.raises(InputError, match="symbolic link"):
        OutputFolder(link)
    f = tmp_path / "a_file"
    f.write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        OutputFolder(f)
    with pytest.raises(InputError, match="cannot create"):
        OutputFolder(f / "sub" / "out")  # its parent would be inside a file


def test_an_error_before_anything_was_written_leaves_nothing(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(InputError):
        with OutputFolder(out):
            raise InputError("a unit refused its parameters")
    assert list(tmp_path.iterdir()) == []


def test_the_current_folder_or_a_parent_is_refused(tmp_path, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    for bad in (".", "..", str(work), "sub/.."):
        with pytest.raises(InputError, match="current folder"):
            OutputFolder(bad)
    OutputFolder("sub")  # a folder of its own is fine


def test_a_folder_with_the_users_own_files_is_never_replaced(tmp_path):
    """-o naming a folder of the user's (a project folder, the folder of the record) would have been
    replaced as a whole, deleting its files: refused before anything runs, and left as it was."""
    out = tmp_path / "project"
    out.mkdir()
    (out / "E1.csv").write_text("time,Tz\n")
    with pytest.raises(InputError, match="holds files that no cosim run wrote"):
        OutputFolder(out)
    assert sorted(p.name for p in out.iterdir()) == ["E1.csv"]
    # an empty folder, and an output of ours (it carries the .cosim-output mark), may be replaced
    empty = tmp_path / "empty"
    empty.mkdir()
    with OutputFolder(empty) as staged:
        (staged.path / "x.txt").write_text("x")
        staged.commit(completed=True)
    assert (empty / ".cosim-output").exists()
    with OutputFolder(empty) as staged:
        staged.commit(completed=True)
