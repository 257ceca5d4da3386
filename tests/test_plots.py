"""The entropy figure of a checkpoint's skillset: three readable panels in a PNG."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from backends import core
from environments import get_environment
from opeb_cli import plots
from opeb_cli.checkpoint import Checkpoint
from opeb_cli.config import Config, abstraction_encoder_sizes, policy_sizes_of
from opeb_cli.skillset import Skillset, mlp_to_arrays

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def random_mlp(rng: np.random.Generator, sizes: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    return [
        (
            rng.normal(0, 1 / math.sqrt(n_in), (n_in, n_out)).astype(np.float32),
            np.zeros(n_out, dtype=np.float32),
        )
        for n_in, n_out in zip(sizes[:-1], sizes[1:])
    ]


def synthetic_skillset(side: float = 1.5, seed: int = 0, env_name: str = "four-rooms") -> Skillset:
    """A skillset with random small networks, laid out as a checkpoint stores them."""
    rng = np.random.default_rng(seed)
    config = Config(env=env_name)
    env, latent, hidden = get_environment(env_name), config.reward.latent_dim, config.reward.hidden
    sizes = policy_sizes_of(config, env)
    n_theta = core.count_parameters(sizes)
    arrays = {
        "policy.theta": rng.normal(0, 0.3, n_theta).astype(np.float32),
        "skill_side.log_side": np.asarray(math.log(side), dtype=np.float32),
        "reward.obs_mean": np.zeros(env.obs_dim, dtype=np.float32),
        "reward.obs_std": np.full(env.obs_dim, 0.5, dtype=np.float32),
    }
    encoder = abstraction_encoder_sizes(env)
    networks = {
        "latent_model": [env.action_dim, *hidden, 2 * latent],
        "abstraction": [2 * encoder[-1] if encoder else env.obs_dim, *hidden, 2 * latent],
        "posterior": [latent, *hidden, 2 * env.skill_dim],
    }
    if encoder:
        networks["abstraction_encoder"] = encoder
    for name, sizes in networks.items():
        arrays |= mlp_to_arrays(random_mlp(rng, sizes), f"reward.{name}")
    return Skillset.from_checkpoint(Checkpoint(meta={"config": config.model_dump()}, arrays=arrays))


def test_entropy_figure_has_the_three_panels_of_figure_six() -> None:
    figure = plots.entropy_figure(synthetic_skillset(), seed=0)
    titles = [ax.get_title() for ax in figure.axes]
    assert len(figure.axes) == 3
    assert titles[0].startswith("H(S_n)") and titles[1].startswith("H(S_n | Z)")
    assert titles[2].startswith("H(Z)")
    assert "four-rooms" in figure.get_suptitle() and "1.5" in figure.get_suptitle()


def test_draw_entropies_writes_a_png(tmp_path) -> None:
    path = plots.draw_entropies(synthetic_skillset(), tmp_path / "figs" / "entropies.png", seed=1)
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC)
    assert len(data) > 30_000


def test_an_environment_without_a_declared_arena_is_framed_by_its_points() -> None:
    skillset = synthetic_skillset()
    skillset.env = dataclasses.replace(skillset.env, name="elsewhere", truth_half_width=None)
    figure = plots.entropy_figure(skillset)
    assert len(figure.axes) == 3 and "elsewhere" in figure.get_suptitle()


@pytest.mark.parametrize(
    "dim, pairs", [(1, [(0, 0)]), (2, [(0, 1)]), (3, [(0, 1), (1, 2)]), (4, [(0, 1), (2, 3)])]
)
def test_coordinate_pairs_cover_every_dimension(dim, pairs) -> None:
    assert plots.coordinate_pairs(dim) == pairs


def test_pick_and_place_figures_have_an_agent_row_and_an_object_row() -> None:
    env = get_environment("four-rooms-pick-place")
    figure = plots.entropy_figure(synthetic_skillset(env_name=env.name), seed=0)
    titles = [ax.get_title() for ax in figure.axes]
    assert len(figure.axes) == 6
    assert titles[0].startswith("H(S_n), agent") and titles[3].startswith("H(S_n), object")
    assert titles[4].startswith("H(S_n | Z), object") and "z_3, z_4" in titles[5]


def test_image_task_figures_draw_ground_truth_positions() -> None:
    figure = plots.entropy_figure(synthetic_skillset(env_name="qr-nav"), seed=0)
    assert len(figure.axes) == 3 and "qr-nav" in figure.get_suptitle()
    assert figure.axes[0].get_xlim()[1] > 1.0  # the whole [-1, 1] square is shown
