"""The training configuration: pydantic v2 models, unknown keys forbidden, every field documented.

Resolution order (later wins): these defaults < a preset < a ``--config`` YAML file < ``--set``
overrides. Names are plain words; the docstrings map them to the paper's symbols.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, get_args, get_origin

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

# Bounds on sizes that pass validation but could never run. Each is far above any useful value
# and keeps the arrays it shapes addressable; what a machine's memory can hold is checked before
# a run starts, against the whole config (opeb_cli.preflight).
MAX_WIDTH = 16_384  # a hidden layer: a 16,384 x 16,384 float32 matrix is already 1 GiB
MAX_BATCH = 1 << 24  # skills, transitions or samples in one array (16.8 million)
MAX_MEMBERS = 1_024  # networks in an ensemble, candidates, latent dimensions, groups
MAX_STEP_COUNT = 2**31 - 1  # optimiser and schedule step counters are int32 in the backends

Width = Annotated[int, Field(ge=1, le=MAX_WIDTH)]


class _Section(BaseModel):
    # NaN and infinity are refused everywhere: no setting of a run means "unbounded" by them.
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_booleans_for_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        """``true`` is not the number 1: a number field (or list of numbers) refuses booleans."""
        annotation = cls.model_fields[info.field_name].annotation
        if _takes_numbers(annotation) and (
            isinstance(value, bool)
            or (isinstance(value, list) and any(isinstance(item, bool) for item in value))
        ):
            raise ValueError("expected a number, not a boolean")
        return value


def _takes_numbers(annotation: Any) -> bool:
    """Whether a field's type is a number (or a list of numbers) and not a boolean."""
    if annotation in (int, float):
        return True
    origin, args = get_origin(annotation), get_args(annotation)
    if origin is Annotated:
        return _takes_numbers(args[0])
    if origin is list:
        return bool(args) and _takes_numbers(args[0])
    if args and bool not in args:  # float | None
        return any(_takes_numbers(arg) for arg in args if arg is not type(None))
    return False


class BudgetConfig(_Section):
    updates: int = Field(
        300, ge=1, description="Phase-2 updates (each follows one interaction phase)."
    )
    seconds: float | None = Field(
        None, gt=0, description="Wall-clock cap on training in seconds; null means none."
    )


class InteractionConfig(_Section):
    skills_per_phase: int = Field(
        256,
        ge=1,
        le=MAX_BATCH,
        description="Skills executed in each phase 1 (greedily unless explore_scale).",
    )
    replay_capacity: int = Field(
        4096,
        ge=1,
        le=MAX_BATCH,
        description="Transitions (s0, a, s_n) kept in the replay buffer (FIFO).",
    )
    recent_fraction: float = Field(
        0.5, ge=0, le=1, description="Share of each replay batch drawn from the newest phase."
    )
    explore_scale: float = Field(
        0.0,
        ge=0,
        description="Std of the Gaussian noise added to every entry of theta for a phase's "
        "exploring skills (exploration in skillset space); 0 executes every skill greedily.",
    )
    explore_fraction: float = Field(
        0.5,
        gt=0,
        lt=1,
        description="Share of each phase's skills executed by perturbed skillsets when "
        "explore_scale > 0; the others run greedily.",
    )
    explore_groups: int = Field(
        4,
        ge=1,
        le=MAX_MEMBERS,
        description="Perturbed skillsets (fresh noise each phase) sharing a phase's exploring "
        "skills equally.",
    )

    @model_validator(mode="after")
    def _groups_have_skills(self) -> InteractionConfig:
        if self.explore_scale > 0 and exploring_layout(self)[1] == 0:
            raise ValueError(
                f"explore_groups={self.explore_groups} perturbed skillsets cannot share "
                f"{int(self.skills_per_phase * self.explore_fraction)} exploring skills "
                "(skills_per_phase x explore_fraction); lower explore_groups or raise "
                "skills_per_phase"
            )
        return self


