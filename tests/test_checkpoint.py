"""``run.ckpt`` on disk: atomic writes, the last k kept, and bad files refused without running code.

Every bad file gives one :class:`CheckpointError` line; the hostile ones carry a pickle whose
``__reduce__`` would create a marker file, and the marker must not exist afterwards.
"""

from __future__ import annotations

import errno
import io
import json
import os
import pickle
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import skillset_arrays
from rich.console import Console

from opeb_cli import checkpoint as checkpoint_module
from opeb_cli import history
from opeb_cli.app import app
from opeb_cli.checkpoint import (
    FORMAT,
    META_KEY,
    VERSION,
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from opeb_cli.config import Config
from opeb_cli.skillset import Skillset
from opeb_cli.training import RunHooks, TrainingFailed

CONFIG = Config.model_validate({"policy": {"hidden": [16]}, "reward": {"hidden": [16]}})


def assert_one_line_error(result, expected: str) -> None:
    """Exit code 2 and one ``error:`` line on stderr that contains ``expected``."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], lines
    assert "Traceback" not in result.output


class RunsCode:
    """Unpickling this creates the file ``marker``: what a hostile checkpoint would do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def meta(**changes) -> dict:
    return {
        "format": FORMAT,
        "version": VERSION,
        "config": CONFIG.model_dump(mode="json"),
        "env": CONFIG.env,
        "backend": "jax",
        "counters": {"updates": 3},
        **changes,
    }


def write_npz(path: Path, meta_value, arrays: dict | None = None) -> Path:
    """An ``.npz`` with ``__meta__`` (a dict becomes JSON bytes) and ``arrays``, pickles allowed."""
    payload = dict(arrays or skillset_arrays(CONFIG))
    if isinstance(meta_value, dict):
        meta_value = np.frombuffer(json.dumps(meta_value).encode(), dtype=np.uint8)
    payload[META_KEY] = meta_value
    with path.open("wb") as stream:
        np.savez(stream, allow_pickle=True, **payload)
    return path


def valid(path: Path) -> Path:
    return save_checkpoint(path, Checkpoint(meta(), skillset_arrays(CONFIG)))


def truncated(path: Path, marker: Path) -> Path:
    data = valid(path).read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def corrupted(path: Path, marker: Path) -> Path:
    data = bytearray(valid(path).read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = bytes(64)  # inside the largest member: its CRC no longer fits
    path.write_bytes(bytes(data))
    return path


def random_file(path: Path, marker: Path) -> Path:
    path.write_bytes(np.random.default_rng(1).bytes(4096))
    return path


def raw_pickle(path: Path, marker: Path) -> Path:
    path.write_bytes(pickle.dumps({"policy.theta": RunsCode(marker)}))
    return path


def pickle_inside_zip(path: Path, marker: Path) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr(f"{META_KEY}.npy", pickle.dumps(RunsCode(marker)))
    return path


def object_array(path: Path, marker: Path) -> Path:
    arrays = {**skillset_arrays(CONFIG), "policy.theta": np.array([RunsCode(marker)], object)}
    return write_npz(path, meta(), arrays)


def object_meta(path: Path, marker: Path) -> Path:
    return write_npz(path, np.array([RunsCode(marker)], dtype=object))


def newer_version(path: Path, marker: Path) -> Path:
    return write_npz(path, meta(version=VERSION + 1))


def not_json(path: Path, marker: Path) -> Path:
    return write_npz(path, np.frombuffer(b"\xff{not json", dtype=np.uint8))


def wrong_format(path: Path, marker: Path) -> Path:
    return write_npz(path, meta(format="someone-elses"))


BAD_FILES = {
    "truncated": (truncated, "not a complete .npz archive"),
    "corrupted": (corrupted, "could not be read as a checkpoint"),
    "random bytes": (random_file, "not a complete .npz archive"),
    "a pickle": (raw_pickle, "not a complete .npz archive"),
    "a pickle inside a zip": (pickle_inside_zip, "is not a NumPy array"),
    "an object array": (object_array, "could not be read as a checkpoint"),
    "an object-array __meta__": (object_meta, "could not be read as a checkpoint"),
    "a newer format version": (newer_version, f"version {VERSION + 1}"),
    "__meta__ that is not JSON": (not_json, "could not be read as a checkpoint"),
    "another format tag": (wrong_format, "wrong format tag"),
}


def test_the_hostile_payload_really_runs_code_when_unpickled(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    pickle.loads(pickle.dumps(RunsCode(marker)))
    assert marker.exists()  # so the marker checks below would catch an unpickling reader


@pytest.mark.parametrize("kind", list(BAD_FILES))
def test_bad_file_is_one_checkpoint_error_and_runs_nothing(tmp_path: Path, kind: str) -> None:
    make, expected = BAD_FILES[kind]
    marker = tmp_path / "pwned"
    path = make(tmp_path / "bad.ckpt", marker)
    with pytest.raises(CheckpointError) as caught:
        load_checkpoint(path)
    message = str(caught.value)
    assert expected in message and "\n" not in message, message
    assert not marker.exists()


@pytest.mark.parametrize("kind", list(BAD_FILES))
def test_eval_of_a_bad_file_exits_2_with_one_line(runner, tmp_path: Path, kind: str) -> None:
    make, expected = BAD_FILES[kind]
    marker = tmp_path / "pwned"
    path = make(tmp_path / "bad.ckpt", marker)
    assert_one_line_error(runner.invoke(app, ["eval", str(path)]), expected)
    assert not marker.exists()
    assert not (tmp_path / "eval.json").exists()


def test_newer_version_says_to_upgrade(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="written by a newer opeb"):
        load_checkpoint(newer_version(tmp_path / "new.ckpt", tmp_path / "m"))


def test_checkpoint_of_an_environment_this_opeb_lacks(tmp_path: Path, runner) -> None:
    config = {**CONFIG.model_dump(mode="json"), "env": "mars-rover"}
    path = write_npz(tmp_path / "mars.ckpt", meta(config=config, env="mars-rover"))
    with pytest.raises(CheckpointError, match="environment 'mars-rover', which this opeb"):
        Skillset.from_checkpoint(load_checkpoint(path))
    assert_one_line_error(runner.invoke(app, ["eval", str(path)]), "'mars-rover'")


def test_checkpoint_whose_policy_does_not_fit_its_environment(tmp_path: Path) -> None:
    arrays = {**skillset_arrays(CONFIG), "policy.theta": np.zeros(7, np.float32)}
    path = write_npz(tmp_path / "other.ckpt", meta(), arrays)
    with pytest.raises(CheckpointError, match="policy.theta has shape \\[7\\]"):
        Skillset.from_checkpoint(load_checkpoint(path))


def test_a_failed_write_keeps_the_old_checkpoint_and_no_temporary(tmp_path, monkeypatch) -> None:
    path = valid(tmp_path / "run.ckpt")
    before = path.read_bytes()

    def disk_full(stream, **arrays):
        stream.write(b"PK partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint_module.np, "savez", disk_full)
    with pytest.raises(OSError, match="No space left"):
        save_checkpoint(path, Checkpoint(meta(counters={"updates": 9}), skillset_arrays(CONFIG)))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.ckpt"]


def test_save_fsyncs_the_file_and_then_its_folder(tmp_path, monkeypatch) -> None:
    synced = []
    real = os.fsync

    def fsync(fd: int) -> None:
        synced.append("folder" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real(fd)

    monkeypatch.setattr(checkpoint_module.os, "fsync", fsync)
    valid(tmp_path / "run.ckpt")
    assert synced == ["file", "folder"]


def hooks_for(tmp_path: Path, keep: int) -> RunHooks:
    config = CONFIG.model_copy(
        update={"logging": CONFIG.logging.model_copy(update={"keep_checkpoints": keep})}
    )
    return RunHooks(config, tmp_path, io.StringIO(), Console(file=io.StringIO()), None)


@pytest.mark.parametrize("keep", [1, 3])
def test_run_folder_keeps_the_last_k_checkpoints(tmp_path: Path, keep: int) -> None:
    hooks = hooks_for(tmp_path, keep)
    arrays = skillset_arrays(CONFIG)
    for updates in (10, 20, 30, 40, 50, 50):
        hooks.checkpoint(arrays, {"updates": updates})
    assert load_checkpoint(tmp_path / "run.ckpt").counters["updates"] == 50
    older = [count for count, _ in history.kept(tmp_path)]
    assert older == {1: [], 3: [30, 40]}[keep]
    for count, path in history.kept(tmp_path):
        assert load_checkpoint(path).counters["updates"] == count
    assert not list(tmp_path.rglob(".tmp-*"))


@pytest.mark.parametrize("links", [True, False])
def test_keeping_one_checkpoint_twice_leaves_one_file(tmp_path, monkeypatch, links: bool) -> None:
    def no_links(source, target) -> None:
        raise OSError(errno.EPERM, "hard links are not supported here")

    if not links:  # a file system without hard links: the checkpoint is copied
        monkeypatch.setattr(history.os, "link", no_links)
    current = valid(tmp_path / "run.ckpt")
    for _ in range(2):  # e.g. a run killed after keeping it, resumed, keeping it again
        kept = history.archive(current, 10, tmp_path)
    assert kept == history.history_path(tmp_path, 10)
    assert load_checkpoint(kept).counters == load_checkpoint(current).counters
    assert sorted(p.name for p in kept.parent.iterdir()) == ["update-000010.ckpt"]
    assert os.path.samefile(kept, current) is links


def test_a_full_disk_while_checkpointing_names_the_last_good_one(tmp_path, monkeypatch) -> None:
    hooks = hooks_for(tmp_path, 3)
    arrays = skillset_arrays(CONFIG)
    hooks.checkpoint(arrays, {"updates": 10})

    def disk_full(path, checkpoint) -> Path:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("opeb_cli.training.save_checkpoint", disk_full)
    with pytest.raises(TrainingFailed) as caught:
        hooks.checkpoint(arrays, {"updates": 20})
    message = str(caught.value)
    assert "update 20" in message and "No space left on device" in message
    assert f"last good checkpoint is {tmp_path / 'run.ckpt'} (update 10)" in message
    assert load_checkpoint(tmp_path / "run.ckpt").counters["updates"] == 10


@pytest.mark.skipif(not hasattr(os, "fchmod"), reason="POSIX file modes")
@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_checkpoint_mode_follows_the_umask(tmp_path: Path, umask: int, mode: int) -> None:
    previous = os.umask(umask)
    try:
        path = save_checkpoint(tmp_path / "run.ckpt", Checkpoint(meta(), {"x": np.zeros(3)}))
        plain = tmp_path / "plain.txt"
        plain.write_text("written by open()")
    finally:
        os.umask(previous)
    assert stat.S_IMODE(path.stat().st_mode) == mode == stat.S_IMODE(plain.stat().st_mode)
    assert os.umask(previous) == previous  # the umask is left as it was
    assert [item.name for item in tmp_path.iterdir() if item.name.startswith(".tmp-")] == []
