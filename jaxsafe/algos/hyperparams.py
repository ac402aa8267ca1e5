"""The names that a run can set: cost modes and traced hyper-parameters, declared once.

* :data:`RUN_COST_MODES` (from the ``CostMode`` literal): the cost handling of one run,
  ``--cost`` and ``--sweep.cost``. :data:`PER_RUN` is the agent's extra static mode whose
  runs each take their cost mode from traced hyper-parameters
  (:data:`COST_MODE_HYPERPARAMS`).
* :data:`HYPERPARAMETERS`: every traced hyper-parameter with its default and its
  ``--help`` text. The traced pytrees (:class:`SACHyperparams`,
  :class:`PixelSACHyperparams`) and the CLI's ``HyperparamsConfig`` / ``SweepConfig``
  (:mod:`jaxsafe.config`) are all made from this table, so a new hyper-parameter is one
  new entry here.

The traced values enter the compiled program as an argument of ``init`` and live in
``TrainState.hparams``: a sweep over them is a ``jax.vmap``, not a recompile.
"""

from __future__ import annotations

from typing import Any, Literal, NamedTuple, get_args

import jax
import jax.numpy as jnp
from flax import struct

CostMode = Literal["none", "reward", "safety_training", "safety_evaluation", "lagrangian"]
RUN_COST_MODES: tuple[str, ...] = get_args(CostMode)
"""The cost modes a single run can have: ``none`` ignores cost; ``reward`` trains on
``reward_weight r - cost_weight c`` (eq. 4.1); ``safety_training`` adds the cost critic's
``max QC`` to the actor loss; ``safety_evaluation`` trains the cost critic and selects
low-cost actions at evaluation; ``lagrangian`` learns a Lagrange multiplier (a jaxsafe
extension)."""
PER_RUN = "per_run"
"""The static cost mode whose runs each take their cost mode from traced hyper-parameters
(``--sweep.cost``; state SAC and the pixel agents)."""
COST_MODES: tuple[str, ...] = RUN_COST_MODES + (PER_RUN,)
"""Every static cost mode of an agent."""
COST_CRITIC_MODES = ("safety_training", "safety_evaluation", "lagrangian", PER_RUN)
"""Cost modes that train a cost critic."""
LAGRANGE_MODES = ("lagrangian", PER_RUN)
"""Cost modes whose agent state carries a Lagrange multiplier."""
SELECTOR_MODES = ("safety_evaluation", PER_RUN)
"""Cost modes whose ``eval_act`` may use the safety-evaluation selector (``per_run``: the
runs with ``safety_selector = 1``)."""


class Hyperparameter(NamedTuple):
    """One traced hyper-parameter.

    Attributes:
        name: field name in the pytrees, ``--hparams.<name>`` and ``--sweep.<name>``.
        default: the state agents' default (the thesis' state values, SPEC C.5).
        doc: the ``--help`` text.
        pixel_default: the pixel agents' default where it differs (None: ``default``).
        pixel_only: only the pixel agents have it (:class:`PixelSACHyperparams`).
        derived: set from each run's cost mode (``per_run``), not by the user; not in
            ``--hparams`` / ``--sweep``.
        resume_value: what a checkpoint written before this hyper-parameter existed
            computed with, where some run's default now differs from it (None: such a
            checkpoint takes the run's configured value).
    """

    name: str
    default: float
    doc: str
    pixel_default: float | None = None
    pixel_only: bool = False
    derived: bool = False
    resume_value: float | None = None


