"""Nothing replaced by accident, nothing destroyed by a failed write (issue 25): the --overwrite rule of
every command that writes, the shipped models kept out of reach, and a full disk simulated at the
library's one write path (`safe_writes.write_all`)."""

from __future__ import annotations

import errno
import json
import os

import pytest
from conftest import needs, read_jsonl

from surrogate_nmpc import build, safe_writes
from surrogate_nmpc.cli import main
from surrogate_nmpc.errors import DiskFullError, ExistingOutputError
from surrogate_nmpc.paths import shipped_models_folder
from surrogate_nmpc.records.recorder import RESERVE_FILE


class FullDisk:
    """A disk with `free` bytes left: a write that does not fit writes what fits, then fails with
    ENOSPC; a file removed gives its bytes back. `fill_when(data)` empties it just before a write."""

    def __init__(self, monkeypatch):
        self.free = float("inf")
        self.fill_when = lambda data: False
        write, unlink = safe_writes.write_all, os.unlink

        def write_all(fd, data):
            if self.fill_when(bytes(data)):
                self.free = 0
            room = int(min(len(data), self.free))
            write(fd, bytes(data[:room]))
            self.free -= room
            if room < len(data):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def remove(path, *args, **kwargs):
            size = 0 if kwargs else os.stat(path).st_size
            unlink(path, *args, **kwargs)
            self.free += size

        monkeypatch.setattr(safe_writes, "write_all", write_all)
        monkeypatch.setattr(os, "unlink", remove)


