"""diagnostics/checkpoint_curves.py groups evaluated checkpoints by run and draws them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import load_script


def _module():
    return load_script("diagnostics/checkpoint_curves.py")


def _report(path: Path, checkpoint: str, skills: int, seconds: float, nats: float) -> None:
    body = {"checkpoint": checkpoint, "skills_executed": skills, "train_seconds": seconds}
    body["nats"] = nats
    path.write_text(json.dumps(body), encoding="utf-8")


def test_points_are_grouped_by_run_folder_and_sorted_by_skills(tmp_path: Path) -> None:
    module = _module()
    _report(tmp_path / "a.200.eval.json", "/r/a/checkpoints/update-000200.ckpt", 512, 20.0, 5.0)
    _report(tmp_path / "a.100.eval.json", "/r/a/checkpoints/update-000100.ckpt", 256, 10.0, 4.0)
    _report(tmp_path / "a.eval.json", "/r/a/run.ckpt", 768, 30.0, 6.0)
    _report(tmp_path / "b.eval.json", "/r/b/run.ckpt", 256, 9.0, 3.0)
    runs = module.read_points(str(tmp_path / "*.eval.json"))
    assert runs == {
        "/r/a": [(256, 10.0, 4.0), (512, 20.0, 5.0), (768, 30.0, 6.0)],
        "/r/b": [(256, 9.0, 3.0)],
    }


def test_it_writes_the_figure_and_refuses_a_group_without_files(tmp_path: Path, capsys) -> None:
    module = _module()
    _report(tmp_path / "a.eval.json", "/r/a/run.ckpt", 256, 10.0, 4.0)
    _report(tmp_path / "b.eval.json", "/r/a/checkpoints/update-000002.ckpt", 512, 20.0, 5.5)
    out = tmp_path / "curves.png"
    assert module.main(["--out", str(out), "--target", "7.6", f"pp={tmp_path}/*.eval.json"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "256: 4.000, 512: 5.500" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        module.main(["--out", str(out), f"pp={tmp_path}/none-*.json"])
    with pytest.raises(SystemExit):
        module.main(["--out", str(out), "no-label"])