def exploring_layout(interaction: InteractionConfig) -> tuple[int, int]:
    """``(greedy, per_group)``: a phase's first ``greedy`` skills run the greedy skillset, then
    each of ``explore_groups`` perturbed skillsets runs ``per_group`` skills (``(K, 0)`` when
    exploration is off)."""
    skills = interaction.skills_per_phase
    if interaction.explore_scale == 0:
        return skills, 0
    per_group = int(skills * interaction.explore_fraction) // interaction.explore_groups
    return skills - per_group * interaction.explore_groups, per_group


class PolicyConfig(_Section):
    hidden: list[Width] = Field(
        [32], description="Hidden widths of the skill-conditioned policy pi."
    )
    activation: Literal["tanh", "relu", "elu"] = Field(
        "tanh", description="Hidden-layer activation of the policy."
    )
    init_scale: float = Field(
        0.1,
        gt=0,
        description="Scale of the policy's initial output layer (small: skills start close).",
    )
    centre_outputs: bool = Field(
        False,
        description=(
            "Shift the initial output layer's bias so that every action's pre-squash output "
            "averages 0 over the initial skill cube: each action, a grip's sign included, then "
            "takes both signs across the first phases' skills (docs/algorithm.md, 'Grips the "
            "gradient cannot see')."
        ),
    )
    lr: float = Field(
        1e-3, gt=0, description="Step size of the inner actor f_lambda, which outputs theta."
    )
    lr_final_fraction: float = Field(
        1.0, gt=0, le=1, description="Step size decays linearly to lr x this by the last update."
    )
    batch: int = Field(
        256, ge=1, le=MAX_BATCH, description="Skills per skillset (inner-actor) step."
    )
    optimizer: Literal["adam", "sgd"] = Field(
        "adam", description="Update rule of the inner actor on theta."
    )
    adam_beta1: float = Field(
        0.9,
        ge=0,
        lt=1,
        description=(
            "Decay of Adam's first moment on theta (optimizer: adam): closer to 1 averages the "
            "gradient estimate over more steps before Adam scales it (docs/estimators.md)."
        ),
    )
    max_grad_norm: float = Field(
        0.0,
        ge=0,
        description=(
            "Above 0: the gradient (or its estimate) on theta, and on the paper estimator's "
            "f_lambda, is scaled down to at most this Euclidean norm before each step; with "
            "optimizer: sgd a step then never exceeds lr x this (docs/estimators.md). 0: as it is."
        ),
    )
    steps_per_update: int = Field(
        5,
        ge=1,
        le=MAX_MEMBERS,
        description="Inner-actor steps per update, spread over the reward-function steps.",
    )


class SkillSideConfig(_Section):
    initial: float = Field(1.0, gt=0, description="Initial side l of the skill cube [-l/2, l/2]^d.")
    minimum: float = Field(0.05, gt=0, description="Smallest side the outer actor may choose.")
    maximum: float = Field(20.0, gt=0, description="Largest side the outer actor may choose.")
    noise: float = Field(
        0.1, ge=0, description="Std of log l~ around log l for outer-bandit candidates."
    )
    lr: float = Field(1e-2, gt=0, description="Step size of the outer actor f_psi (on log l).")
    learn: bool = Field(True, description="Let the outer bandit move l; false keeps it fixed.")

    @model_validator(mode="after")
    def _initial_within_bounds(self) -> SkillSideConfig:
        if not self.minimum <= self.initial <= self.maximum:
            raise ValueError(
                f"minimum <= initial <= maximum must hold (got minimum={self.minimum:g}, "
                f"initial={self.initial:g}, maximum={self.maximum:g})"
            )
        return self


