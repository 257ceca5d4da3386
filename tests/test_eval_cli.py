"""``opeb eval``'s input checks, its progress and its output order (issue 19).

Bad counts and unwritable samples files are refused in one line before any rollout; the
result is printed and ``eval.json`` written before the samples file, whose failure is one line;
the samples are gathered once; the progress goes to stderr, a line per phase off a terminal.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_cli import assert_one_line_error, fake_score

from environments import get_environment
from opeb_cli import eval_limits, evaluation
from opeb_cli.app import app


@pytest.fixture
def no_rollouts(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Counts the rollouts; each one fails the test's expectations if it should not happen."""
    calls: list[int] = []
    real = evaluation.collect_samples

    def counted(skillset, n, seed, progress=None):
        calls.append(n)
        return real(skillset, n, seed, progress)

    monkeypatch.setattr(evaluation, "collect_samples", counted)
    return calls


@pytest.mark.parametrize("samples", ["19", "0", "-5"])
def test_too_few_samples_is_one_line_before_any_rollout(
    runner, make_checkpoint, no_rollouts, samples: str
) -> None:
    path = make_checkpoint()
    result = runner.invoke(app, ["eval", str(path), "--samples", samples])
    assert_one_line_error(result, "too few", "at least 20")
    assert no_rollouts == [] and not (path.parent / "eval.json").exists()


def test_more_samples_than_memory_holds_is_one_line_naming_the_bound(
    runner, make_checkpoint, no_rollouts
) -> None:
    path = make_checkpoint()
    result = runner.invoke(app, ["eval", str(path), "--samples", "1000000000"])
    assert_one_line_error(result, "does not fit in memory", "four-rooms", "at most")
    assert no_rollouts == []


def test_the_memory_bound_follows_the_observation_size() -> None:
    four_rooms, qr_nav = get_environment("four-rooms"), get_environment("qr-nav")
    assert eval_limits.bytes_per_sample(qr_nav) > 50 * eval_limits.bytes_per_sample(four_rooms)
    gib = 1 << 30
    assert eval_limits.max_samples(qr_nav, 5 * gib) == 4 * gib // eval_limits.bytes_per_sample(
        qr_nav
    )
    assert eval_limits.max_samples(qr_nav, gib // 2) == 0
    enough = eval_limits.RESERVE + 50_000 * eval_limits.bytes_per_sample(qr_nav)
    eval_limits.check_sample_count(qr_nav, 50_000, enough)
    with pytest.raises(eval_limits.EvalInputError, match="at most 49,999"):
        eval_limits.check_sample_count(qr_nav, 50_000, enough - 1)


# A billion samples: tests/test_hostile_inputs.py (its peak memory is the command's own; a
# child's ru_maxrss would carry the forking pytest worker's across exec).


@pytest.mark.parametrize(
    ("where", "expected"),
    [
        (lambda folder: folder, "is a folder"),
        (lambda folder: _file(folder / "plain") / "samples.npz", "is not a folder"),
        # writable by its permission bits for root, yet no file can be made there
        pytest.param(
            lambda folder: Path("/proc/opeb-samples.npz"), "cannot be written",
            marks=pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="no /proc"),
        ),
    ],
)
def test_an_unwritable_dump_is_refused_before_the_evaluation(
    runner, make_checkpoint, no_rollouts, tmp_path: Path, where, expected: str
) -> None:
    path = make_checkpoint()
    result = runner.invoke(app, ["eval", str(path), "--dump", str(where(tmp_path))])
    assert_one_line_error(result, "--dump", expected)
    assert no_rollouts == [] and not (path.parent / "eval.json").exists()


