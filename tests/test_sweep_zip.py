"""Paired sweeps (``--sweep.zip``): run table, hyper-parameters, checks and the CLI flag."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from jaxsafe import sweep, train
from jaxsafe.algos import registry
from jaxsafe.config import HyperparamsConfig, SweepConfig
from tests.probes import tiny_train_config

TINY = tiny_train_config(seeds=2, seed=3, hparams=HyperparamsConfig(lagrange_lr=0.0))
ZIPPED = SweepConfig(
    zip=True,
    cost=("reward", "reward", "lagrangian", "lagrangian"),
    cost_weight=(2.0, 4.0, 1.0, 1.0),
    init_lagrange=(0.0, 0.0, 2.0, 4.0),
)


def _table(config):
    runs = sweep.make_runs(config)
    values = sweep.make_run_hyperparams(config, runs, registry.get_algo("sac"))
    return runs, jax.tree.map(np.asarray, values)


def test_zip_pairs_the_lists_seed_major():
    runs, values = _table(TINY.replace(sweep=ZIPPED))
    assert len(runs) == 2 * 4
    assert [(r.seed_index, r.cost, r.grid["cost_weight"], r.grid["init_lagrange"]) for r in runs] == [
        (s, c, w, lam)
        for s in range(2)
        for c, w, lam in zip(ZIPPED.cost, ZIPPED.cost_weight, ZIPPED.init_lagrange, strict=True)
    ]
    assert runs[5].name == "seed4,cost=reward,cost_weight=4,init_lagrange=0"
    np.testing.assert_array_equal(values.cost_weight, [2, 4, 1, 1] * 2)
    np.testing.assert_array_equal(values.init_lagrange, [0, 0, 2, 4] * 2)
    np.testing.assert_array_equal(values.cost_shaping, [1, 1, 0, 0] * 2)


def test_zipped_run_has_the_values_of_the_same_crossed_run():
    """A setting of the paired grid is the run of the crossed grid with the same values:
    same key, same traced hyper-parameters (so the same training, by vmap equivalence)."""
    zipped_runs, zipped = _table(TINY.replace(sweep=ZIPPED))
    crossed_config = TINY.replace(
        sweep=SweepConfig(cost=("lagrangian",), cost_weight=(1.0,), init_lagrange=(2.0, 4.0))
    )
    crossed_runs, crossed = _table(crossed_config)
    for zi, run in enumerate(zipped_runs):
        if run.cost != "lagrangian":
            continue
        (ci,) = [i for i, c in enumerate(crossed_runs) if c.name == run.name]
        assert run.seed == crossed_runs[ci].seed
        for (path, leaf), other in zip(
            jax.tree_util.tree_flatten_with_path(zipped)[0], jax.tree.leaves(crossed), strict=True
        ):
            np.testing.assert_array_equal(leaf[zi], other[ci], err_msg=jax.tree_util.keystr(path))
    # Without --sweep.cost the agent's mode pairs with every setting.
    plain = TINY.replace(
        cost="reward", sweep=SweepConfig(zip=True, cost_weight=(1.0, 2.0), reward_weight=(1.0, 0.5))
    )
    runs, values = _table(plain)
    assert [r.grid for r in runs[:2]] == [
        {"reward_weight": 1.0, "cost_weight": 1.0},
        {"reward_weight": 0.5, "cost_weight": 2.0},
    ]
    np.testing.assert_array_equal(values.reward_weight, [1, 0.5] * 2)


def test_zip_checks():
    with pytest.raises(ValueError, match=r"one length; got --sweep.cost 4, --sweep.cost-weight 3"):
        TINY.replace(sweep=dataclasses.replace(ZIPPED, cost_weight=(2.0, 4.0, 1.0)))
    with pytest.raises(ValueError, match="none is given"):
        TINY.replace(sweep=SweepConfig(zip=True))
    with pytest.raises(ValueError, match="twice; each setting trains once per seed"):
        TINY.replace(sweep=dataclasses.replace(ZIPPED, init_lagrange=(0.0, 0.0, 2.0, 2.0), cost_weight=(2.0, 4.0, 1.0, 1.0)))
    with pytest.raises(ValueError, match="lists a cost mode twice"):
        TINY.replace(sweep=dataclasses.replace(ZIPPED, zip=False))
    # A fixed value may be repeated, not changed: reward runs fix the multiplier at 0.
    with pytest.raises(ValueError, match="--sweep.init-lagrange cannot be combined"):
        _table(TINY.replace(sweep=dataclasses.replace(ZIPPED, init_lagrange=(1.0, 0.0, 2.0, 4.0))))


def test_zip_flag_through_the_cli(tmp_path):
    args = ["--sweep.zip", "--sweep.cost", "reward", "lagrangian", "--sweep.cost-weight", "2", "1",
            "--sweep.init-lagrange", "0", "3", "--out", str(tmp_path / "r")]
    config = train.parse_args(args).config
    assert config.sweep.zip and config.sweep.cost == ("reward", "lagrangian")
    seed = config.run_seeds[0]
    assert [r.name for r in sweep.make_runs(config)][:2] == [
        f"seed{seed},cost=reward,cost_weight=2,init_lagrange=0",
        f"seed{seed},cost=lagrangian,cost_weight=1,init_lagrange=3",
    ]
    # config.json round trip keeps the pairing.
    from jaxsafe.config import from_dict, to_dict

    assert from_dict(to_dict(config)).sweep == config.sweep


def test_a_zipped_program_trains_and_reports_each_setting(tmp_path):
    config = TINY.replace(seeds=1, sweep=ZIPPED)
    final = train.run(config, str(tmp_path / "zip"), tensorboard=False, progress=False)
    assert [r["name"] for r in final["runs"]] == [r.name for r in sweep.make_runs(config)]
    assert list(final["by_setting"]) == [
        "cost=reward,cost_weight=2,init_lagrange=0",
        "cost=reward,cost_weight=4,init_lagrange=0",
        "cost=lagrangian,cost_weight=1,init_lagrange=2",
        "cost=lagrangian,cost_weight=1,init_lagrange=4",
    ]
    assert set(final["by_cost_mode"]) == {"reward", "lagrangian"}
    # Table 5.4 gets one row per setting of each mode, named without the values the mode
    # fixes anyway (a reward run's multiplier is 0 whatever the sweep says).
    from experiments import table54

    rows = [row["row"] for row in table54.table_5_4([final])]
    assert rows == [
        "Reward Based, cost_weight=2",
        "Reward Based, cost_weight=4",
        "Lagrangian (not in the thesis), cost_weight=1,init_lagrange=2",
        "Lagrangian (not in the thesis), cost_weight=1,init_lagrange=4",
    ]
