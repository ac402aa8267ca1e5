"""Run configuration: the static/traced split (STYLE 3, 6).

- :class:`TrainConfig` is **static**: shapes, loop lengths, intervals, network sizes,
  booleans that change the graph. It is frozen and hashable; the program builder
  (:mod:`jaxsafe.program`) closes over it, so changing any field means a new compiled
  program. Its fields come in groups (:class:`EnvConfig`, :class:`AgentConfig`,
  :class:`PixelConfig`, :class:`TeacherConfig`, :class:`ReplayConfig`,
  :class:`ScheduleConfig`, :class:`EvaluationConfig`, :class:`CheckpointConfig`) that are
  handed down whole (``config.agent``, ``config.schedule``, ...), plus the seeds and the
  traced values below.
- :class:`HyperparamsConfig` holds the host-side values of the **traced**
  hyper-parameters (``SACHyperparams``: learning rates, discounts, taus, cost weights).
  They enter the compiled program as an argument of ``init`` and live in
  ``TrainState.hparams``, so a sweep over them is a ``jax.vmap``, not a recompile.
- :class:`SweepConfig` lists values of those hyper-parameters, and optionally several
  cost modes; the run grid is the product of the listed cost modes and values times
  ``seeds`` (see :mod:`jaxsafe.sweep`). Several cost modes in one program use the
  agent's ``per_run`` cost mode (:attr:`TrainConfig.agent_cost_mode`), whose runs get
  their cost mode from traced hyper-parameters. Both are made from the one table of
  hyper-parameters, :data:`jaxsafe.algos.hyperparams.HYPERPARAMETERS`.

**Flat names.** Every field of a group has a flat name, its CLI flag without the dashes
(``num_envs`` is ``--num-envs`` and ``config.env.num_envs``; the three renamed ones:
``env`` is ``config.env.name``, ``pixels`` is ``config.pixels.enabled``, ``teacher`` is
``config.teacher.run``). The groups add no prefix to the flags, so the CLI is the flat
one it always was; :meth:`TrainConfig.from_flat` and :meth:`TrainConfig.replace` take
flat names, and :func:`from_dict` reads both the grouped ``config.json`` of this version
and the flat one of earlier versions.

Every field's docstring is its ``--help`` text (tyro). Derived values are properties,
never written back.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Annotated, Any

import tyro

from jaxsafe.algos.hyperparams import STATE_DEFAULTS, USER_HYPERPARAMETERS, CostMode
from jaxsafe.config_checks import RunMapChoice, imitation_weights, validate_flat
from jaxsafe.config_groups import (
    AgentConfig,
    CheckpointConfig,
    EnvConfig,
    EvaluationConfig,
    PixelConfig,
    ReplayConfig,
    ScheduleConfig,
    TeacherConfig,
)


def _overrides(self) -> dict[str, float]:
    """The fields that are set, as ``default_hyperparams(**overrides)`` arguments."""
    return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


HyperparamsConfig = dataclasses.make_dataclass(
    "HyperparamsConfig",
    [
        (h.name, Annotated[float | None, tyro.conf.arg(help=h.doc)], field(default=None))
        for h in USER_HYPERPARAMETERS
    ],
    frozen=True,
    namespace={
        "__module__": __name__,
        "__doc__": """Traced agent hyper-parameters (host values of ``SACHyperparams``).

    One field per entry of ``jaxsafe.algos.hyperparams.USER_HYPERPARAMETERS``; ``None``
    leaves the agent's default (``jaxsafe.algos.hyperparams.default_hyperparams``). The
    resolved values are written to ``config.json`` under ``hyperparams``.
    """,
        "overrides": _overrides,
    },
)

FAST_REACH_HPARAMS = HyperparamsConfig(
    actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, gamma=0.95, init_temperature=0.1
)
"""Hyper-parameters of the fast FetchReach default (jaxsafe's own, not the thesis')."""


def _axes(self) -> dict[str, tuple[float, ...]]:
    """The swept hyper-parameters and their values, in field order (not ``cost``, ``zip``)."""
    return {
        k: tuple(v)
        for k, v in dataclasses.asdict(self).items()
        if k not in ("cost", "zip") and len(v) > 0
    }


_SWEEP_COST_HELP = """Cost modes trained side by side in one program (state and pixel
agents), e.g. ``reward safety_training safety_evaluation lagrangian``; replaces ``--cost``
(leave it at none). Each run's mode fixes the traced parameters that define it
(``safety_training``: Lagrange multiplier fixed at 1; ``none``/``reward``/
``safety_evaluation``: fixed at 0; ``lagrangian``: --hparams.init-lagrange/lagrange-lr),
so those cannot be swept alongside. Empty: every run has ``--cost``."""

_SWEEP_ZIP_HELP = """Pair the lists instead of crossing them: run i of the grid takes entry i of
every list given (--sweep.cost included), so all of them must have the same length, and a
cost mode may repeat. Example: --sweep.zip --sweep.cost reward reward lagrangian
--sweep.cost-weight 2 4 1 --sweep.init-lagrange 0 0 2 trains 3 settings (x --seeds),
where the crossed grid would train 12. A value that a run's cost mode fixes may be given
as that fixed value (reward: init-lagrange 0)."""

SweepConfig = dataclasses.make_dataclass(
    "SweepConfig",
    [("cost", Annotated[tuple[CostMode, ...], tyro.conf.arg(help=_SWEEP_COST_HELP)], field(default=()))]
    + [("zip", Annotated[bool, tyro.conf.arg(help=_SWEEP_ZIP_HELP)], field(default=False))]
    + [
        (
            h.name,
            Annotated[tuple[float, ...], tyro.conf.arg(help=f"Values of --hparams.{h.name.replace('_', '-')} to train side by side.")],
            field(default=()),
        )
        for h in USER_HYPERPARAMETERS
    ],
    frozen=True,
    namespace={
        "__module__": __name__,
        "__doc__": """Hyper-parameter grid: every listed value is trained, in ONE compiled program.

    Example: ``--sweep.critic-lr 1e-4 3e-4 --sweep.gamma 0.95 0.99`` with ``--seeds 3``
    trains 2 x 2 x 3 = 12 agents (seed-major: run index = seed_index * grid + grid_index).
    An empty list keeps the value of ``--hparams.*``. ``--sweep.cost`` is the grid's
    first (slowest) axis. ``--sweep.zip`` pairs the lists instead (entry i of each is
    setting i), for grids that are not a product.
    """,
        "axes": _axes,
    },
)


@dataclass(frozen=True)
class TrainConfig:
    """Everything static about a training run (frozen, hashable).

    The defaults are the fast FetchReach setting (preset ``reach_fast``, not a thesis
    setting): 16 envs, small "modern" networks (feature 64, hidden 128 128), 8 updates
    per iteration (0.5 per env step), lr 1e-3, gamma 0.95, initial alpha 0.1, 8k env
    steps; it reaches >= 0.9 eval success in a few minutes on a 2-core CPU.
    """

    env: Annotated[EnvConfig, tyro.conf.arg(name="")] = field(default_factory=EnvConfig)
    agent: Annotated[AgentConfig, tyro.conf.arg(name="")] = field(default_factory=AgentConfig)
    pixels: Annotated[PixelConfig, tyro.conf.arg(name="")] = field(default_factory=PixelConfig)
    teacher: Annotated[TeacherConfig, tyro.conf.arg(name="")] = field(
        default_factory=TeacherConfig
    )
    replay: Annotated[ReplayConfig, tyro.conf.arg(name="")] = field(default_factory=ReplayConfig)
    schedule: Annotated[ScheduleConfig, tyro.conf.arg(name="")] = field(
        default_factory=ScheduleConfig
    )
    evaluation: Annotated[EvaluationConfig, tyro.conf.arg(name="")] = field(
        default_factory=EvaluationConfig
    )
    checkpoint: Annotated[CheckpointConfig, tyro.conf.arg(name="")] = field(
        default_factory=CheckpointConfig
    )

    seed: int = 0
    """Base seed; agent i of ``--seeds N`` uses seed + i."""
    seeds: int = 1
    """Independent agents trained in one program (vmapped)."""
    seed_list: tuple[int, ...] = ()
    """Explicit seeds (overrides --seed/--seeds), e.g. the thesis' 211755 368011 771143."""
    run_map: RunMapChoice = "auto"
    """How the program maps its runs (seeds x sweep grid): vmap, one batched program;
    sequential, a loop that trains each run's own unbatched chunk in turn (no batched
    convolutions, one run's working memory at a time; for pixel agents, whose
    convolutions lose speed when batched over runs); single, one run per device, the
    single-agent program itself (no batching to trace); auto: single for one run per
    device, sequential for pixel programs of several, vmap otherwise. The results agree
    up to float rounding."""

    hparams: HyperparamsConfig = field(default_factory=lambda: FAST_REACH_HPARAMS)
    """Traced hyper-parameters (default: the fast FetchReach values; unset fields take
    the agent's defaults, i.e. the thesis state values)."""
    sweep: SweepConfig = field(default_factory=SweepConfig)
    """Hyper-parameter grid (vmapped)."""

    def __post_init__(self):
        validate_flat(self.to_flat())

    # Flat names (the CLI flags).

    @classmethod
    def from_flat(cls, **fields: Any) -> TrainConfig:
        """A config from flat field names (as the CLI flags), the defaults elsewhere.

        Raises:
            ValueError: unknown names (listing them).
        """
        return cls().replace(**fields)

    def replace(self, **changes: Any) -> TrainConfig:
        """A copy with ``changes`` by flat name (a group's field, ``seeds``, ``hparams``,
        ``sweep`` ...), validated again.

        Raises:
            ValueError: unknown names (listing them).
        """
        unknown = sorted(set(changes) - set(FLAT_FIELDS))
        if unknown:
            raise ValueError(f"unknown TrainConfig field(s) {unknown}")
        grouped: dict[str, dict[str, Any]] = {}
        top: dict[str, Any] = {}
        for flat, value in changes.items():
            group, name = FLAT_FIELDS[flat]
            if flat in GROUPS and isinstance(value, type(getattr(self, flat))):
                top[flat] = value  # a whole group (EnvConfig, PixelConfig, TeacherConfig)
            elif group is None:
                top[name] = value
            else:
                grouped.setdefault(group, {})[name] = value
        for group, values in grouped.items():
            top[group] = dataclasses.replace(getattr(self, group), **values)
        return dataclasses.replace(self, **top)

    def to_flat(self) -> dict[str, Any]:
        """``{flat name: value}`` of every field (``hparams`` and ``sweep`` as objects)."""
        return {
            flat: getattr(self if group is None else getattr(self, group), name)
            for flat, (group, name) in FLAT_FIELDS.items()
        }

    # Derived values (never written back).

    @property
    def iterations_per_chunk(self) -> int:
        """Iterations per ``train_chunk`` call, a multiple of ``update_every``."""
        schedule = self.schedule
        if schedule.chunk_length is not None:
            return schedule.chunk_length
        iterations = math.ceil(schedule.log_interval / self.env.num_envs)
        return math.ceil(iterations / schedule.update_every) * schedule.update_every

    @property
    def agent_cost_mode(self) -> str:
        """The agent's static cost mode: ``agent.cost``, or ``per_run`` when ``sweep.cost``
        lists modes (``jaxsafe.algos.hyperparams.PER_RUN``: each run's mode is traced)."""
        return "per_run" if self.sweep.cost else self.agent.cost

    @property
    def imitates_teacher(self) -> bool:
        """Some run has ``imitation_weight > 0`` (``--hparams`` or ``--sweep``): the replay
        then stores the teacher's action and confidence at s_t for the actor's imitation
        term (``jaxsafe.algos.common.imitation_loss``)."""
        return bool(imitation_weights(self.hparams.imitation_weight, self.sweep.imitation_weight))

    @property
    def run_seeds(self) -> tuple[int, ...]:
        """The seeds of the agents: ``seed_list`` or ``seed, seed + 1, ...``."""
        if self.seed_list:
            return tuple(self.seed_list)
        return tuple(self.seed + i for i in range(self.seeds))

    @property
    def env_steps_per_chunk(self) -> int:
        return self.iterations_per_chunk * self.env.num_envs

    @property
    def num_chunks(self) -> int:
        """Chunks to reach ``total_env_steps`` (rounded up)."""
        return max(1, math.ceil(self.schedule.total_env_steps / self.env_steps_per_chunk))


