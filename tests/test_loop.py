"""The compiled training loop on the probe env (fast, CPU) and one Fetch learning test.

Equivalences (STYLE 18b/d): vmapped run i == single run with seed i; scan == Python
loop over ``train_round``; ``reset``/``step`` traced once across two chunks.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import program as program_lib
from jaxsafe import sweep
from jaxsafe.algos import registry
from jaxsafe.config import TrainConfig, from_dict, to_dict
from jaxsafe.config_checks import resolve_run_map
from jaxsafe.train_state import EpisodeWindow, StepCounter
from tests.probes import CountingEnv, PointReach, tiny_train_config

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))

TINY = tiny_train_config(seeds=2)
# DrQ + robot on the pixel probe, tiny networks (one run; builds in seconds).
PIXEL_PROBE = TrainConfig.from_flat(
    env="tests.pixel_probes:PixelPointReach", algo="drq", pixels=True, network="modern",
    feature_dim=8, hidden_dims=(16,), robot_hidden_dims=(8,), num_envs=4, batch_size=8,
    replay_capacity=400, init_steps=16, chunk_length=10, eval_interval=0,
)  # fmt: skip


def _two_chunks(config):
    """``config``'s whole program (``program.build``), initialised and run for two chunks:
    ``(program, state, metrics of the second chunk)``."""
    program = program_lib.build(config)
    state = program.sweep.init(program.keys, program.hparams)
    for _ in range(2):
        state, metrics = program.sweep.train_chunk(state)
    return program, state, metrics


def _hparams(config, runs):
    return sweep.make_run_hyperparams(config, runs, registry.get_algo("sac"))


def assert_trees_close(a, b, rtol=1e-5, atol=1e-6):
    leaves_a, tree_a = jax.tree.flatten(a)
    leaves_b, tree_b = jax.tree.flatten(b)
    assert tree_a == tree_b
    for path_leaf, x, y in zip(
        jax.tree_util.tree_flatten_with_path(a)[0], leaves_a, leaves_b, strict=True
    ):
        x, y = np.asarray(x), np.asarray(y)
        name = jax.tree_util.keystr(path_leaf[0])
        assert x.shape == y.shape and x.dtype == y.dtype, name
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=rtol, atol=atol, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.fixture(scope="module")
def single():
    """Unvmapped jitted init/chunk/round of run 1 on a counting env."""
    env = CountingEnv(PointReach())
    parts = program_lib.make_train_parts(TINY, env)
    counts_after_build = (env.reset_count, env.step_count)
    runs = sweep.make_runs(TINY)
    hparams = _hparams(TINY, runs)
    one = jax.tree.map(lambda x: x[1], hparams)
    init = jax.jit(parts.init)
    chunk = jax.jit(parts.train_chunk)
    state0 = init(jax.random.PRNGKey(runs[1].seed), one)
    state1, metrics1 = chunk(state0)
    state2, metrics2 = chunk(state1)
    counts = (env.reset_count - counts_after_build[0], env.step_count - counts_after_build[1])
    return dict(
        parts=parts,
        state0=state0,
        state1=state1,
        state2=state2,
        metrics=(metrics1, metrics2),
        counts=counts,
        hparams=one,
    )


def test_reset_and_step_traced_once_across_two_chunks(single):
    assert single["counts"] == (1, 1)


def test_chunk_counters_and_schedule(single):
    state, (m1, m2) = single["state2"], single["metrics"]
    assert int(state.iteration) == 2 * TINY.schedule.chunk_length
    assert int(state.env_steps.value()) == 2 * TINY.schedule.chunk_length * TINY.env.num_envs
    assert int(state.replay.size) == 2 * TINY.schedule.chunk_length * TINY.env.num_envs
    # init_steps=12, E=4: updates from iteration 3 on; round 3 is the burst of 12 updates,
    # round 4 the regular 2 -> chunk 1 has 14 updates, chunk 2 has 4 x 2.
    assert float(m1["train/updates"]) == 12 + 2
    assert float(m2["train/updates"]) == 4 * 2
    assert int(state.agent.update_step) == 22
    for key in [
        "loss/critic",
        "loss/actor",
        "train/success_rate",
        "train/episode_return",
        "train/episode_cost",
    ]:
        assert key in m2 and np.isfinite(float(m2[key]))


def test_scan_equals_python_loop(single):
    parts = single["parts"]
    train_round = jax.jit(parts.train_round)
    state = single["state0"]
    updates = 0
    for _ in range(TINY.schedule.chunk_length // TINY.schedule.update_every):
        state, round_metrics = train_round(state)
        updates += int(round_metrics.updates)
    assert_trees_close(state, single["state1"])
    assert updates == float(single["metrics"][0]["train/updates"])


def test_vmapped_seed_equals_single_run(single):
    env = PointReach()
    init, train_chunk = program_lib.make_train(TINY, env)
    program = sweep.make_sweep(init, train_chunk)
    runs = sweep.make_runs(TINY)
    state = program.init(sweep.run_keys(runs), _hparams(TINY, runs))
    state, _ = program.train_chunk(state)
    state, metrics = program.train_chunk(state)
    assert state.iteration.shape == ()  # shared counter stays unbatched
    assert_trees_close(sweep.select_run(state, 1), single["state2"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(
        float(metrics["loss/critic"][1]), float(single["metrics"][1]["loss/critic"]), rtol=1e-4
    )


def test_sequential_run_map_equals_single_run(single):
    """``run_map="sequential"``: run i of the loop over runs is the single-agent program."""
    init, train_chunk = program_lib.make_train(TINY, PointReach())
    program = sweep.make_sweep(init, train_chunk, run_map="sequential")
    runs = sweep.make_runs(TINY)
    state = program.init(sweep.run_keys(runs), _hparams(TINY, runs))
    state, _ = program.train_chunk(state)
    state, metrics = program.train_chunk(state)
    assert state.iteration.shape == () and int(state.iteration) == int(single["state2"].iteration)
    assert_trees_close(sweep.select_run(state, 1), single["state2"])
    for name, value in single["metrics"][1].items():
        np.testing.assert_allclose(metrics[name][1], value, rtol=1e-5, atol=1e-6, err_msg=name)
    doubled = program.map_runs(lambda x, y: x * y + 1.0)(jnp.arange(3.0), jnp.full(3, 2.0))
    np.testing.assert_array_equal(doubled, [1.0, 3.0, 5.0])
    with pytest.raises(ValueError, match="unknown run_map 'scan'; choose one of"):
        sweep.make_sweep(init, train_chunk, run_map="scan")


def test_single_run_map_is_the_single_agent_program(single):
    """``run_map="single"`` (auto's choice for one run per device): the unbatched program
    with the run axis squeezed out, so its state after two chunks is the single-agent
    program's bit for bit; the vmapped program of the same run agrees to rounding."""
    runs = sweep.make_runs(TINY)
    one = TINY.replace(seeds=1, seed=runs[1].seed)
    assert [r.seed for r in sweep.make_runs(one)] == [runs[1].seed]
    states = {}
    for run_map in ("auto", "vmap"):
        program, state, metrics = _two_chunks(one.replace(run_map=run_map))
        states[program.run_map] = state
        assert metrics["loss/critic"].shape == (1,) and state.iteration.shape == ()
    assert set(states) == {"single", "vmap"}
    assert_trees_close(sweep.select_run(states["single"], 0), single["state2"], rtol=0, atol=0)
    assert_trees_close(states["single"], states["vmap"], rtol=1e-4, atol=1e-5)
    init, train_chunk = program_lib.make_train(TINY, PointReach())
    program = sweep.make_sweep(init, train_chunk, run_map="single")
    doubled = program.map_runs(lambda x, y: x * y + 1.0)
    np.testing.assert_array_equal(doubled(jnp.arange(1.0, 2.0), jnp.full(1, 2.0)), [3.0])
    np.testing.assert_array_equal(doubled(jnp.arange(3.0), jnp.full(3, 2.0)), [1.0, 3.0, 5.0])


def test_sequential_program_evaluates_as_the_vmapped_one():
    """The whole program (chunks, then the final evaluation through ``map_runs``)."""
    config = TINY.replace(seeds=3, final_eval_episodes=8, num_eval_envs=4)
    results = {}
    for run_map in ("vmap", "sequential"):
        program, state, _ = _two_chunks(config.replace(run_map=run_map))
        evaluator = program_lib.make_evaluator(
            program.config, program.env, program.parts, program.sweep.map_runs
        )
        final = program_lib.final_evaluation(
            program.config, state, program.runs, "deterministic", evaluator, {}
        )
        results[run_map] = (state.replace(replay=None), final["runs"])
    assert_trees_close(results["sequential"][0], results["vmap"][0], rtol=1e-4, atol=1e-5)
    for got, want in zip(results["sequential"][1], results["vmap"][1], strict=True):
        for name in ("eval/success_rate", "eval/episode_return", "eval/episode_cost"):
            np.testing.assert_allclose(got[name], want[name], rtol=1e-4, atol=1e-5, err_msg=name)


def test_auto_run_map_loops_over_pixel_runs_only():
    """``run_map="auto"`` (the default): sequential for a pixel program of several runs
    per device, vmap for state programs and single runs; an older config.json (no
    ``run_map``) reads as the vmap it trained with."""
    assert TrainConfig().run_map == "auto"
    cases = {(True, 3): "sequential", (True, 1): "single", (False, 3): "vmap",
             (False, 1): "single"}  # fmt: skip
    for (pixels, runs), want in cases.items():
        assert resolve_run_map("auto", pixels, runs) == want, (pixels, runs)
    assert resolve_run_map("vmap", True, 3) == "vmap"
    assert program_lib.build(TINY).run_map == "vmap"
    assert program_lib.build(PIXEL_PROBE.replace(seeds=2)).run_map == "sequential"
    assert program_lib.build(PIXEL_PROBE).run_map == "single"
    with pytest.raises(ValueError, match=r"run_map 'single' maps one run per device, but this "
                       r"program has 3 runs per device; choose auto, vmap or sequential"):  # fmt: skip
        resolve_run_map("single", False, 3)
    with pytest.raises(ValueError, match=r"unknown run_map 'scan'; choose one of \['auto'"):
        TINY.replace(run_map="scan")
    written_before = to_dict(TINY)
    del written_before["run_map"]
    assert from_dict(written_before).run_map == "vmap"
    assert from_dict(to_dict(TINY)).run_map == "auto"


@pytest.mark.slow
def test_a_pixel_program_trains_its_runs_in_turn_as_the_vmapped_one():
    """The default map of a pixel program of several runs (sequential) computes what the
    vmapped program computes: DrQ + robot on the pixel probe, 2 seeds, two chunks."""
    config = PIXEL_PROBE.replace(chunk_length=8, updates_per_iteration=1, seeds=2)
    states = {}
    for run_map in ("auto", "vmap"):
        program, state, metrics = _two_chunks(config.replace(run_map=run_map))
        assert float(metrics["train/updates"][0]) > 0
        states[program.run_map] = state.replace(replay=None)
    assert set(states) == {"sequential", "vmap"}
    assert_trees_close(states["sequential"], states["vmap"], rtol=1e-4, atol=1e-5)


def test_fractional_update_ratio():
    """update_every=2, 1 update per round = 0.5 updates per iteration; no burst."""
    config = TINY.replace(
        update_every=2, updates_per_iteration=1, chunk_length=8, init_burst=False, seeds=1
    )
    init, train_chunk = program_lib.make_train(config, PointReach())
    runs = sweep.make_runs(config)
    hparams = jax.tree.map(lambda x: x[0], _hparams(config, runs))
    state, metrics = jax.jit(train_chunk)(jax.jit(init)(jax.random.PRNGKey(0), hparams))
    # Rounds end after 2, 4, 6, 8 iterations; learning starts at 12 env steps = 3 iterations.
    assert int(state.iteration) == 8 and float(metrics["train/updates"]) == 3
    with pytest.raises(ValueError, match="multiple of update_every"):
        config.replace(chunk_length=7)


def test_hyperparameter_grid_is_seed_major():
    config = TINY.replace(
        seeds=2, sweep=dataclasses.replace(TINY.sweep, critic_lr=(1e-4, 3e-4), gamma=(0.9,))
    )
    runs = sweep.make_runs(config)
    assert [(r.seed, r.grid["critic_lr"]) for r in runs] == [
        (0, 1e-4),
        (0, 3e-4),
        (1, 1e-4),
        (1, 3e-4),
    ]
    hparams = _hparams(config, runs)
    np.testing.assert_allclose(np.asarray(hparams.critic_lr), [1e-4, 3e-4, 1e-4, 3e-4], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(hparams.gamma), [0.9] * 4, rtol=1e-6)
    assert hparams.critic_lr.dtype == jnp.float32 and not hparams.critic_lr.weak_type


def test_episode_window_keeps_last_100():
    window = EpisodeWindow.empty()
    done = jnp.ones((150,), bool)
    values = jnp.arange(150, dtype=jnp.float32)
    window = window.record(done, values > 74, values, 2 * values)
    assert int(window.count) == 100
    np.testing.assert_allclose(
        float(window.means()["train/episode_return"]), np.mean(np.arange(50, 150))
    )
    np.testing.assert_allclose(float(window.means()["train/success_rate"]), 75 / 100)
    partial = EpisodeWindow.empty().record(
        jnp.array([True, False, True]),
        jnp.array([1.0, 0.0, 0.0]),
        jnp.array([-1.0, 5.0, -3.0]),
        jnp.zeros(3),
    )
    assert int(partial.count) == 2
    np.testing.assert_allclose(float(partial.means()["train/episode_return"]), -2.0)


def test_step_counter_does_not_overflow():
    counter = StepCounter(hi=jnp.zeros((), jnp.uint32), lo=jnp.asarray(2**32 - 3, jnp.uint32))
    counter = counter.add(5).add(2**31)
    assert int(counter.value()) == 2**32 - 3 + 5 + 2**31


def test_sac_learns_probe_env(tmp_path):
    """SAC on PointReach: >= 0.8 eval success in 4.8k steps (seeds 0-2 gave 1.0, 0.985, 0.96)."""
    from jaxsafe.train import run

    config = TrainConfig.from_flat(
        env="tests.probes:PointReach",
        env_options=("cost_center=null",),
        network="modern",
        feature_dim=32,
        hidden_dims=(64, 64),
        num_envs=16,
        total_env_steps=4_800,
        batch_size=128,
        replay_capacity=10_000,
        updates_per_iteration=4,
        init_steps=320,
        log_interval=800,
        eval_interval=0,
        final_eval_episodes=200,
        num_eval_envs=100,
        hparams=dataclasses.replace(
            TINY.hparams,
            actor_lr=1e-3,
            critic_lr=1e-3,
            alpha_lr=1e-3,
            gamma=0.9,
            init_temperature=0.1,
        ),
    )
    final = run(config, str(tmp_path), tensorboard=False, progress=False)
    assert final["mean"]["eval/success_rate"] >= 0.8, final["mean"]


@pytest.mark.slow
def test_sac_learns_fetch_reach(tmp_path):
    """SAC on FetchReach state (the reach_fast default) at half its 8,064 env steps: >= 0.9
    eval success (4,032 steps, 200 final episodes: seeds 0, 1, 2 gave 1.0, 0.98, 1.0)."""
    from jaxsafe.train import run

    config = TrainConfig.from_flat(eval_interval=0, final_eval_episodes=200, total_env_steps=4032)
    final = run(config, str(tmp_path), tensorboard=False, progress=False)
    assert final["mean"]["eval/success_rate"] >= 0.9, final["mean"]


def test_scripted_warmup_stores_the_scripted_actions():
    """--init-policy scripted --init-noise 0: every warm-up action is the scripted one for
    the stored observation; after init_steps the actor acts (actions differ)."""
    from jaxsafe.envs.scripted import reach_action

    config = TrainConfig.from_flat(
        env="FetchReach",
        feature_dim=8,
        hidden_dims=(16,),
        num_envs=2,
        batch_size=4,
        replay_capacity=64,
        updates_per_iteration=1,
        init_steps=8,
        chunk_length=8,
        total_env_steps=32,
        eval_interval=0,
        init_policy="scripted",
        init_noise=0.0,
    )
    env = program_lib.make_env(config)
    init, train_chunk = program_lib.make_train(config, env)
    hparams = jax.tree.map(lambda x: x[0], _hparams(config, sweep.make_runs(config)))
    state = jax.jit(init)(jax.random.PRNGKey(0), hparams)
    state, _ = jax.jit(train_chunk)(state)
    state, _ = jax.jit(train_chunk)(state)
    data = state.replay.data
    # FetchReach state input: observation (10) ++ achieved goal (3) ++ desired goal (3)
    stored = data.action[:16]
    obs = {"observation": data.obs[:16, :10], "desired_goal": data.obs[:16, 13:]}
    expected = jax.vmap(reach_action)(obs)
    np.testing.assert_allclose(np.asarray(stored[:8]), np.asarray(expected[:8]), atol=1e-5)
    assert not np.allclose(np.asarray(stored[8:]), np.asarray(expected[8:]), atol=1e-3)


def test_the_log_names_a_scripted_warm_up():
    from jaxsafe import train
    from jaxsafe.presets import get_preset

    note = train.warm_up_note(get_preset("barrier_her_wide").replace(init_steps=32_768))
    assert "first 32,768 env steps act with the scripted policy plus noise 0.3" in note
    assert train.warm_up_note(get_preset("barrier_curriculum_cost")) is None  # random
    assert train.warm_up_note(TINY.replace(init_policy="scripted", init_steps=0)) is None


def test_init_policy_rejects_bad_values():
    with pytest.raises(ValueError, match="unknown init_policy 'expert'.*random.*scripted"):
        TINY.replace(init_policy="expert")
    with pytest.raises(ValueError, match="init_noise must be >= 0"):
        TINY.replace(init_noise=-0.1)
    with pytest.raises(ValueError, match="no scripted policy for env"):
        program_lib.make_train(TINY.replace(init_policy="scripted"), PointReach())
