"""The skillset's step-size schedule (``policy.lr_final_fraction``) in both backends, and the
``qr-pick-place`` preset's constant step.

On ``qr-pick-place`` the first grips of a skillset join slowly, over hundreds of updates. With
the step sizes decayed to a tenth by the last update, seed 2 gripped first in only 54% of its
skills and read 6.03 nats; with a constant step, in all of them, and 7.35 (``docs/algorithm.md``,
"A constant step size joins the first grips"). A run long enough to show that costs most of an hour,
so the preset's value is pinned here, beside the schedule it sets.
"""

from __future__ import annotations

import pytest

jax = pytest.importorskip("jax")
torch = pytest.importorskip("torch")

import presets  # noqa: E402
from backends.jax.pathwise import decaying  # noqa: E402
from backends.torch.steps import SkillsetRule  # noqa: E402
from opeb_cli.config import Config  # noqa: E402

STEPS_PER_UPDATE = 5
LR = 2e-3


def config_with(fraction: float) -> Config:
    return Config.model_validate(
        {
            "env": "four-rooms",
            "budget": {"updates": 40},
            "policy": {"lr": LR, "lr_final_fraction": fraction},
        }
    )


@pytest.mark.parametrize("fraction", [1.0, 0.1])
def test_both_backends_decay_the_policy_step_to_the_same_final_fraction(fraction: float) -> None:
    config = config_with(fraction)
    total = config.budget.updates * STEPS_PER_UPDATE
    jax_schedule = decaying(config, config.policy.lr, STEPS_PER_UPDATE)
    torch_rule = SkillsetRule.from_config(config, "adam", STEPS_PER_UPDATE)
    final = LR * fraction
    for step, expected in [
        (0, LR),
        (total // 2, (LR + final) / 2),
        (total, final),
        (2 * total, final),
    ]:
        # Beyond its total number of steps the schedule stays at its final value.
        assert float(jax_schedule(step)) == pytest.approx(expected, rel=1e-6)
        assert float(torch_rule.policy(torch.tensor(float(step)))) == pytest.approx(
            expected, rel=1e-6
        )


def test_qr_pick_place_keeps_its_policy_and_skill_side_steps_constant() -> None:
    config = Config.model_validate(presets.load("qr-pick-place"))
    total = config.budget.updates * config.policy.steps_per_update
    rule = SkillsetRule.from_config(config, "adam", config.policy.steps_per_update)
    last = torch.tensor(float(total))
    assert float(rule.policy(last)) == pytest.approx(config.policy.lr)
    assert float(rule.side(last)) == pytest.approx(config.skill_side.lr)
    assert float(decaying(config, config.policy.lr, config.policy.steps_per_update)(total)) == (
        pytest.approx(config.policy.lr)
    )