GROUPS: tuple[str, ...] = (
    "env",
    "agent",
    "pixels",
    "teacher",
    "replay",
    "schedule",
    "evaluation",
    "checkpoint",
)
"""The groups of :class:`TrainConfig`, in field order."""


def _flat_fields() -> dict[str, tuple[str | None, str]]:
    table: dict[str, tuple[str | None, str]] = {}
    for top in dataclasses.fields(TrainConfig):
        if top.name in GROUPS:
            for inner in dataclasses.fields(top.default_factory):
                table[inner.metadata.get("flag", inner.name)] = (top.name, inner.name)
        else:
            table[top.name] = (None, top.name)
    return table


FLAT_FIELDS: dict[str, tuple[str | None, str]] = _flat_fields()
"""Flat name -> ``(group or None, field)``: e.g. ``"num_envs": ("env", "num_envs")``,
``"env": ("env", "name")``, ``"seeds": (None, "seeds")``."""


def to_dict(config: TrainConfig) -> dict[str, Any]:
    """JSON-ready dict of a config, by group (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def _tuples(values: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}


def from_dict(data: dict[str, Any]) -> TrainConfig:
    """Inverse of :func:`to_dict`; also reads the flat dicts of earlier versions.

    A flat dict (the ``config.json`` of jaxsafe before the groups: ``"env": "FetchReach"``,
    ``"num_envs": 16``, ...) is converted field by field with :data:`FLAT_FIELDS`. The
    static ``pr_alpha`` of earlier versions (flat, or under ``teacher``) becomes
    ``hparams.pr_alpha`` (traced since; its default 1 stays unset). A config.json without
    ``run_map`` (written before the run map existed, when every program was vmapped)
    reads as ``vmap``, so that such a run resumes as it trained.

    Raises:
        ValueError: unknown keys (naming them).
    """
    data = dict(data)
    hparams = _moved_pr_alpha(data, dict(data.pop("hparams", None) or {}))
    hparams = HyperparamsConfig(**hparams)
    sweep = SweepConfig(**_tuples(data.pop("sweep", {})))
    data.setdefault("run_map", "vmap")
    grouped = all(isinstance(data.get(g, {}), dict) for g in GROUPS)
    if not grouped:  # a flat config.json of an earlier version
        return TrainConfig.from_flat(**_tuples(data), hparams=hparams, sweep=sweep)
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown TrainConfig field(s) {unknown}")
    groups = {}
    for top in dataclasses.fields(TrainConfig):
        if top.name in GROUPS and top.name in data:
            values = data.pop(top.name)
            known = {f.name for f in dataclasses.fields(top.default_factory)}
            unknown = sorted(set(values) - known)
            if unknown:
                raise ValueError(f"unknown TrainConfig.{top.name} field(s) {unknown}")
            groups[top.name] = top.default_factory(**_tuples(values))
    return TrainConfig(**_tuples(data), **groups, hparams=hparams, sweep=sweep)


def _moved_pr_alpha(data: dict[str, Any], hparams: dict[str, Any]) -> dict[str, Any]:
    """``hparams`` with the ``pr_alpha`` of an earlier config.json (flat, or under
    ``teacher``; removed from ``data``) unless ``hparams`` sets one itself."""
    teacher = data.get("teacher")
    old = None
    if isinstance(teacher, dict) and "pr_alpha" in teacher:
        teacher = dict(teacher)
        old = teacher.pop("pr_alpha")
        data["teacher"] = teacher
    elif "pr_alpha" in data:
        old = data.pop("pr_alpha")
    # The default (1) stays unset, as the same run's config is written now.
    if old is not None and old != STATE_DEFAULTS["pr_alpha"] and hparams.get("pr_alpha") is None:
        hparams["pr_alpha"] = old
    return hparams
