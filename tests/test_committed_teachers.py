"""The teachers kept in ``benchmarks/results/`` (config.json + best_actors/, no checkpoints)
still load into today's code, and act as their evaluation says.

They are the Table 5.1 members that the pixel students of Tables 5.2, 5.3 and 5.6 learn from
(``--teacher DIR --teacher-checkpoint best``); a change to the networks' layout or to the
config format that breaks them fails here, not on a GPU. (``jaxsafe.evaluate
--best-actors`` on such a directory is checked in ``tests/test_teacher.py``.)
"""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

from jaxsafe import program as program_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results")
TEACHERS = {
    "FetchReach": os.path.join(RESULTS, "teacher_reach_cpu_run2"),
    "FetchPush": os.path.join(RESULTS, "teacher_push_scripted_cpu_run3"),
    "FetchPushBarrier": os.path.join(RESULTS, "table56_h100_partial", "teacher_barrier"),
}


# The Reward Based runs (0, 4, 8) of the 12-run ``barrier_her_scaled`` Table 5.4 program,
# picked with ``--teacher-members``.
SCALED = os.path.join(RESULTS, "barrier_costscale_h200")
SCALED_MEMBERS = (0, 4, 8)


def _load(env_name):
    return program_lib.load_teacher(TEACHERS[env_name], checkpoint="best", env=env_name)


@pytest.mark.parametrize(
    "env_name, run, members",
    [(env, TEACHERS[env], None) for env in sorted(TEACHERS)]
    + [("FetchPushBarrier", SCALED, SCALED_MEMBERS)],
)
def test_a_committed_teacher_loads_and_its_members_act(env_name, run, members):
    import jaxsafe.envs as envs
    from jaxsafe import teacher as teacher_lib
    from jaxsafe.envs.base import flatten_obs

    model, ensemble = program_lib.load_teacher(
        run, members=members, checkpoint="best", env=env_name
    )
    assert model.num_members == 3 and model.action_dim == 4
    obs = flatten_obs(jax.jit(envs.make(env_name).reset)(jax.random.PRNGKey(0)).obs)
    assert obs.shape == (model.obs_dim,)
    actions = np.asarray(teacher_lib.member_actions(model, ensemble, obs))
    assert actions.shape == (3, 4) and np.all(np.isfinite(actions))
    assert np.all(np.abs(actions) <= 1.0)
    assert not np.allclose(actions[0], actions[1])  # three members, not one copied


def test_the_committed_push_teacher_still_pushes():
    """Each member's tanh(mu), 16 episodes from Table 5.1's evaluation seed: the
    members' recorded 1000-episode success is 0.948 / 0.898 / 0.940
    (``evaluation_best.json``); 16 episodes at 0.9 give fewer than 10 successes with
    probability 0.003, and the seed is fixed."""
    import jax.numpy as jnp

    import jaxsafe.envs as envs
    from jaxsafe import teacher as teacher_lib
    from jaxsafe.envs.base import flatten_obs

    model, ensemble = _load("FetchPush")
    env = envs.make("FetchPush")

    def episode(member, key):
        def step(state, _):
            action = teacher_lib.member_actions(model, ensemble, flatten_obs(state.obs))[member]
            state = env.step(state, action)
            return state, state.is_success

        _, success = jax.lax.scan(step, env.reset(key), None, length=50)
        return success[-1]  # SPEC F: success at the final step

    keys = jax.random.split(jax.random.PRNGKey(582784), 16)
    members = jnp.arange(3)
    success = jax.jit(jax.vmap(jax.vmap(episode, (None, 0)), (0, None)))(members, keys)
    per_member = np.asarray(success, np.float32).mean(axis=1)
    assert np.all(per_member >= 10 / 16), per_member


def test_the_scaled_programs_members_are_its_reward_based_runs():
    """The members of ``SCALED`` (loaded above; 1000 dense-reward episodes of their best
    actors: 0.945 / -11.319 / 1.373, ``table51_reward_members.json``) are its Reward
    Based runs. An index past the program's 12 runs is refused."""
    import json

    with open(os.path.join(SCALED, "config.json")) as f:
        modes = [r["cost"] for r in json.load(f)["runs"]]
    assert [modes[i] for i in SCALED_MEMBERS] == ["reward"] * 3
    with pytest.raises(ValueError):
        program_lib.load_teacher(SCALED, members=(0, 12), checkpoint="best")