def snapshot(folder) -> dict:
    """Every file under `folder` (the lock aside) by relative path, with its bytes."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


def assert_no_temporaries(folder) -> None:
    left = [p.name for p in folder.rglob("*") if p.name.endswith(".tmp") or p.name == RESERVE_FILE]
    assert not left, left


def one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_a_failed_write_leaves_the_earlier_file_or_none_and_no_temporary(tmp_path, monkeypatch):
    disk = FullDisk(monkeypatch)
    old = tmp_path / "a.json"
    old.write_bytes(b"old")
    disk.free = 10
    with pytest.raises(DiskFullError) as full:
        safe_writes.write_text(old, "x" * 100)
    assert (
        str(full.value)
        == f"disk full writing {tmp_path}: a.json not written; the earlier file is kept as it was"
    )
    assert old.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    with pytest.raises(DiskFullError, match="b.json, c.json not written; no file is left in its place"):
        safe_writes.write_files({fresh / "b.json": b"1" * 5, fresh / "c.json": b"2" * 100})
    assert not any(fresh.iterdir())  # b.json fitted, but the two are written together or not at all
    assert safe_writes.is_disk_full(OSError(errno.EDQUOT, "quota")) and not safe_writes.is_disk_full(
        OSError(errno.EACCES, "denied")
    )


def test_a_failed_append_is_cut_back_to_the_last_whole_line(tmp_path, monkeypatch):
    disk = FullDisk(monkeypatch)
    path = tmp_path / "steps.jsonl"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        safe_writes.append_line(fd, path, b'{"k": 0}\n')
        disk.free = 4
        with pytest.raises(DiskFullError, match="steps.jsonl not written; the lines before it are kept"):
            safe_writes.append_line(fd, path, b'{"k": 1}\n')
        disk.free = float("inf")
        safe_writes.append_line(fd, path, b'{"k": 2}\n')
    finally:
        os.close(fd)
    assert path.read_bytes() == b'{"k": 0}\n{"k": 2}\n'


def test_a_full_disk_stops_a_run_in_one_line_with_the_steps_kept_and_an_honest_summary(
    tmp_path, monkeypatch, capsys
):
    """The disk fills as step 2 is written, and stays full: the step's line is cut back, the room the
    run held is given up for its summary, and `--resume` continues once there is space."""
    disk = FullDisk(monkeypatch)
    disk.fill_when = lambda data: data.startswith(b'{"k": 2,')
    out = tmp_path / "run"
    assert main(["run", "b1", "--steps", "3", "--out", str(out), "--quiet"]) == 2
    assert one_line(capsys) == (
        f"surrogate-nmpc: error: disk full writing {out}: 2 steps kept in steps.jsonl; "
        "the summary says interrupted: disk full\n"
    )
    assert (out / "steps.jsonl").read_bytes().endswith(b"\n") and len(read_jsonl(out / "steps.jsonl")) == 2
    summary = snapshot(out)["summary.json"]
    assert b'"completed": "interrupted"' in summary and b'"failure": "disk full"' in summary
    assert b'"n_steps": 2,' in summary
    assert_no_temporaries(out)

    disk.fill_when, disk.free = (lambda data: False), float("inf")
    assert main(["run", "b1", "--steps", "3", "--out", str(out), "--quiet"]) == 2  # a recorded run
    assert one_line(capsys).endswith(
        "interrupted: disk full): pass --overwrite to replace it, --resume to continue it, or choose another --out\n"
    )
    assert main(["run", "b1", "--steps", "3", "--out", str(out), "--quiet", "--resume"]) == 0
    assert len(read_jsonl(out / "steps.jsonl")) == 3
    assert_no_temporaries(out)
    with pytest.raises(
        ExistingOutputError, match=r"pass overwrite=True to replace it, resume=True to continue it"
    ):
        build({"plant": "b1", "steps": 1}).run(out)  # from Python, the keywords are named


def test_a_nearly_full_disk_still_holds_room_for_the_final_summary(tmp_path, monkeypatch, capsys):
    """A run started with less room than its full reserve holds a smaller one, so a full disk still
    leaves a summary that says how the run ended, not "running, 0 steps" beside the steps kept."""
    disk = FullDisk(monkeypatch)
    disk.free = 40_000  # the running summary and a small reserve fit, the full one (over 64 KiB) not
    disk.fill_when = lambda data: data.startswith(b'{"k": 2,')
    out = tmp_path / "run"
    assert main(["run", "b1", "--steps", "3", "--out", str(out), "--quiet"]) == 2
    assert one_line(capsys).endswith("2 steps kept in steps.jsonl; the summary says interrupted: disk full\n")
    summary = json.loads(snapshot(out)["summary.json"])
    assert (summary["completed"], summary["failure"], summary["n_steps"]) == ("interrupted", "disk full", 2)
    assert_no_temporaries(out)


def test_run_replaces_a_file_of_its_names_in_a_folder_without_a_run_only_with_overwrite(tmp_path, capsys):
    """A folder with no run recorded that holds a steps.csv (or, for run --plot, a figure) is not the
    run's to write over: refused in one line, the file kept, replaced only with --overwrite."""
    for name, plot in (("steps.csv", []), ("inputs.png", ["--plot"])):
        out = tmp_path / name
        out.mkdir()
        (out / name).write_bytes(b"precious")
        assert main(["run", "b1", "--steps", "1", "--out", str(out), "--quiet", *plot]) == 2
        assert one_line(capsys) == (
            f"surrogate-nmpc: error: {out} already holds {name} (no run recorded): "
            "pass --overwrite to replace it, or choose another --out\n"
        )
        assert snapshot(out) == {name: b"precious"}
    with pytest.raises(
        ExistingOutputError, match=r"holds steps\.csv \(no run recorded\): pass overwrite=True"
    ):
        build({"plant": "b1", "steps": 1}).run(tmp_path / "steps.csv")
    out = tmp_path / "inputs.png"
    assert main(["run", "b1", "--steps", "1", "--out", str(out), "--quiet", "--plot", "--overwrite"]) == 0
    assert snapshot(out)["inputs.png"].startswith(b"\x89PNG")


