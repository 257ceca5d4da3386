"""The training abstraction's keypoint encoder (``reward.abstraction_keypoints``).

Both backends build it with the same names and shapes beside the pointwise encoder, its keypoints
and peaks widen the abstraction's input, the skillset's state decoder reads it from a checkpoint,
and nothing of it exists unless asked for (or on a task without images). That it trains, and
that the two backends agree on it update by update, is in ``tests/test_parity.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

jax = pytest.importorskip("jax")
torch = pytest.importorskip("torch")

import presets  # noqa: E402
from backends.jax import learner as jax_learner  # noqa: E402
from backends.torch.state import initial_state  # noqa: E402
from environments import get_environment  # noqa: E402
from opeb_cli.checkpoint import Checkpoint  # noqa: E402
from opeb_cli.config import Config  # noqa: E402
from opeb_cli.skillset import Skillset  # noqa: E402

KEYPOINT_WEIGHT = "reward.abstraction_keypoints.0.weight"


def small_config(env: str, keypoints: list[int]) -> Config:
    raw = presets.load("qr-pick-place")
    raw["env"] = env
    raw["interaction"] = {"skills_per_phase": 16, "replay_capacity": 32}
    raw["reward"] = {**raw["reward"], "abstraction_keypoints": keypoints}
    return Config.model_validate(raw)


def reward_shapes(arrays: dict[str, np.ndarray]) -> dict[str, tuple[int, ...]]:
    return {name: arrays[name].shape for name in arrays if name.startswith("reward.")}


def both_backends(config: Config) -> tuple[dict, dict]:
    env = get_environment(config.env)
    jax_arrays = jax_learner.Learner(config).arrays()
    torch_arrays = initial_state(config, env, torch.Generator().manual_seed(0)).to_arrays()
    return jax_arrays, torch_arrays


def test_both_backends_build_the_keypoint_encoder_beside_the_pointwise_one() -> None:
    jax_arrays, torch_arrays = both_backends(small_config("qr-pick-place", [8, 4]))
    assert reward_shapes(jax_arrays) == reward_shapes(torch_arrays)
    assert jax_arrays[KEYPOINT_WEIGHT].shape == (3, 3, 3, 8)  # a 3x3 convolution of RGB
    assert jax_arrays["reward.abstraction_keypoints.1.weight"].shape == (8, 4)  # then 1x1
    # The abstraction reads 2 x 4 pointwise coordinates, 3 x 4 keypoints and peaks, 1 feature.
    assert jax_arrays["reward.abstraction.0.weight"].shape[0] == 8 + 12 + 1
    for arrays in (jax_arrays, torch_arrays):  # drawn, not left at zero
        assert np.std(arrays[KEYPOINT_WEIGHT]) > 0.1


@pytest.mark.parametrize(("env", "keypoints"), [("qr-pick-place", []), ("four-rooms", [8, 4])])
def test_no_keypoint_encoder_unless_asked_for_on_an_image_task(
    env: str, keypoints: list[int]
) -> None:
    for arrays in both_backends(small_config(env, keypoints)):
        assert not any("abstraction_keypoints" in name for name in arrays)
    if env == "qr-pick-place":
        assert arrays["reward.abstraction.0.weight"].shape[0] == 8 + 1


def test_the_skillset_decodes_states_through_the_keypoint_encoder() -> None:
    config = small_config("qr-pick-place", [8, 4])
    arrays = jax_learner.Learner(config).arrays()
    checkpoint = Checkpoint(meta={"config": config.model_dump(mode="json")}, arrays=arrays)
    skillset = Skillset.from_checkpoint(checkpoint)
    s_n = np.random.default_rng(0).random((6, skillset.env.obs_dim), dtype=np.float32)
    skills = skillset.decode_states(s_n, np.random.default_rng(1))
    assert skills.shape == (6, skillset.env.skill_dim) and np.all(np.isfinite(skills))
    # The same skills again from the same draws, and other skills when the keypoints change.
    np.testing.assert_array_equal(skillset.decode_states(s_n, np.random.default_rng(1)), skills)
    moved = {**arrays, KEYPOINT_WEIGHT: arrays[KEYPOINT_WEIGHT] + 1.0}
    other = Skillset.from_checkpoint(Checkpoint(meta=checkpoint.meta, arrays=moved))
    assert not np.allclose(other.decode_states(s_n, np.random.default_rng(1)), skills)