class RewardConfig(_Section):
    latent_dim: int = Field(
        2, ge=1, le=MAX_MEMBERS, description="Dimension of z_n, the latent of p_eta and p_alpha."
    )
    hidden: list[Width] = Field(
        [64, 64], description="Hidden widths of p_eta, p_alpha, q_phi, Q_KL."
    )
    activation: Literal["tanh", "relu", "elu"] = Field(
        "elu", description="Hidden-layer activation of the reward functions' networks."
    )
    batch: int = Field(
        128,
        ge=1,
        le=MAX_BATCH,
        description="Skills and replay transitions per reward-function step.",
    )
    inner_steps: int = Field(
        40, ge=1, le=MAX_MEMBERS, description="Reward-function steps per update (Eq. 7)."
    )
    lr: float = Field(
        1e-3, gt=0, description="Adam step size of the latent model, abstraction, posterior."
    )
    kl_critic_lr: float = Field(1e-3, gt=0, description="Adam step size of the KL critic Q_KL.")
    latent_min_log_std: float = Field(
        -4.0,
        ge=-9.0,
        le=2.0,
        description="Floor of log std of p_eta and p_alpha, whose means lie in [-1, 1].",
    )
    kl_critics: int = Field(
        4,
        ge=1,
        le=MAX_MEMBERS,
        description="KL critics in the ensemble (each fitted to its own replay batch).",
    )
    kl_warmup_steps: int = Field(
        0,
        ge=0,
        description=(
            "Steps of the shared reward networks (reward.inner_steps per update) over which the "
            "replay KL's weight in Eq. 7 rises linearly from kl_warmup_start to 1 (0: 1 from "
            "the start). The per-parameter copies' fine-tuning keeps weight 1."
        ),
    )
    kl_warmup_start: float = Field(
        0.1, ge=0, le=1, description="The replay KL's weight in Eq. 7 at the first step."
    )
    kl_pessimism: float = Field(
        1.0, ge=0, description="The skillset sees mean + this x std of the KL critics' ensemble."
    )
    kl_estimator: Literal["closed-form", "one-sample"] = Field(
        "closed-form", description="Eq. 7's KL on replay: exact expectation or the paper's sample."
    )
    kl_balance: float = Field(
        0.5,
        gt=0,
        lt=1,
        description=(
            "Share of the replay KL's gradient in Eq. 7 that moves the abstraction towards the "
            "latent model (the rest pulls the latent model back); 0.5 is the plain KL."
        ),
    )
    abstraction_keypoints: list[Width] = Field(
        [],
        max_length=4,
        description=(
            "Image tasks: channels of a keypoint encoder beside the abstraction's pointwise one "
            "(a 3x3 convolution to the first, 1x1 convolutions to the rest; each last-layer map "
            "gives its soft-argmax position and peak). [] reads the pointwise encoder alone."
        ),
    )
    kl_free_nats: float = Field(
        0.0,
        ge=0,
        le=100,
        description=(
            "Eq. 7 charges the shared networks' mean replay KL only above this many nats (free "
            "bits), falling to 0 over kl_free_steps; 0 charges all of it."
        ),
    )
    kl_free_steps: int = Field(
        0,
        ge=0,
        le=MAX_STEP_COUNT,
        description=(
            "Steps of the shared reward networks over which kl_free_nats falls linearly to 0 "
            "(0: it stays)."
        ),
    )


class PerParameterConfig(_Section):
    noise: float = Field(0.05, gt=0, description="Std of the noisy value theta~_i of candidate i.")
    candidates: int = Field(
        1,
        ge=1,
        le=MAX_MEMBERS,
        description="Antithetic candidate pairs per parameter copy per step.",
    )
    inner_steps: int = Field(
        5,
        ge=1,
        le=MAX_MEMBERS,
        description="Fine-tuning steps of each copy's reward functions per update.",
    )
    batch: int = Field(
        64, ge=1, le=MAX_BATCH, description="Skills and replay transitions per copy per step."
    )
    copy_lr: float = Field(
        1e-5, ge=0, description="Step size of the copies' fine-tuning; 0 keeps them warm-started."
    )
    copy_optimizer: Literal["adam", "sgd"] = Field(
        "adam", description="Update rule of the copies' fine-tuning."
    )
    critic_lr: float = Field(
        0.05, gt=0, description="Step size of each inner critic Q_kappa_i and of the side's Q_nu."
    )