def test_report_and_plot_replace_their_outputs_only_with_overwrite(tmp_path, monkeypatch, capsys):
    from surrogate_nmpc.bench.matrix import expand, matrix_from_dict
    from surrogate_nmpc.plugins import load_registry
    from surrogate_nmpc.records.json_files import write_json

    matrix = matrix_from_dict({"name": "m", "steps": 2, "case": [{"id": "c", "plant": "b1"}]}, "m.toml")
    (case,) = expand(matrix, load_registry())
    out = tmp_path / "bench"
    build(case.experiment).run(out / case.id)
    write_json(out / "cases.json", [case.model_dump(mode="json")])
    assert main(["report", str(out), "--no-figures"]) == 0
    capsys.readouterr()
    assert main(["report", str(out), "--no-figures"]) == 2
    assert one_line(capsys) == (
        f"surrogate-nmpc: error: {out} already holds a report (table3.md, table3.csv): pass --overwrite to replace it\n"
    )
    before = snapshot(out)
    disk = FullDisk(monkeypatch)
    disk.free = 0
    assert main(["report", str(out), "--no-figures", "--overwrite"]) == 2
    assert one_line(capsys).startswith(
        f"surrogate-nmpc: error: disk full writing {out}: table3.md not written"
    )
    assert snapshot(out) == before
    assert_no_temporaries(out)
    disk.free = float("inf")
    assert main(["report", str(out), "--no-figures", "--overwrite"]) == 0

    run = out / case.id
    assert main(["plot", str(run)]) == 0
    figures = tmp_path / "figures"
    assert main(["plot", str(run), "--out", str(figures)]) == 0
    capsys.readouterr()
    assert main(["plot", str(run)]) == 2
    assert one_line(capsys) == (
        f"surrogate-nmpc: error: {run} already holds figures (outputs.png, inputs.png, solve_time.png): "
        "pass --overwrite to replace it, or choose another --out\n"
    )
    assert main(["plot", str(run), "--overwrite"]) == 0
    assert_no_temporaries(out)


def test_bench_replaces_a_folder_of_results_only_with_overwrite(tmp_path, capsys):
    from surrogate_nmpc.bench.runner import run_bench
    from surrogate_nmpc.plugins import load_registry

    mine = tmp_path / "mine"  # a folder of the user's, no bench's: not written into, never emptied
    (mine / "thesis").mkdir(parents=True)
    (mine / "thesis" / "ch1.tex").write_text("precious")
    for how in ([], ["--overwrite"], ["--resume"]):
        flags = ["bench", "b1", "--out", str(mine), "--only", "b1-mechanistic-casadi-ipopt", "--steps", "1"]
        assert main([*flags, *how]) == 2
        assert one_line(capsys) == (
            f"surrogate-nmpc: error: --out {mine} holds files that are not a bench's (thesis; no cases.json): "
            "a bench writes into a new or empty folder or one it wrote; choose another --out\n"
        )
        assert snapshot(mine) == {"thesis/ch1.tex": b"precious"}
    out = tmp_path / "bench"
    (out / "old-case").mkdir(parents=True)
    (out / "old-case" / "summary.json").write_text("{}")
    (out / "cases.json").write_text("[]")
    flags = ["bench", "b1", "--out", str(out), "--only", "b1-mechanistic-casadi-ipopt", "--steps", "1"]
    assert main(flags) == 2
    assert one_line(capsys) == (
        f"surrogate-nmpc: error: {out} already holds bench results: pass --overwrite to replace it, "
        "--resume to continue them, or choose another --out\n"
    )
    assert main([*flags, "--overwrite", "--resume"]) == 2
    assert "give one of them" in one_line(capsys)
    run_bench([], out, load_registry(), overwrite=True, progress=False)
    assert sorted(p.name for p in out.iterdir()) == [".lock", "cases.json"]  # the earlier results are gone


TINY_TRAINING = ["--samples", "200", "--batch-size", "100", "--epochs", "1", "--hidden-layers", "1"]
TINY_TRAINING += ["--width", "4", "--threads", "1", "--quiet"]


