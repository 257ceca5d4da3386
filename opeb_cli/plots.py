"""Figures of a skillset: the three entropy panels of the paper's figure 6 (four-rooms).

The panels are drawn from fresh executions of the frozen skillset (see ``evaluation.md``):
``H(S_n)``, the terminal offsets of 1,000 random skills; ``H(S_n | Z)``, repeated executions of 4
random skills; ``H(Z)`` with ``H(Z | S_n)``, the skill cube, those skills, and skills decoded back
through the training posterior from the abstraction and from the latent model. matplotlib is
imported inside the functions and draws with its Agg canvas, without pyplot's global state.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from environments import four_rooms
from opeb_cli.evaluation import Samples, collect_samples, execute_skills
from opeb_cli.skillset import Skillset

SPREAD_SKILLS = 1_000
PICKED_SKILLS = 4
REPEATS = 100
DECODED_PER_SKILL = 30
COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:orange")
ARENA_HALF_WIDTH = {four_rooms.FOUR_ROOMS.name: four_rooms.WALL}


def draw_entropies(skillset: Skillset, out_path: str | Path, seed: int = 0) -> Path:
    """Draw the three entropy panels of ``skillset`` into the PNG ``out_path``; return the path."""
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    entropy_figure(skillset, seed).savefig(out_path, dpi=110)
    return out_path


def entropy_figure(skillset: Skillset, seed: int = 0) -> Any:
    """The matplotlib ``Figure`` of :func:`draw_entropies`, with its three axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    half_width = _arena_half_width(skillset)
    rng = np.random.default_rng([seed, 2])
    spread = collect_samples(skillset, SPREAD_SKILLS, seed)
    picked = skillset.sample_skills(rng, PICKED_SKILLS)
    repeated = execute_skills(skillset, np.repeat(picked, REPEATS, axis=0), rng)

    figure = Figure(figsize=(16, 6.2), layout="constrained")
    FigureCanvasAgg(figure)
    left, middle, right = figure.subplots(1, 3)
    _draw_terminal_states(left, spread, half_width, skillset)
    _draw_repeated_states(middle, repeated, half_width, skillset)
    _draw_skills(right, skillset, picked, repeated, rng)
    _skill_legend(figure)
    figure.suptitle(
        f"{skillset.env.name}: entropies of the skillset (skill cube side l = {skillset.side:.3g})",
        fontsize=14,
    )
    return figure


def _arena_half_width(skillset: Skillset) -> float:
    env = skillset.env
    if env.name not in ARENA_HALF_WIDTH:
        raise NotImplementedError(
            f"entropy figures are drawn for {', '.join(ARENA_HALF_WIDTH)} only, not {env.name!r}"
        )
    return ARENA_HALF_WIDTH[env.name]


def _room_axes(ax: Any, half_width: float, skillset: Skillset, title: str) -> None:
    from matplotlib.patches import Rectangle

    side = 2 * half_width
    wall = Rectangle((-half_width, -half_width), side, side, fill=False, lw=2.5, color="0.25")
    ax.add_patch(wall)
    margin = 0.08 * side
    ax.set_xlim(-half_width - margin, half_width + margin)
    ax.set_ylim(-half_width - margin, half_width + margin)
    ax.set_aspect("equal")
    x_label, y_label = skillset.env.truth_labels or ("x", "y")
    ax.set_xlabel(f"{x_label} from the room centre")
    ax.set_ylabel(f"{y_label} from the room centre")
    ax.set_title(title)


def _draw_terminal_states(ax: Any, spread: Samples, half_width: float, skillset: Skillset) -> None:
    ax.scatter(spread.truth[:, 0], spread.truth[:, 1], s=6, color="tab:purple", alpha=0.6)
    title = f"H(S_n): where {len(spread.z):,} random skills end"
    _room_axes(ax, half_width, skillset, title)


def _draw_repeated_states(
    ax: Any, repeated: Samples, half_width: float, skillset: Skillset
) -> None:
    for index, points in enumerate(np.split(repeated.truth, PICKED_SKILLS)):
        ax.scatter(points[:, 0], points[:, 1], s=8, color=COLOURS[index], alpha=0.7)
    title = f"H(S_n | Z): {PICKED_SKILLS} skills, each run {REPEATS} times"
    _room_axes(ax, half_width, skillset, title)


def _draw_skills(
    ax: Any, skillset: Skillset, picked: np.ndarray, repeated: Samples, rng: np.random.Generator
) -> None:
    from matplotlib.patches import Rectangle

    side = skillset.side
    ax.add_patch(Rectangle((-side / 2, -side / 2), side, side, fill=False, lw=2.5, color="black"))
    states = np.split(repeated.s_n, PICKED_SKILLS)
    actions = np.split(repeated.a, PICKED_SKILLS)
    decoded = []
    for index, colour in enumerate(COLOURS[:PICKED_SKILLS]):
        from_states = skillset.decode_states(states[index][:DECODED_PER_SKILL], rng)
        from_actions = skillset.decode_actions(actions[index][:DECODED_PER_SKILL], rng)
        ax.scatter(*from_states.T, s=40, marker="o", facecolors="none", edgecolors=colour)
        ax.scatter(*from_actions.T, s=40, marker="s", facecolors="none", edgecolors=colour)
        ax.scatter(*picked[index], s=160, marker="s", color=colour, edgecolors="black", zorder=3)
        decoded += [from_states, from_actions]
    limit = _skill_limit(side, np.concatenate(decoded))
    ax.set_xlim(-limit, limit)
    ax.set_ylim(-limit, limit)
    ax.set_aspect("equal")
    ax.set_xlabel("skill coordinate z_1")
    ax.set_ylabel("skill coordinate z_2")
    ax.set_title("H(Z) and H(Z | S_n): skills and the skills decoded back")


def _skill_limit(side: float, decoded: np.ndarray) -> float:
    """Show the cube with a margin, and decoded skills up to twice as far out."""
    finite = decoded[np.isfinite(decoded)]
    reach = float(np.max(np.abs(finite))) * 1.05 if finite.size else 0.0
    return min(max(0.6 * side, reach), 1.0 * side)


def _skill_legend(figure: Any) -> None:
    from matplotlib.lines import Line2D

    def marker(style: dict[str, Any], label: str) -> Line2D:
        return Line2D([], [], linestyle="none", markersize=9, color="0.3", label=label, **style)

    handles = [
        Line2D([], [], color="black", lw=2.5, label="skill cube"),
        marker({"marker": "s", "markeredgecolor": "black"}, "sampled skill z (one colour each)"),
        marker({"marker": "o", "markerfacecolor": "none"}, "z decoded from s_n (abstraction)"),
        marker({"marker": "s", "markerfacecolor": "none"}, "z decoded from a (latent model)"),
    ]
    figure.legend(handles=handles, loc="outside lower center", ncol=4, frameon=False)