def test_a_failed_dump_comes_after_the_result_and_is_one_line(
    runner, make_checkpoint, monkeypatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(evaluation, "score_samples", fake_score)

    def full_disk(path, samples):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(evaluation, "write_samples", full_disk)
    path = make_checkpoint()
    result = runner.invoke(
        app, ["eval", str(path), "--samples", "50", "--dump", str(tmp_path / "s.npz")]
    )
    assert result.exit_code == 1
    assert "2.500 ± 0.100" in result.stdout  # the table came first
    assert json.loads((path.parent / "eval.json").read_text())["nats"] == 2.5
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error: samples not written") and "No space left" in last
    assert "Traceback" not in result.output


def test_the_dump_holds_the_samples_that_were_scored_gathered_once(
    runner, make_checkpoint, monkeypatch, no_rollouts, tmp_path: Path
) -> None:
    scored = []

    def remember(z, s_n, *args, **kwargs):
        scored.append((z.copy(), s_n.copy()))
        return fake_score(z)

    monkeypatch.setattr(evaluation, "score_samples", remember)
    dump = tmp_path / "samples.npz"
    result = runner.invoke(
        app, ["eval", str(make_checkpoint()), "--samples", "60", "--dump", str(dump), "--json"]
    )
    assert result.exit_code == 0, result.output
    assert no_rollouts == [60]
    with np.load(dump, allow_pickle=False) as samples:
        np.testing.assert_array_equal(samples["z"], scored[0][0])
        np.testing.assert_array_equal(samples["s_n"], scored[0][1])


def test_eval_writes_the_fit_and_its_kept_step_and_a_line_per_phase(
    runner, make_checkpoint, short_fits
) -> None:
    path = make_checkpoint()
    result = runner.invoke(
        app, ["eval", str(path), "--samples", "300", "--json", "--backend", "jax",
              "--fit", "default"]
    )
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)  # stdout holds the one object; progress is on stderr
    written = json.loads((path.parent / "eval.json").read_text())
    # short_fits caps the steps at 200: the settings say so, and the name marks the change
    assert written["fit"] == report["fit"]
    assert (written["fit"]["name"], written["fit"]["max_steps"]) == ("default*", 200)
    assert written["fit"]["max_steps"] >= written["fit_steps"] >= written["best_step"] > 0
    # each skill coordinate's share of the nats, which they sum to
    assert len(written["nats_per_coordinate"]) == 2
    assert sum(written["nats_per_coordinate"]) == pytest.approx(written["nats"], abs=1e-4)
    lines = result.stderr.strip().splitlines()
    assert [line.split(":")[0] for line in lines] == ["rollout", "fit", "score"], lines
    assert "300 skills executed" in lines[0]
    assert f"{report['fit_steps']:,} steps" in lines[1]
    assert f"kept step {report['best_step']:,}" in lines[1]


def test_a_fit_text_runs_its_settings_and_eval_json_names_them(runner, make_checkpoint) -> None:
    path = make_checkpoint()
    text = "default:max_steps=60,min_steps=40,eval_every=20"
    result = runner.invoke(
        app, ["eval", str(path), "--samples", "300", "--json", "--backend", "jax", "--fit", text]
    )
    assert result.exit_code == 0, result.output
    written = json.loads((path.parent / "eval.json").read_text())
    assert (written["fit"]["name"], written["fit"]["max_steps"]) == (text, 60)
    assert 60 >= written["fit_steps"] >= written["best_step"] > 0


def test_a_bad_fit_setting_is_one_line_before_any_rollout(
    runner, make_checkpoint, no_rollouts
) -> None:
    result = runner.invoke(app, ["eval", str(make_checkpoint()), "--fit", "default:max_step=9"])
    assert_one_line_error(result, "unknown fit setting 'max_step'", "max_steps")
    assert no_rollouts == []


def test_unknown_fit_is_one_line(runner, make_checkpoint, no_rollouts) -> None:
    result = runner.invoke(app, ["eval", str(make_checkpoint()), "--fit", "fastest"])
    assert_one_line_error(result, "unknown fit 'fastest'", "legacy")
    assert no_rollouts == []


def _file(path: Path) -> Path:
    path.write_text("not a folder")
    return path