@needs("torch", "matplotlib")
def test_train_replaces_a_model_only_with_overwrite_never_a_shipped_one_and_keeps_it_on_a_full_disk(
    tmp_path, monkeypatch, capsys
):
    out = tmp_path / "train"
    out.mkdir()
    (out / "b1-pinn.json").write_text("{}")  # a model without a checkpoint is a result too
    train = ["train", "b1", "--surrogate", "pinn", *TINY_TRAINING, "--out"]
    assert main([*train, str(out)]) == 2
    assert one_line(capsys) == (
        f"surrogate-nmpc: error: {out} already holds a training run (b1-pinn.json): pass --overwrite to "
        "replace it, --resume to continue it, or choose another --out\n"
    )
    assert main([*train, str(out), "--overwrite"]) == 0
    before = snapshot(out)
    assert {"b1-pinn.json", "b1-pinn.safetensors", "checkpoint.json"} <= set(before)

    disk = FullDisk(monkeypatch)
    disk.free = 0
    assert main([*train, str(out), "--overwrite", "--seed", "1"]) == 2
    assert one_line(capsys) == (
        f"surrogate-nmpc: error: disk full writing {out}: checkpoint.json not written; "
        "the earlier checkpoint is kept as it was\n"
    )
    assert snapshot(out) == before
    assert_no_temporaries(out)

    from surrogate_nmpc.plants.pfr import IsothermalPFRPlant
    from surrogate_nmpc.surrogates.model_file import read_model, save_model

    # the weights and the metadata that names their hash are written together or not at all
    network = read_model(out / "b1-pinn.json").build_network()
    disk.free, disk.fill_when = (
        float("inf"),
        lambda data: data.startswith(b'{\n "format": "surrogate-nmpc-model"'),
    )
    with pytest.raises(
        DiskFullError, match="b1-pinn.safetensors, b1-pinn.json not written; the earlier files are kept"
    ):
        save_model(out / "b1-pinn", "pinn", network, IsothermalPFRPlant(), {}, {})
    assert snapshot(out) == before
    assert_no_temporaries(out)

    shipped = shipped_models_folder()
    models = snapshot(shipped)
    assert main([*train, str(shipped), "--overwrite"]) == 2
    assert "holds the models shipped with surrogate-nmpc" in one_line(capsys)
    assert snapshot(shipped) == models
    with pytest.raises(Exception, match="holds the models shipped"):  # below the command line too
        safe_writes.write_text(shipped / "b1-pinn.json", "{}")
    assert snapshot(shipped) == models


@needs("torch", "onnx")
def test_export_replaces_a_file_only_with_overwrite_and_a_full_disk_keeps_it(tmp_path, monkeypatch, capsys):
    path = tmp_path / "m.onnx"
    export = ["export", "b1", "--surrogate", "pinn", "--onnx"]
    assert main([*export, str(path)]) == 0
    capsys.readouterr()
    before = snapshot(tmp_path)
    assert main([*export, str(path)]) == 2
    assert one_line(capsys) == (
        f"surrogate-nmpc: error: {path} already exists (m.onnx, m.onnx.bounds.json, m.onnx.scaling.json): "
        "pass --overwrite to replace it, or choose another --onnx\n"
    )
    disk = FullDisk(monkeypatch)
    disk.free = 100
    assert main([*export, str(path), "--overwrite"]) == 2
    assert one_line(capsys).startswith(f"surrogate-nmpc: error: disk full writing {tmp_path}: m.onnx,")
    assert snapshot(tmp_path) == before
    fresh = tmp_path / "fresh"
    disk.free = 100
    assert main([*export, str(fresh / "m.onnx")]) == 2
    assert "no file is left in its place" in one_line(capsys)
    assert not any(fresh.iterdir())
    disk.free = float("inf")
    assert main([*export, str(path), "--overwrite"]) == 0
    assert_no_temporaries(tmp_path)

    from surrogate_nmpc.networks.onnx_writer import export_onnx

    with pytest.raises(
        ExistingOutputError, match=r"pass overwrite=True to replace it, or choose another path"
    ):
        export_onnx(None, path)  # refused before the network is looked at


def test_a_name_as_long_as_the_filesystem_allows_is_written_and_an_export_whose_sidecar_is_longer_is_refused(
    tmp_path, capsys
):
    """The temporary beside a file keeps only the start of its name, so a name at the limit is
    written; an export whose sidecar's name (the graph's plus .bounds.json) passes the limit is
    refused in one line before anything is loaded, not a traceback."""
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    longest = tmp_path / ("a" * (limit - 5) + ".json")
    safe_writes.write_text(longest, "{}")
    assert longest.read_text() == "{}" and [p.name for p in tmp_path.iterdir()] == [longest.name]
    longest.unlink()
    onnx = tmp_path / ("b" * (limit - 10) + ".onnx")  # fits, its sidecars do not
    assert main(["export", "b1", "--surrogate", "pinn", "--onnx", str(onnx)]) == 2
    sidecar = f"{onnx}.bounds.json"
    assert one_line(capsys).startswith(
        f"surrogate-nmpc: error: --onnx {sidecar}: the name bbbbbbbbbbbbbbbb... is"
    )
    assert list(tmp_path.iterdir()) == []