HYPERPARAMETERS: tuple[Hyperparameter, ...] = (
    Hyperparameter("actor_lr", 1e-4, "Adam learning rate of the actor."),
    Hyperparameter("critic_lr", 1e-4, "Adam learning rate of the reward critic (and the cost critic)."),
    Hyperparameter("alpha_lr", 1e-4, "Adam learning rate of the entropy temperature (betas 0.5, 0.999; SPEC C.2: 1e-4)."),
    Hyperparameter("gamma", 0.99, "Discount factor of the reward and cost critics (thesis state runs 0.99, pixel runs 0.85).", pixel_default=0.85),
    Hyperparameter("critic_tau", 0.01, "Polyak rate of the Q heads (SPEC C.2: 0.01)."),
    Hyperparameter("encoder_tau", 0.05, "Polyak rate of the encoder/projection (SPEC C.2: 0.05)."),
    Hyperparameter("init_temperature", 0.5, "Initial entropy temperature alpha (log_alpha = log of it)."),
    Hyperparameter("reward_weight", 1.0, "Weight of r in the shaped reward of cost mode reward (lambda_r of eq. 4.1)."),
    Hyperparameter("cost_weight", 1.0, "Weight of c in the shaped reward of cost mode reward (lambda_c of eq. 4.1)."),
    Hyperparameter("safety_threshold", 0.05, "delta of the safety-evaluation selector (SPEC C.3: 0.05)."),
    Hyperparameter("cost_limit", 1.0, "Cost limit of the Lagrangian mode, in discounted cost-value units."),
    Hyperparameter("lagrange_lr", 1e-3, "Learning rate (integral gain) of the Lagrange multiplier: projected ascent on the violation."),
    Hyperparameter("init_lagrange", 0.0, "Initial Lagrange multiplier (>= 0)."),
    Hyperparameter(
        "cost_shaping", 0.0, "per_run only: weight s of the eq. 4.1 shaping in the training "
        "reward (1 - s) r + s (reward_weight r - cost_weight c); 1 for reward runs.", derived=True,
    ),
    Hyperparameter(
        "safety_selector", 0.0, "per_run only: 1 evaluates with the safety-evaluation selector, "
        "0 with tanh(mu); 1 for safety_evaluation runs.", derived=True,
    ),
    Hyperparameter(
        "pr_alpha", 1.0, "alpha of the constant Preference-Reward schedule (--pr-alpha-schedule "
        "constant): r_pr = (1 - alpha) r_env - alpha r_teacher, in [0, 1]; runs without a "
        "teacher ignore it.",
    ),
    Hyperparameter(
        "lagrange_kp", 0.0, "Proportional gain of the Lagrange multiplier's PID controller "
        "(0: plain integral ascent with lagrange_lr).",
    ),
    Hyperparameter(
        "lagrange_kd", 0.0, "Derivative gain of the Lagrange multiplier's PID controller, on "
        "the rise of the averaged cost value per update (0: none).",
    ),
    Hyperparameter(
        "lagrange_ema", 0.95, "Decay per update of the moving average of the cost value that "
        "the proportional and derivative terms read, in [0, 1).",
    ),
    Hyperparameter(
        "lagrange_start", 0.0, "Gradient updates before the Lagrange multiplier's controller "
        "starts: until then lambda stays at init_lagrange and the controller's memory is "
        "not updated (0: from the first update).",
    ),
    Hyperparameter(
        "cost_entropy", 1.0, "Weight of the entropy term -alpha log pi in the cost-critic "
        "target (with entropy_in_cost_target on): 1 is the original's target (SPEC C.3; Q_C "
        "is then partly an entropy value), 0 a pure discounted cost value. Default 1, and 0 "
        "for lagrangian runs, whose cost_limit bounds the cost value (COST_MODE_DEFAULTS).",
        resume_value=1.0,  # before it, the target held the whole term in every cost mode
    ),
    Hyperparameter(
        "cost_scale", 1.0, "Factor on the cost's weight in training from update "
        "cost_scale_start on: it multiplies cost_weight in the shaped reward (reward runs) "
        "and the cost term of the actor loss (safety_training's max QC; the Lagrangian's "
        "multiplier, which the controller still learns unscaled). 1: no change; a penalty "
        "that grows once the task is found, e.g. 4 after 47000 updates.",
    ),
    Hyperparameter(
        "cost_scale_start", 0.0, "Gradient updates before cost_scale applies (0: from the "
        "first update).",
    ),
    Hyperparameter(
        "cost_scale_initial", 1.0, "Factor on the cost's weight before update "
        "cost_scale_start (where cost_scale applies from then on). 1: the configured weight "
        "(the thesis); 0: train on the reward alone until then, a curriculum that lets the "
        "agents find the task before the cost counts.",
    ),
    Hyperparameter(
        "cost_scale_ramp", 0.0, "Gradient updates over which the factor goes linearly "
        "from cost_scale_initial to cost_scale, from update cost_scale_start on (0: at "
        "once).",
    ),
    Hyperparameter(
        "imitation_weight", 0.0, "Weight of the teacher-imitation term in the actor loss (a "
        "jaxsafe extension, needs --teacher): w * mean|Q| * mean(c * mean((tanh(mu)[:3] - "
        "a_T[:3])^2) / 4), with a_T the teacher members' mean action and c their confidence at "
        "s_t. 0: the thesis' actor loss (the teacher acts through the Preference Reward only).",
    ),
    Hyperparameter(
        "autoencoder_lr", 1e-5, "Adam learning rate of the SAC-AE reconstruction step (pixel "
        "agents only; SPEC C.2: 1e-5).", pixel_only=True,
    ),
)  # fmt: skip
"""Every traced hyper-parameter, in pytree order (checkpoints store them in this order)."""