class PaperConfig(_Section):
    """The ``paper`` estimator (appendices C and D): nested bandit actor-critics and persistent
    parameter-specific reward functions. ``policy.lr`` steps the inner actor ``f_lambda``,
    ``skill_side.lr`` the outer actor ``f_psi`` and ``skill_side.noise`` is the std of ``log l~``.
    """

    noise: float = Field(
        0.05, gt=0, description="Std of the noisy i-th parameter theta~_i around f_lambda(l~)_i."
    )
    candidates: int = Field(
        1,
        ge=1,
        le=MAX_MEMBERS,
        description="Antithetic candidate blocks per copy per step (4 candidates each when the "
        "skill side is learned: +-theta~_i x +-log l~; else 2).",
    )
    inner_steps: int = Field(
        10,
        ge=1,
        le=MAX_MEMBERS,
        description="Eq.-7 steps of each persistent copy per update (one candidate block each).",
    )
    batch: int = Field(
        32, ge=1, le=MAX_BATCH, description="Skills and replay transitions per copy per step."
    )
    copy_lr: float = Field(
        2e-3,
        ge=0,
        description="Adam step size of the persistent copies' p_eta, p_alpha, q_phi, "
        "Q_KL (0 keeps them at their initial values).",
    )
    critic_lr: float = Field(
        0.5,
        gt=0,
        lt=2,
        description="Normalised (NLMS) step of each inner critic Q_kappa_i on its candidates' "
        "rewards.",
    )
    outer_critic_lr: float = Field(
        0.5, gt=0, lt=2, description="Normalised (NLMS) step of the outer critic Q_nu."
    )
    outer_candidates: int = Field(
        8,
        ge=1,
        le=MAX_MEMBERS,
        description="Antithetic pairs of log l~ per update on which Q_nu is fitted to the inner "
        "critics' value at f_lambda(l~).",
    )
    outer_steps: int = Field(5, ge=1, le=MAX_MEMBERS, description="SGD steps of Q_nu per update.")
    l_conditioned: bool = Field(
        True,
        description="f_lambda(l) = base + slope x (log l - log skill_side.initial); false keeps "
        "slope at 0 (a free theta that a change of l does not move).",
    )
    copies: Literal["persistent", "rebuilt"] = Field(
        "persistent",
        description="persistent: each copy keeps its networks and Adam state across updates (the "
        "paper); rebuilt: every update starts each copy afresh from the shared networks, with a "
        "fresh Adam state (as per-parameter does; an ablation).",
    )
    outer_critic: bool = Field(
        True,
        description="true: the outer actor ascends Q_nu (the paper); false: it follows the inner "
        "critics' mean slope in log l~ directly, a finite difference with no outer critic (an "
        "ablation).",
    )


class VicConfig(_Section):
    """Variational Intrinsic Control (Gregor et al. 2016), open-loop: skills from the fixed cube."""

    exploration_noise: float = Field(
        0.3,
        gt=0,
        description="Std of the Gaussian noise on the policy's pre-squash output (the "
        "policy-gradient exploration); evaluation runs the greedy action.",
    )
    skills_per_update: int = Field(
        128,
        ge=1,
        le=MAX_BATCH,
        description="Skills per update, each executed twice (antithetic noise).",
    )
    posterior_steps: int = Field(
        20,
        ge=1,
        le=MAX_MEMBERS,
        description="Adam steps of q(z | s_n) per update on that update's rollouts.",
    )
    posterior_hidden: list[Width] = Field(
        [64, 64], description="Hidden widths of the posterior's two halves (s_n to latent, on)."
    )
    posterior_lr: float = Field(1e-3, gt=0, description="Adam step size of the posterior.")


