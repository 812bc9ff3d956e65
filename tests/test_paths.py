"""Output-path checks: refused with one line naming the flag and the component in the way, before any work."""

import os
import re
import sys

import pytest

from surrogate_nmpc.errors import ConfigError
from surrogate_nmpc.paths import check_writable_dir, check_writable_file

linux_proc = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="needs Linux's /proc (no entries can be created in it)"
)


def refused(check, path, message):
    with pytest.raises(ConfigError, match=f"^{re.escape(message)}$"):
        check(path, "--out")


def test_a_folder_to_be_made_or_already_there_is_accepted_and_left_as_it_was(tmp_path):
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "kept.txt").write_text("x")
    assert check_writable_dir(str(tmp_path / "new" / "deeper"), "--out") == tmp_path / "new" / "deeper"
    assert check_writable_dir(tmp_path / "old", "--out") == tmp_path / "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old"]  # nothing made, no probe left behind
    assert [p.name for p in (tmp_path / "old").iterdir()] == ["kept.txt"]


def test_a_folder_that_is_or_lies_under_a_file_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").write_text("not a folder")
    refused(check_writable_dir, "runs/x", "--out runs/x: runs is a file, not a folder")
    refused(check_writable_dir, "runs/x/y", "--out runs/x/y: runs is a file, not a folder")
    refused(check_writable_dir, "runs", "--out runs: runs is a file, not a folder")
    (tmp_path / "gone").symlink_to(tmp_path / "missing")
    refused(check_writable_dir, "gone/x", "--out gone/x: gone is a broken link, not a folder")


@linux_proc
def test_a_folder_on_a_filesystem_that_refuses_writes_is_refused_also_for_root():
    refused(check_writable_dir, "/proc/x", "--out /proc/x: /proc is not writable")
    refused(check_writable_dir, "/proc/x/y", "--out /proc/x/y: /proc is not writable")


def test_a_file_path_is_accepted_where_a_file_can_be_written_and_left_as_it_was(tmp_path):
    existing = tmp_path / "m.onnx"
    existing.write_bytes(b"old")
    assert check_writable_file(existing, "--onnx") == existing
    assert check_writable_file(str(tmp_path / "sub" / "n.onnx"), "--onnx") == tmp_path / "sub" / "n.onnx"
    assert existing.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]


def test_a_file_path_that_is_a_folder_or_lies_under_a_file_is_refused(tmp_path):
    (tmp_path / "a.txt").write_text("x")
    refused(check_writable_file, tmp_path, f"--out {tmp_path}: {tmp_path} is a folder, not a file")
    refused(
        check_writable_file,
        tmp_path / "a.txt" / "m.onnx",
        f"--out {tmp_path / 'a.txt' / 'm.onnx'}: {tmp_path / 'a.txt'} is a file, not a folder",
    )


@linux_proc
def test_a_file_that_cannot_be_written_is_refused_also_for_root():
    refused(check_writable_file, "/proc/m.onnx", "--out /proc/m.onnx: /proc is not writable")
    refused(check_writable_file, "/proc/version", "--out /proc/version: /proc is not writable")


@pytest.mark.skipif(
    not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root writes into read-only folders and files"
)
def test_a_read_only_folder_or_file_is_refused(tmp_path):
    folder, file = tmp_path / "locked", tmp_path / "m.onnx"
    folder.mkdir()
    file.write_bytes(b"old")
    folder.chmod(0o555)
    file.chmod(0o444)
    try:
        refused(check_writable_dir, folder / "x", f"--out {folder / 'x'}: {folder} is not writable")
        refused(check_writable_file, file, f"--out {file}: {file} is not writable")
    finally:
        folder.chmod(0o755)


def test_a_name_longer_than_the_filesystem_allows_is_refused_naming_its_length(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    long = "a" * (limit + 45)
    message = f"the name aaaaaaaaaaaaaaaa... is {limit + 45} bytes, longer than the {limit} bytes a name may have here"
    refused(check_writable_dir, long, f"--out {long}: {message}")
    refused(check_writable_dir, f"runs/{long}/x", f"--out runs/{long}/x: {message}")
    refused(
        check_writable_file,
        f"{long}.onnx",
        f"--out {long}.onnx: {message.replace(str(limit + 45), str(limit + 50))}",
    )
    assert check_writable_dir("a" * limit, "--out").name == "a" * limit  # at the limit: accepted
    assert list(tmp_path.iterdir()) == []
