"""Figures of a skillset: the entropy panels of the paper's figures 6 to 9, for any environment.

The panels are drawn from fresh executions of the frozen skillset (see ``evaluation.md``):
``H(S_n)``, the ground-truth terminal states of 1,000 random skills; ``H(S_n | Z)``, repeated
executions of 4 random skills; ``H(Z)`` with ``H(Z | S_n)``, the skill cube, those skills, and
skills decoded back through the training posterior from the abstraction and from the latent
model. Each (x, y) part of the ground truth (the agent, and the object in pick-and-place) gets a
row; the image tasks are drawn in their ground-truth positions, since an image is no position.
matplotlib is imported inside the functions and draws with its Agg canvas, without pyplot's
global state.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from opeb_cli.evaluation import Samples, collect_samples, execute_skills
from opeb_cli.skillset import Skillset

SPREAD_SKILLS = 1_000
PICKED_SKILLS = 4
REPEATS = 100
DECODED_PER_SKILL = 30
COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:orange")


def draw_entropies(skillset: Skillset, out_path: str | Path, seed: int = 0) -> Path:
    """Draw the entropy panels of ``skillset`` into the PNG ``out_path``; return the path."""
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    entropy_figure(skillset, seed).savefig(out_path, dpi=110)
    return out_path


def coordinate_pairs(dim: int) -> list[tuple[int, int]]:
    """The ``(x, y)`` index pairs a ``dim``-dimensional vector is drawn as: ``(0, 1), (2, 3)``."""
    if dim < 2:
        return [(0, 0)]
    pairs = [(index, index + 1) for index in range(0, dim - 1, 2)]
    if dim % 2:
        pairs.append((dim - 2, dim - 1))
    return pairs


def entropy_figure(skillset: Skillset, seed: int = 0) -> Any:
    """The matplotlib ``Figure`` of :func:`draw_entropies`.

    One row per part of the ground truth (the agent; the object in pick-and-place): where random
    skills end, and where repeated runs of 4 skills end; the third column shows the skill cube's
    coordinates, two per row, with the skills decoded back.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    env = skillset.env
    rng = np.random.default_rng([seed, 2])
    spread = collect_samples(skillset, SPREAD_SKILLS, seed)
    picked = skillset.sample_skills(rng, PICKED_SKILLS)
    repeated = execute_skills(skillset, np.repeat(picked, REPEATS, axis=0), rng)
    decoded = _decode(skillset, repeated, rng)
    truth_pairs = coordinate_pairs(env.truth_dim)
    skill_pairs = coordinate_pairs(env.skill_dim)
    rows = max(len(truth_pairs), len(skill_pairs))

    figure = Figure(figsize=(16, 6.2 * rows), layout="constrained")
    FigureCanvasAgg(figure)
    axes = np.asarray(figure.subplots(rows, 3)).reshape(rows, 3)
    for row in range(rows):
        if row < len(truth_pairs):
            pair, part = truth_pairs[row], _part_name(env, row, len(truth_pairs))
            _draw_terminal_states(axes[row, 0], spread, skillset, pair, part)
            _draw_repeated_states(axes[row, 1], repeated, skillset, pair, part)
        else:
            axes[row, 0].set_axis_off()
            axes[row, 1].set_axis_off()
        if row < len(skill_pairs):
            _draw_skills(axes[row, 2], skillset, picked, decoded, skill_pairs[row])
        else:
            axes[row, 2].set_axis_off()
    _skill_legend(figure)
    figure.suptitle(
        f"{env.name}: entropies of the skillset (skill cube side l = {skillset.side:.3g})",
        fontsize=14,
    )
    return figure


def _part_name(env: Any, row: int, parts: int) -> str:
    if parts == 1:
        return ""
    names = env.truth_parts
    return f", {names[row]}" if row < len(names) else f", part {row + 1}"


def _truth_axes(
    ax: Any, points: np.ndarray, skillset: Skillset, pair: tuple[int, int], title: str
) -> None:
    from matplotlib.patches import Rectangle

    if skillset.env.truth_bounds is not None:  # a box of unequal sides (a Gymnasium Box space)
        _bounded_axes(ax, skillset.env.truth_bounds, pair)
        _label_truth_axes(ax, skillset, pair, title)
        return
    half_width = skillset.env.truth_half_width
    if half_width is None:  # no declared arena: frame the points
        half_width = float(np.max(np.abs(points[np.isfinite(points)]), initial=1e-3)) * 1.05
    else:
        side = 2 * half_width
        wall = Rectangle((-half_width, -half_width), side, side, fill=False, lw=2.5, color="0.25")
        ax.add_patch(wall)
    margin = 0.16 * half_width
    ax.set_xlim(-half_width - margin, half_width + margin)
    ax.set_ylim(-half_width - margin, half_width + margin)
    ax.set_aspect("equal")
    _label_truth_axes(ax, skillset, pair, title)