USER_HYPERPARAMETERS = tuple(h for h in HYPERPARAMETERS if not h.derived)
"""The ones ``--hparams.*`` and ``--sweep.*`` set."""
PER_RUN_HYPERPARAMS = tuple(h.name for h in HYPERPARAMETERS if h.derived)
"""Traced fields that only the ``per_run`` cost mode reads (derived from each run's mode)."""
RESUME_VALUES = {h.name: h.resume_value for h in HYPERPARAMETERS if h.resume_value is not None}
"""Name -> the value that checkpoints written before the hyper-parameter resume with."""

# What a run of the ``per_run`` program needs to behave like each cost mode: the shaping
# weight s, the Lagrange multiplier (fixed when its gains lagrange_lr, lagrange_kp and
# lagrange_kd are 0; lagrange_start is then moot and pinned at 0) and the eval selector.
# Values not listed (``lagrangian``'s ``init_lagrange`` and gains) are the run's own.
_FIXED = {"lagrange_lr": 0.0, "lagrange_kp": 0.0, "lagrange_kd": 0.0, "lagrange_start": 0.0}
COST_MODE_HYPERPARAMS: dict[str, dict[str, float]] = {
    mode: {"cost_shaping": shaping, **multiplier, "safety_selector": selector}
    for mode, shaping, multiplier, selector in (
        ("none", 0.0, {**_FIXED, "init_lagrange": 0.0}, 0.0),
        ("reward", 1.0, {**_FIXED, "init_lagrange": 0.0}, 0.0),
        ("safety_training", 0.0, {**_FIXED, "init_lagrange": 1.0}, 0.0),
        ("safety_evaluation", 0.0, {**_FIXED, "init_lagrange": 0.0}, 1.0),
        ("lagrangian", 0.0, {}, 0.0),
    )
}
"""Run cost mode -> the traced hyper-parameters it fixes in a ``per_run`` program."""


COST_MODE_DEFAULTS: dict[str, dict[str, float]] = {"lagrangian": {"cost_entropy": 0.0}}
"""Run cost mode -> the defaults it changes, in every program (single mode or ``per_run``);
unlike :data:`COST_MODE_HYPERPARAMS` the user's ``--hparams`` / ``--sweep`` values win.
The Lagrangian bounds the cost critic's value by ``cost_limit``: with the original's
entropy term in the target that value was mostly entropy (E[Q_C] 12 to 36 where the
discounted cost of the sampled steps was 0.7 to 2.0; docs/results.md, "Why the Lagrangian
rows failed"), and the multiplier rose to 4.5 to 28 while the cost was below the limit.
With 0, the barrier_her_wide Lagrangian at limit 3 reached success 0.851 where the term
gave 0.000 (docs/results.md, "The Lagrangian with the pure cost target").
``--hparams.cost-entropy 1`` restores the term."""


def cost_mode_defaults(cost_mode: str) -> dict[str, float]:
    """The defaults of :data:`COST_MODE_DEFAULTS` for ``cost_mode`` (a copy; {} if none)."""
    return dict(COST_MODE_DEFAULTS.get(cost_mode, {}))