class GcrlConfig(_Section):
    """Goal-conditioned RL: variational GCRL (Choi et al. 2021), RIG (Nair et al. 2018) on images.

    The skill is the goal; the reward of reaching ``s_n`` is a fixed posterior's log-density.
    """

    goal_side: float = Field(
        2.0,
        gt=0,
        description="Side of the fixed goal cube [-side/2, side/2]^d: the skill z is the goal "
        "(a state on low-dimensional tasks, a VAE latent on image tasks).",
    )
    goal_std: float = Field(
        0.1,
        gt=0,
        description="Std of the fixed posterior q(z | s_n) = N(z; goal of s_n, std^2): the "
        "reward is its log-density.",
    )
    exploration_noise: float = Field(
        0.3, gt=0, description="Std of the Gaussian noise on the policy's pre-squash output."
    )
    skills_per_update: int = Field(
        128,
        ge=1,
        le=MAX_BATCH,
        description="Goals per update, each executed twice (antithetic noise).",
    )
    vae_steps: int = Field(
        20, ge=1, le=MAX_MEMBERS, description="Adam steps of the VAE per update (image tasks; RIG)."
    )
    vae_hidden: list[Width] = Field([64, 64], description="Hidden widths of the VAE's networks.")
    vae_lr: float = Field(1e-3, gt=0, description="Adam step size of the VAE.")
    vae_beta: float = Field(1.0, gt=0, description="Weight of the VAE's KL term.")


class EbConfig(_Section):
    """Empowerment Bandits: parameter-specific candidates, each scored by its own fitted I^V."""

    noise: float = Field(
        0.05, gt=0, description="Std of the perturbation of one parameter in a candidate."
    )
    skills_per_candidate: int = Field(
        32,
        ge=2,
        le=MAX_BATCH,
        description="Skills each candidate executes from s0 (every one is counted).",
    )
    shared_skills: int = Field(
        256,
        ge=2,
        le=MAX_BATCH,
        description="Skills of the greedy skillset executed per update to fit the "
        "shared posterior every candidate's posterior starts from.",
    )
    shared_steps: int = Field(
        20, ge=1, le=MAX_MEMBERS, description="Adam steps of the shared posterior per update."
    )
    candidate_steps: int = Field(
        5,
        ge=0,
        le=MAX_MEMBERS,
        description="Adam steps that fit each candidate's own posterior to its rollouts.",
    )
    posterior_hidden: list[Width] = Field(
        [32, 32], description="Hidden widths of the posterior's two halves."
    )
    posterior_lr: float = Field(1e-3, gt=0, description="Adam step size of every posterior fit.")
    critic_lr: float = Field(
        0.05, gt=0, description="SGD step size of each inner critic Q_kappa_i(eps)."
    )


class RestartConfig(_Section):
    """Re-draw a learner that stalled (docs/algorithm.md, "A folded skill map"): ``after``
    updates after its start (or its last restart), if ``metric`` (the reward's ``log q``, the
    quick evaluation's nats, or the side of the skill cube) is below ``below``, the policy, the
    skill side, the reward functions and their optimisers are drawn afresh; the replay buffer,
    observation statistics, random state and counters are kept, so the run still ends at its
    budget."""

    metric: Literal["log_q", "quick_nats", "skill_side"] = Field(
        "log_q",
        description=(
            "What the check reads: the reward's log q of that update, the quick evaluation's "
            "nats (then restart.after must be a multiple of logging.quick_eval_every), or the "
            "side of the skill cube that the outer bandit has learnt."
        ),
    )
    below: float | None = Field(
        None,
        description=(
            "The metric's value (nats; for skill_side, the side) below which a run counts as "
            "stalled at its check; null never restarts. OPEB's only: the baselines (algo eb, "
            "vic, gcrl) never restart."
        ),
    )
    after: int = Field(
        250, ge=1, description="Updates after the start (or the last restart) of the check."
    )
    max: int = Field(2, ge=0, le=100, description="Restarts at most, in one run.")
    fit: Literal["default", "short"] | None = Field(
        None,
        description=(
            "With metric quick_nats: the posterior fit of the quick evaluation the check reads; "
            "null: the quick checks' own (logging.quick_eval_fit). Another fit makes the check "
            "evaluate at its update by that fit (logged as restart_quick_nats), so a threshold "
            "calibrated on the short fit keeps it while quick_nats reads what opeb eval reads."
        ),
    )
    keep_replay: bool = Field(
        True,
        description=(
            "Keep the replay buffer through a restart (false: the fresh draw starts from an "
            "empty buffer, as a new run does)."
        ),
    )


