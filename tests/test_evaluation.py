"""The evaluation protocol scores hand-made skillsets of known structure as it should."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from environments import NonFiniteActionError, get_environment
from opeb_cli import evaluation, posterior_fit

FOUR_ROOMS = get_environment("four-rooms")


class HandMadeSkillset:
    """Skills mapped linearly onto ``spread`` x ``spread`` around the start, in five equal steps."""

    def __init__(self, side: float, spread: float) -> None:
        self.env = FOUR_ROOMS
        self.side = side
        self.spread = spread

    def sample_skills(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return ((rng.random((n, 2), dtype=np.float32) - 0.5) * self.side).astype(np.float32)

    def actions(self, z: np.ndarray) -> np.ndarray:
        step = self.spread * (z / self.side) / FOUR_ROOMS.n_steps
        return np.tile(step, (1, FOUR_ROOMS.n_steps)).astype(np.float32)


def test_ideal_skillset_scores_about_six_nats_on_four_rooms() -> None:
    # 80% of the room's interior width 0.8: final offsets spread over [-0.32, 0.32]^2.
    result = evaluation.evaluate_skillset(HandMadeSkillset(side=2.0, spread=0.64), 50_000, seed=0)
    assert 5.9 < result.nats < 6.4
    assert result.stderr < 0.05
    assert result.h_z == pytest.approx(2 * math.log(2.0))
    assert result.h_z_given_sn == pytest.approx(result.h_z - result.nats, abs=1e-4)
    assert result.exp_nats == pytest.approx(math.exp(result.nats))
    assert result.samples == 50_000


def test_skills_that_all_do_the_same_thing_score_about_zero() -> None:
    samples = evaluation.collect_samples(HandMadeSkillset(side=3.0, spread=0.0), 5_000, seed=1)

    def nats(fit: str) -> float:
        return evaluation.score_samples(
            samples.z, samples.s_n, samples.l, 2, seed=1, steps=600, fit=fit
        ).nats

    # The best Gaussian posterior of a uniform skill loses d/2 log(pi e / 6) = 0.35 nats ...
    gaussian_gap = -math.log(math.pi * math.e / 6.0)
    assert nats("short") == pytest.approx(gaussian_gap, abs=0.12)
    # ... the Gaussian truncated to the skill cube (the default) can be the uniform itself.
    assert nats("default") == pytest.approx(0.0, abs=0.05)


def test_same_seed_gives_the_same_nats() -> None:
    skillset = HandMadeSkillset(side=1.0, spread=0.64)
    first = evaluation.quick_evaluate(skillset, 2_000, seed=3)
    second = evaluation.quick_evaluate(skillset, 2_000, seed=3)
    assert first.summary() == second.summary()
    # the training's quick check runs the fit of opeb eval, so the two read alike
    assert first.fit == posterior_fit.DEFAULT.summary()


def test_collect_samples_is_fresh_randomness_fixed_by_the_seed() -> None:
    skillset = HandMadeSkillset(side=1.0, spread=0.64)
    first = evaluation.collect_samples(skillset, 100, seed=5)
    again = evaluation.collect_samples(skillset, 100, seed=5)
    other = evaluation.collect_samples(skillset, 100, seed=6)
    np.testing.assert_array_equal(first.s_n, again.s_n)
    assert not np.allclose(first.z, other.z)
    assert first.a.shape == (100, FOUR_ROOMS.action_dim)
    assert first.truth.shape == (100, FOUR_ROOMS.truth_dim)
    assert first.env == "four-rooms" and first.l == 1.0


def test_non_finite_actions_are_refused_before_execution() -> None:
    class Broken(HandMadeSkillset):
        def actions(self, z: np.ndarray) -> np.ndarray:
            return np.full((len(z), FOUR_ROOMS.action_dim), np.nan, dtype=np.float32)

    with pytest.raises(NonFiniteActionError, match="four-rooms"):
        evaluation.collect_samples(Broken(side=1.0, spread=0.64), 10, seed=0)


def test_samples_file_reads_back_without_unpickling(tmp_path) -> None:
    samples = evaluation.collect_samples(HandMadeSkillset(side=1.5, spread=0.64), 50, seed=0)
    path = evaluation.write_samples(tmp_path / "samples.npz", samples)
    with np.load(path, allow_pickle=False) as archive:
        assert sorted(archive.files) == ["a", "env", "l", "s_n", "truth", "z"]
        assert str(archive["env"]) == "four-rooms"
        assert archive["l"].shape == () and float(archive["l"]) == 1.5
        np.testing.assert_array_equal(archive["z"], samples.z)
        np.testing.assert_array_equal(archive["a"], samples.a)
        np.testing.assert_array_equal(archive["s_n"], samples.s_n)
        np.testing.assert_array_equal(archive["truth"], samples.truth)


def test_summary_is_plain_json() -> None:
    samples = evaluation.collect_samples(HandMadeSkillset(side=1.0, spread=0.64), 200, seed=0)
    result = evaluation.score_samples(samples.z, samples.s_n, 1.0, 2, seed=0, steps=10)
    assert set(json.loads(json.dumps(result.summary()))) >= {"nats", "stderr", "seed", "samples"}
    assert result.test_log_q.shape == result.test_index.shape == (40,)


def test_a_fit_seed_redraws_the_fit_alone() -> None:
    samples = evaluation.collect_samples(HandMadeSkillset(side=1.0, spread=0.64), 600, seed=0)

    def score(fit_seed: int | None) -> evaluation.EvalResult:
        return evaluation.score_samples(
            samples.z, samples.s_n, 1.0, 2, seed=3, steps=40, fit_seed=fit_seed
        )

    own, same, other = score(None), score(3), score(1003)
    assert own.nats == same.nats  # the evaluation seed's own fit
    np.testing.assert_array_equal(other.test_index, own.test_index)  # the same split
    assert other.nats != own.nats  # other initial weights and minibatches


def test_images_of_the_wrong_shape_are_refused() -> None:
    z = np.zeros((100, 2), dtype=np.float32)
    with pytest.raises(ValueError, match="507"):
        evaluation.score_samples(
            z, np.zeros((100, 500), dtype=np.float32), 1.0, 2, seed=0, image_shape=(13, 13, 3)
        )


def test_skills_outside_the_cube_are_refused_before_any_fit() -> None:
    # the truncated head is a density on the cube: a skill past its faces (say, scored with the
    # wrong side) once read tens of thousands of nats
    z = np.random.default_rng(0).uniform(-1, 1, (100, 2)).astype(np.float32)
    s_n = np.zeros((100, 3), dtype=np.float32)
    with pytest.raises(ValueError, match="cube of side 1.0"):
        evaluation.score_samples(z, s_n, 1.0, 2, seed=0, steps=10)
    assert np.isfinite(evaluation.score_samples(z, s_n, 2.0, 2, seed=0, steps=10).nats)


def test_split_is_seventy_ten_twenty_and_disjoint() -> None:
    train, valid, test = evaluation.split_indices(1000, seed=0)
    assert (len(train), len(valid), len(test)) == (700, 100, 200)
    assert len(np.unique(np.concatenate([train, valid, test]))) == 1000


def test_importing_the_module_does_not_import_jax() -> None:
    code = "import sys, opeb_cli.evaluation; sys.exit('jax' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


class ScriptedTrainer:
    """A trainer whose validation scores are given: what the keep-the-best loop does with them."""

    def __init__(self, scores: list[float]) -> None:
        self.scores = list(scores)
        self.steps = 0
        self.truncation: list[float] = []  # each step's weight of the truncation term

    def run(
        self, indices: np.ndarray, rates: np.ndarray, decays: np.ndarray, truncation: np.ndarray
    ) -> None:
        self.steps += len(indices)
        self.truncation.extend(truncation.tolist())

    def validation_score(self) -> float:
        return self.scores.pop(0)

    def snapshot(self) -> int:
        return self.steps

    def log_prob(self, params, x, u):
        return np.zeros(len(x))


def scripted_fit(scores: list[float], **changes) -> posterior_fit.FittedPosterior:
    settings = posterior_fit.DEFAULT.replace(eval_every=10, **changes)
    trainer = ScriptedTrainer(scores)
    data = (np.zeros((50, 2), np.float32), np.zeros((50, 2), np.float32))
    return posterior_fit.fit(lambda *args: trainer, data, data, 0, settings)


def test_the_fit_stops_after_patience_checks_without_a_better_score() -> None:
    scores = [1.0, 2.0, 3.0, 2.9, 3.0, 2.5, 9.0, 9.0]
    fitted = scripted_fit(scores, max_steps=80, min_steps=20, patience=3)
    assert (fitted.steps, fitted.best_step, fitted.best_score) == (60, 30, 3.0)
    assert fitted.params == 30  # the parameters of the best check, not the last


def test_the_fit_does_not_stop_before_its_floor_on_steps() -> None:
    fitted = scripted_fit([5.0, 1.0, 1.0, 1.0, 1.0, 1.0], max_steps=60, min_steps=50, patience=2)
    assert (fitted.steps, fitted.best_step) == (50, 10)
    never = scripted_fit([5.0] + [1.0] * 5, max_steps=60, min_steps=10, patience=0)
    assert (never.steps, never.best_step) == (60, 10)


def test_the_truncated_fit_descends_the_gaussian_loss_for_its_first_steps() -> None:
    fitted = scripted_fit(
        [1.0] * 5, max_steps=50, min_steps=50, head="truncated", gaussian_start=0.5
    )
    assert fitted.trainer.truncation == [0.0] * 25 + [1.0] * 25
    plain = scripted_fit([1.0] * 2, max_steps=20, min_steps=20, head="gaussian", gaussian_start=0.7)
    assert plain.trainer.truncation == [0.0] * 20


def test_early_stopping_is_deterministic_for_a_seed_on_both_backends() -> None:
    # A constant skillset: the validation score stops improving soon, and the fit stops there.
    samples = evaluation.collect_samples(HandMadeSkillset(side=3.0, spread=0.0), 3_000, seed=2)
    early = posterior_fit.DEFAULT.replace(
        max_steps=3000, min_steps=100, eval_every=50, patience=2
    )
    results = [
        evaluation.score_samples(samples.z, samples.s_n, samples.l, 2, seed=2, fit=early,
                                 backend=backend)
        for backend in ("jax", "jax", "torch")
    ]
    first, again, on_torch = results
    assert first.summary() == again.summary()
    assert first.fit_steps < 3000 and first.fit_steps - first.best_step == 2 * 50
    assert on_torch.fit_steps == first.fit_steps and on_torch.best_step == first.best_step
    assert first.fit["patience"] == 2 and first.fit["name"] == "default*"


def test_the_legacy_fit_is_the_old_fixed_8000_steps() -> None:
    legacy = posterior_fit.get_fit("legacy")
    assert (legacy.max_steps, legacy.batch, legacy.patience, legacy.encoder) == (
        8000, 512, 0, "pointwise"
    )
    default = posterior_fit.get_fit("default")  # fewer samples through the network in all
    assert default.batch * default.max_steps < legacy.batch * legacy.max_steps / 4
    with pytest.raises(posterior_fit.UnknownFitError, match="legacy"):
        posterior_fit.get_fit("fastest")


def test_the_polyak_fit_scores_a_weight_average_and_is_for_flat_observations() -> None:
    polyak = posterior_fit.get_fit("polyak")
    assert polyak.ema > 0 and (polyak.batch, polyak.max_steps) == (64, 6000)
    assert posterior_fit.get_fit("short").ema == posterior_fit.get_fit("legacy").ema == 0.0
    assert posterior_fit.get_fit("polyak").head == "gaussian"
    with pytest.raises(posterior_fit.UnknownFitError, match="image observations"):
        posterior_fit.get_fit("polyak", images=True)


def test_the_default_fit_is_polyak_truncated_to_the_skill_cube() -> None:
    default, polyak = posterior_fit.get_fit("default"), posterior_fit.get_fit("polyak")
    assert default.replace(
        head="gaussian", gaussian_start=0.0, max_steps=6000, min_steps=4500, name="polyak"
    ) == polyak
    images = posterior_fit.get_fit("default", images=True)
    assert (images.head, images.encoder, images.blend_moments) == ("truncated", "pointwise", 1)
    assert posterior_fit.get_fit("legacy", images=True).head == "gaussian"


def test_a_fit_text_changes_settings_of_a_named_fit_and_names_itself() -> None:
    text = "default:max_steps=10000,min_steps=7600,hidden=128/128"
    longer = posterior_fit.get_fit(text, images=True)
    assert (longer.name, longer.max_steps, longer.min_steps, longer.hidden) == (
        text, 10000, 7600, (128, 128)
    )
    # everything not named is the named fit's
    assert longer.replace(
        max_steps=1500, min_steps=1100, hidden=(256, 256, 256), name="default"
    ) == posterior_fit.get_fit("default", images=True)
    assert posterior_fit.get_fit("legacy:", images=False) == posterior_fit.get_fit("legacy")


def test_the_head_phase_averages_its_weights_only_when_asked() -> None:
    images = posterior_fit.get_fit("default", images=True)
    assert images.ema == 0.0 and posterior_fit.head_settings(images).ema == 0.0
    averaged = posterior_fit.get_fit("default:head_ema=0.99", images=True)
    phase = posterior_fit.head_settings(averaged)
    assert (phase.ema, phase.max_steps, phase.batch) == (0.99, images.head_steps, images.head_batch)


def test_the_head_phase_warms_up_and_decays_its_weights_by_its_own_settings() -> None:
    images = posterior_fit.get_fit("default", images=True)
    plain = posterior_fit.head_settings(images)
    assert plain.warmup == 0 and plain.weight_decay == images.head_weight_decay
    chosen = posterior_fit.get_fit("default:head_warmup=100,head_weight_decay=0.05", images=True)
    phase = posterior_fit.head_settings(chosen)
    assert (phase.warmup, phase.weight_decay) == (100, 0.05)
    assert chosen.weight_decay == images.weight_decay  # the joint phase keeps its own
    rates = posterior_fit.learning_rates(phase.max_steps, phase)
    assert rates[0] == pytest.approx(chosen.head_learning_rate / 100, rel=1e-5)
    assert rates[99] == pytest.approx(chosen.head_learning_rate, rel=1e-5)
    assert np.all(np.diff(rates[:100]) > 0) and np.all(np.diff(rates[100:]) <= 0)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("default:max_step=10", "unknown fit setting 'max_step'"),
        ("default:max_steps=0", "bad value '0'"),
        ("default:max_steps=ten", "bad value 'ten'"),
        ("default:head=cauchy", "bad value 'cauchy'"),
        ("default:learning_rate=nan", "bad value 'nan'"),
        ("default:gaussian_start=1.5", "bad value '1.5'"),
        ("default:hidden=256/0", "bad value '256/0'"),
        ("maps:encoder_kernels=3/5/1", "encoder_kernels must be 1 or 3"),
        ("maps:encoder_channels=16/16", "one per layer"),
        ("default:encoder=keypoints,encoder_channels=16/16", "one per layer"),
        ("default:image_statistics=3", "bad value '3'"),
        ("default:head_ema=1.0", "bad value '1.0'"),
        ("default:head_warmup=-1", "bad value '-1'"),
        ("default:head_weight_decay=-0.1", "bad value '-0.1'"),
        ("fastest:max_steps=10", "unknown fit 'fastest'"),
    ],
)
def test_a_bad_fit_text_is_refused_with_what_is_wrong(text: str, expected: str) -> None:
    with pytest.raises(posterior_fit.UnknownFitError, match=expected):
        posterior_fit.get_fit(text, images=True)


def test_rollouts_go_in_chunks_and_report_progress(monkeypatch) -> None:
    monkeypatch.setattr(evaluation, "ROLLOUT_CHUNK", 64)
    seen = []
    skillset = HandMadeSkillset(side=1.0, spread=0.64)
    samples = evaluation.collect_samples(
        skillset, 150, seed=4, progress=lambda phase, done, total, detail="": seen.append(
            (phase, done, total)
        ),
    )
    assert seen == [("rollout", 64, 150), ("rollout", 128, 150), ("rollout", 150, 150)]
    assert samples.s_n.shape == (150, 2) and np.all(np.isfinite(samples.s_n))
    again = evaluation.collect_samples(skillset, 150, seed=4)
    np.testing.assert_array_equal(samples.s_n, again.s_n)


def test_line_progress_prints_one_line_per_phase() -> None:
    import io

    from opeb_cli.eval_progress import LineProgress

    stream = io.StringIO()
    progress = LineProgress(stream)
    samples = evaluation.collect_samples(HandMadeSkillset(side=1.0, spread=0.64), 400, 0, progress)
    result = evaluation.score_samples(
        samples.z, samples.s_n, 1.0, 2, seed=0, steps=300, progress=progress
    )
    lines = stream.getvalue().splitlines()
    assert [line.split(":")[0] for line in lines] == ["rollout", "fit", "score"]
    assert f"{result.fit_steps:,} steps, kept step {result.best_step:,}" in lines[1]
    assert "80 held-out samples" in lines[2]
