"""The cure for stalled seeds in the four-rooms and qr-nav presets: a seed that stalls without
it learns with it.

Training seed 5 of ``four-rooms`` stalls under the earlier recipe (policy output scale 0.1, skill
side 1, the replay KL charged in full from the start): after 150 updates the reward's ``log q`` is
1.5 nats and stays near 1 to 1.5 until update 300 (``docs/algorithm.md``, "Why some seeds
stall"). With the preset's initial variety (``policy.init_scale``, ``skill_side.initial``) and
its free nats (``reward.kl_free_nats`` over ``kl_free_steps``) it reads 3.0 at update 150 and
4.5 at 300. Removing either part from the preset makes this test fail (measured at update 150:
1.05 without the free nats, 1.97 without the initial variety).

Training seed 3 of ``qr-nav`` stalled under that preset's earlier recipe (the same three
defaults): 3.667 nats after 2,000 updates, against 6.180 with the cure (``docs/algorithm.md``,
"A stall on qr-nav"). Its ``log q`` over updates 51 to 75 reads 3.67 with the preset, 2.10
without the cure, 0.64 without the free nats alone and 3.48 without the initial variety alone
(measured): on qr-nav the free nats carry the cure, so removing them makes this test fail.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("jax")

from backends.jax.learner import Learner  # noqa: E402
from opeb_cli.resolve import resolve_config  # noqa: E402

STALLING_SEED = 5
UPDATES = 150
LEARNING_LOG_Q = 2.5  # stalled runs read 1.1 to 1.7; learning ones 3.0 and more at update 150


@pytest.mark.slow
def test_a_seed_that_stalls_without_the_remedy_learns_with_the_preset():
    config = resolve_config(None, "four-rooms", None, [], STALLING_SEED, "jax")
    assert config.reward.kl_free_nats > 0 and config.policy.init_scale >= 1.0
    learner = Learner(config)
    log_q = [learner.step()["log_q"] for _ in range(UPDATES)]
    late = float(np.mean(log_q[-10:]))
    assert late > LEARNING_LOG_Q, (
        f"seed {STALLING_SEED} of four-rooms reads log q {late:.2f} after {UPDATES} updates: "
        "the latent channel stalled (docs/algorithm.md, 'Why some seeds stall')"
    )


QR_NAV_STALLING_SEED = 3
QR_NAV_UPDATES = 75
QR_NAV_LEARNING_LOG_Q = 3.0  # stalled: 2.10 without the cure, 0.64 without the free nats


@pytest.mark.slow
@pytest.mark.long
def test_a_qr_nav_seed_that_stalls_without_the_remedy_learns_with_the_preset():
    config = resolve_config(None, "qr-nav", None, [], QR_NAV_STALLING_SEED, "jax")
    learner = Learner(config)
    log_q = [learner.step()["log_q"] for _ in range(QR_NAV_UPDATES)]
    late = float(np.mean(log_q[-25:]))
    assert late > QR_NAV_LEARNING_LOG_Q, (
        f"seed {QR_NAV_STALLING_SEED} of qr-nav reads log q {late:.2f} over updates 51 to "
        f"{QR_NAV_UPDATES}: the latent channel stalled (docs/algorithm.md, 'A stall on qr-nav')"
    )