class LoggingConfig(_Section):
    log_every: int = Field(10, ge=1, description="Updates between log lines and metric records.")
    quick_eval_every: int = Field(
        50, ge=1, description="Updates between quick independent I^V checks."
    )
    quick_eval_samples: int = Field(
        10000, ge=100, le=MAX_BATCH, description="Fresh skills in a quick I^V check."
    )
    quick_eval_fit: Literal["default", "short"] = Field(
        "default",
        description=(
            "The posterior fit of a quick check: opeb eval's default, or short (the Gaussian fit "
            "that was the default before; a restart threshold calibrated on it keeps it)."
        ),
    )
    checkpoint_every: int = Field(50, ge=1, description="Updates between checkpoints.")
    keep_checkpoints: int = Field(
        3,
        ge=1,
        le=MAX_MEMBERS,
        description="Checkpoints a run folder keeps: run.ckpt, the latest, and the ones before "
        "it in checkpoints/update-NNNNNN.ckpt.",
    )


class Config(_Section):
    """Everything that defines a training run."""

    description: str = Field("", description="One line shown by `opeb presets list`.")
    env: str = Field("four-rooms", description="Environment name (`opeb envs list`).")
    backend: Literal["jax", "torch"] = Field("jax", description="Array framework that trains.")
    algo: Literal["opeb", "eb", "vic", "gcrl"] = Field(
        "opeb",
        description="Learning algorithm: opeb, or a baseline (eb, vic, gcrl; JAX backend only).",
    )
    estimator: Literal["pathwise", "per-parameter", "paper"] = Field(
        "pathwise", description="How the skillset's gradient is estimated (see algorithm.md)."
    )
    seed: int = Field(
        0, ge=0, le=2**32 - 1, description="Seed of every random draw in training (32 bits)."
    )
    budget: BudgetConfig = BudgetConfig()
    interaction: InteractionConfig = InteractionConfig()
    policy: PolicyConfig = PolicyConfig()
    skill_side: SkillSideConfig = SkillSideConfig()
    reward: RewardConfig = RewardConfig()
    per_parameter: PerParameterConfig = PerParameterConfig()
    paper: PaperConfig = PaperConfig()
    eb: EbConfig = EbConfig()
    vic: VicConfig = VicConfig()
    gcrl: GcrlConfig = GcrlConfig()
    restart: RestartConfig = RestartConfig()
    logging: LoggingConfig = LoggingConfig()

    @model_validator(mode="after")
    def _step_counters_fit(self) -> Config:
        counted = {
            "opeb": [
                (self.reward.inner_steps, "reward.inner_steps"),
                (self.per_parameter.inner_steps, "per_parameter.inner_steps"),
                (self.paper.inner_steps, "paper.inner_steps"),
            ],
            "eb": [(self.eb.shared_steps, "eb.shared_steps")],
            "vic": [(self.vic.posterior_steps, "vic.posterior_steps")],
            "gcrl": [(self.gcrl.vae_steps, "gcrl.vae_steps")],
        }[self.algo]
        steps, key = max((self.policy.steps_per_update, "policy.steps_per_update"), *counted)
        if self.budget.updates * steps > MAX_STEP_COUNT:
            raise ValueError(
                f"budget.updates={self.budget.updates} x {key}={steps} optimiser steps exceed "
                f"the {MAX_STEP_COUNT:,} a step counter holds; budget.updates may be at most "
                f"{MAX_STEP_COUNT // steps:,}"
            )
        return self

    @model_validator(mode="after")
    def _paper_settings_are_its_own(self) -> Config:
        if self.estimator != "paper":
            return self
        if self.algo != "opeb":
            raise ValueError(
                f"estimator paper is OPEB's; the {self.algo} baseline does not read it (use "
                "algo opeb, or an estimator of another preset)"
            )
        return self

    @model_validator(mode="after")
    def _restart_reads_its_check(self) -> Config:
        if (
            self.restart.below is not None
            and self.restart.metric == "quick_nats"
            and self.restart.fit in (None, self.logging.quick_eval_fit)
            and self.restart.after % self.logging.quick_eval_every
        ):
            raise ValueError(
                f"restart.metric quick_nats reads the quick evaluation, made every "
                f"logging.quick_eval_every={self.logging.quick_eval_every} updates; "
                f"restart.after={self.restart.after} must be a multiple of it (or restart.fit "
                f"another fit than logging.quick_eval_fit, which the check makes itself)"
            )
        return self

    @model_validator(mode="after")
    def _exploration_is_opeb_only(self) -> Config:
        if self.algo != "opeb" and self.interaction.explore_scale > 0:
            raise ValueError(
                f"interaction.explore_scale applies to algo opeb only; the {self.algo} "
                "baseline executes its own skills (set it to 0)"
            )
        return self