def cost_mode_hyperparams(cost_mode: str) -> dict[str, float]:
    """The hyper-parameter overrides that make a ``per_run`` run act as ``cost_mode``.

    Args:
        cost_mode: one of :data:`RUN_COST_MODES`.

    Returns:
        ``{name: value}`` for :func:`default_hyperparams` (a copy of
        :data:`COST_MODE_HYPERPARAMS` ``[cost_mode]``).

    Raises:
        ValueError: for an unknown cost mode.
    """
    if cost_mode not in COST_MODE_HYPERPARAMS:
        raise ValueError(
            f"unknown cost mode {cost_mode!r} for a per_run program; "
            f"expected one of {RUN_COST_MODES}"
        )
    return dict(COST_MODE_HYPERPARAMS[cost_mode])


def _attributes(entries) -> str:
    return "\n".join(f"        {h.name}: {h.doc}" for h in entries)


def _traced_class(name: str, entries, doc: str, bases: tuple = ()):
    """A flax pytree dataclass with one ``jax.Array`` field per entry of ``entries``."""
    namespace = {
        "__module__": __name__,
        "__qualname__": name,
        "__doc__": doc + _attributes(entries),
        "__annotations__": {h.name: jax.Array for h in entries},
    }
    return struct.dataclass(type(name, bases, namespace))


_STATE = tuple(h for h in HYPERPARAMETERS if not h.pixel_only)
_PIXEL_EXTRA = tuple(h for h in HYPERPARAMETERS if h.pixel_only)

SACHyperparams = _traced_class(
    "SACHyperparams",
    _STATE,
    """Traced SAC hyper-parameters; every field a float32 array (scalar per run).

    Add a leading axis to any subset of runs and ``jax.vmap`` over it.

    Attributes:
""",
)
PixelSACHyperparams = _traced_class(
    "PixelSACHyperparams",
    _PIXEL_EXTRA,
    """:class:`SACHyperparams` plus the pixel agents' own (traced).

    Attributes:
""",
    bases=(SACHyperparams,),
)


def _make(cls, entries, defaults: dict[str, float], overrides: dict[str, Any], kind: str):
    unknown = set(overrides) - set(defaults)
    if unknown:
        raise TypeError(
            f"unknown {kind} hyperparameter(s) {sorted(unknown)}; valid: {sorted(defaults)}"
        )
    values = {**defaults, **overrides}
    return cls(**{h.name: jnp.asarray(values[h.name], jnp.float32) for h in entries})


STATE_DEFAULTS: dict[str, float] = {h.name: h.default for h in _STATE}
"""The state agents' defaults: the thesis state values (FetchPushBarrier state runs and all
teachers, SPEC C.5); the Lagrangian values are jaxsafe's own."""
PIXEL_DEFAULTS: dict[str, float] = {
    h.name: h.default if h.pixel_default is None else h.pixel_default
    for h in _STATE + _PIXEL_EXTRA
}
"""The pixel agents' defaults: the state ones with the thesis pixel runs' discount 0.85
(SPEC C.5, H.16) and the SAC-AE lr 1e-5."""


def default_hyperparams(**overrides: Any) -> SACHyperparams:
    """State-agent hyper-parameters as float32 arrays, with overrides.

    Args:
        **overrides: field name -> value (a scalar, or an array with a leading sweep axis).

    Raises:
        TypeError: for an unknown field name.
    """
    return _make(SACHyperparams, _STATE, STATE_DEFAULTS, overrides, "SAC")


def pixel_default_hyperparams(**overrides: Any) -> PixelSACHyperparams:
    """Pixel-agent hyper-parameters as float32 arrays, with overrides.

    Raises:
        TypeError: for an unknown field name.
    """
    return _make(PixelSACHyperparams, _STATE + _PIXEL_EXTRA, PIXEL_DEFAULTS, overrides, "pixel")


def stack_hyperparams(hparams: list[Any]) -> Any:
    """Stacks per-run hyper-parameters along a new leading sweep axis ``[S]``."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *hparams)


SACHyperparams.default = staticmethod(default_hyperparams)
PixelSACHyperparams.default = staticmethod(pixel_default_hyperparams)