def _bounded_axes(ax: Any, bounds: tuple[tuple[float, ...], ...], pair: tuple[int, int]) -> None:
    """Frame the box ``low <= truth <= high`` of coordinates ``pair``, each axis its own scale."""
    from matplotlib.patches import Rectangle

    low, high = bounds
    (x_low, y_low), (x_high, y_high) = (low[pair[0]], low[pair[1]]), (high[pair[0]], high[pair[1]])
    ax.add_patch(
        Rectangle((x_low, y_low), x_high - x_low, y_high - y_low, fill=False, lw=2.5, color="0.25")
    )
    x_margin, y_margin = 0.05 * (x_high - x_low), 0.05 * (y_high - y_low)
    ax.set_xlim(x_low - x_margin, x_high + x_margin)
    ax.set_ylim(y_low - y_margin, y_high + y_margin)


def _label_truth_axes(ax: Any, skillset: Skillset, pair: tuple[int, int], title: str) -> None:
    labels = skillset.env.truth_labels
    ax.set_xlabel(labels[pair[0]] if len(labels) > pair[0] else f"truth {pair[0]}")
    ax.set_ylabel(labels[pair[1]] if len(labels) > pair[1] else f"truth {pair[1]}")
    ax.set_title(title)


def _draw_terminal_states(
    ax: Any, spread: Samples, skillset: Skillset, pair: tuple[int, int], part: str
) -> None:
    points = spread.truth[:, list(pair)]
    ax.scatter(points[:, 0], points[:, 1], s=6, color="tab:purple", alpha=0.6)
    title = f"H(S_n){part}: where {len(spread.z):,} random skills end"
    _truth_axes(ax, points, skillset, pair, title)


def _draw_repeated_states(
    ax: Any, repeated: Samples, skillset: Skillset, pair: tuple[int, int], part: str
) -> None:
    points = repeated.truth[:, list(pair)]
    for index, chunk in enumerate(np.split(points, PICKED_SKILLS)):
        ax.scatter(chunk[:, 0], chunk[:, 1], s=8, color=COLOURS[index], alpha=0.7)
    title = f"H(S_n | Z){part}: {PICKED_SKILLS} skills, each run {REPEATS} times"
    _truth_axes(ax, points, skillset, pair, title)


def _decode(
    skillset: Skillset, repeated: Samples, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per picked skill: skills decoded from its ``s_n`` (abstraction) and from its actions."""
    states = np.split(repeated.s_n, PICKED_SKILLS)
    actions = np.split(repeated.a, PICKED_SKILLS)
    return [
        (
            skillset.decode_states(states[index][:DECODED_PER_SKILL], rng),
            skillset.decode_actions(actions[index][:DECODED_PER_SKILL], rng),
        )
        for index in range(PICKED_SKILLS)
    ]


def _draw_skills(
    ax: Any,
    skillset: Skillset,
    picked: np.ndarray,
    decoded: list[tuple[np.ndarray, np.ndarray]],
    pair: tuple[int, int],
) -> None:
    from matplotlib.patches import Rectangle

    side = skillset.side
    ax.add_patch(Rectangle((-side / 2, -side / 2), side, side, fill=False, lw=2.5, color="black"))
    cols = list(pair)
    for index, colour in enumerate(COLOURS[:PICKED_SKILLS]):
        from_states, from_actions = (points[:, cols] for points in decoded[index])
        ax.scatter(*from_states.T, s=40, marker="o", facecolors="none", edgecolors=colour)
        ax.scatter(*from_actions.T, s=40, marker="s", facecolors="none", edgecolors=colour)
        ax.scatter(
            *picked[index, cols], s=160, marker="s", color=colour, edgecolors="black", zorder=3
        )
    everything = np.concatenate(
        [points[:, cols] for pair_points in decoded for points in pair_points]
    )
    limit = _skill_limit(side, everything)
    ax.set_xlim(-limit, limit)
    ax.set_ylim(-limit, limit)
    ax.set_aspect("equal")
    ax.set_xlabel(f"skill coordinate z_{pair[0] + 1}")
    ax.set_ylabel(f"skill coordinate z_{pair[1] + 1}")
    ax.set_title(f"H(Z) and H(Z | S_n): skills (z_{pair[0] + 1}, z_{pair[1] + 1}) decoded back")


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