PATHWISE_ONLY = ("steps_per_update", "batch")  # policy.* keys only the pathwise estimator reads


def others_settings(layer: dict[str, Any], config: Config) -> list[tuple[str, str]]:
    """The keys a user's merged config layer sets away from their defaults that only another
    estimator than ``paper`` reads, with that estimator: ``per_parameter.*`` (per-parameter),
    ``policy.steps_per_update`` and ``policy.batch`` (pathwise).

    Read from the user's input (``layer``) and the validated ``config``: a config written in full
    (``opeb presets show``, a checkpoint's) holds every key at its default, which asks nothing.
    """
    found: list[tuple[str, str]] = []
    sections = (
        ("per_parameter", config.per_parameter, "per-parameter", None),
        ("policy", config.policy, "pathwise", PATHWISE_ONLY),
    )
    for section, values, owner, names in sections:
        given = layer.get(section)
        if not isinstance(given, dict):
            continue
        for name in sorted(given):
            if names is not None and name not in names:
                continue
            if name in type(values).model_fields:
                default = type(values).model_fields[name].default
                if getattr(values, name) != default:
                    found.append((f"{section}.{name}", owner))
    return found


def policy_sizes(config: Config, obs_dim: int, skill_dim: int, action_dim: int) -> list[int]:
    """Layer widths of the policy network: ``[obs_dim + skill_dim, *hidden, action_dim]``.

    ``obs_dim`` is the width of the policy's start-state input (see :func:`policy_start_input`).
    """
    return [obs_dim + skill_dim, *config.policy.hidden, action_dim]


def policy_sizes_of(config: Config, env: Any) -> list[int]:
    """The policy's layer widths for environment ``env`` (start-state input included)."""
    return policy_sizes(config, len(policy_start_input(env)), env.skill_dim, env.action_dim)


# Measured: (8, 4) costs a third of (16, 16) per gradient on a 128-image batch, and the
# abstraction needs no more than a few positions (agent, object).
ENCODER_CHANNELS = (8, 4)


def policy_start_input(env: Any) -> tuple[float, ...]:
    """What the policy reads of the start state: ``s0``, or nothing when ``s0`` is an image.

    With one start state ``s0`` only adds a constant to the first layer; for an image it would
    also add ``507 x hidden`` parameters (and as many parameter-specific copies) that do nothing
    a bias does not, so image tasks condition the policy on the skill alone.
    """
    return () if env.image_shape is not None else tuple(env.s0)


def abstraction_encoder_sizes(env: Any) -> list[int]:
    """Widths of the abstraction's pointwise image encoder, ``[]`` for a low-dimensional ``s_n``.

    Its output, the soft-argmax coordinates of the last layer's channels (``2 x 4`` values),
    is the abstraction MLP's input (see :func:`backends.core.pixel_encoder_apply`).
    """
    if env.image_shape is None:
        return []
    return [env.image_shape[2], *ENCODER_CHANNELS]


def abstraction_keypoint_sizes(env: Any, config: Config) -> list[int]:
    """Widths of the abstraction's keypoint encoder (``reward.abstraction_keypoints``), ``[]``
    without one: the image's channels, then the configured ones.

    Its output, each last-layer map's soft-argmax position and peak (``3 x`` the last width),
    joins the pointwise encoder's (see :func:`backends.core.keypoint_encoder_apply`).
    """
    if env.image_shape is None or not config.reward.abstraction_keypoints:
        return []
    return [env.image_shape[2], *config.reward.abstraction_keypoints]
