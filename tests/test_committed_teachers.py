"""The teachers kept in ``benchmarks/results/`` (config.json + best_actors/, no checkpoints)
still load into today's code, and act as their evaluation says.

They are the Table 5.1 members that the pixel students of Tables 5.3 and 5.6 learn from
(``--teacher DIR --teacher-checkpoint best``); a change to the networks' layout or to the
config format that breaks them fails here, not on a GPU.
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

from jaxsafe import evaluate
from jaxsafe import program as program_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results")
TEACHERS = {
    "FetchPush": os.path.join(RESULTS, "teacher_push_scripted_cpu_run3"),
    "FetchPushBarrier": os.path.join(RESULTS, "table56_h100_partial", "teacher_barrier"),
}


@pytest.mark.parametrize("env_name", sorted(TEACHERS))
def test_a_committed_teacher_loads_and_its_members_act(env_name):
    import jaxsafe.envs as envs
    from jaxsafe import teacher as teacher_lib
    from jaxsafe.envs.base import flatten_obs

    model, ensemble = program_lib.load_teacher(TEACHERS[env_name], checkpoint="best", env=env_name)
    assert model.num_members == 3 and model.action_dim == 4
    env = envs.make(env_name)
    obs = flatten_obs(jax.jit(env.reset)(jax.random.PRNGKey(0)).obs)
    assert obs.shape == (model.obs_dim,)
    actions = np.asarray(teacher_lib.member_actions(model, ensemble, obs))
    assert actions.shape == (3, 4) and np.all(np.isfinite(actions))
    assert np.all(np.abs(actions) <= 1.0)
    assert not np.allclose(actions[0], actions[1])  # three members, not one copied


def test_the_committed_push_teacher_evaluates_as_recorded(tmp_path):
    """Its best actors over 50 episodes (the recorded 1000 used the same eval seed):
    success within sampling noise of the recorded 0.948 / 0.898 / 0.940."""
    run = TEACHERS["FetchPush"]
    with open(os.path.join(run, "evaluation_best.json")) as f:
        recorded = [r["eval/success_rate"] for r in json.load(f)["settings"][0]["runs"]]
    out = str(tmp_path / "evaluation.json")
    assert evaluate.main([run, "--best-actors", "--episodes", "50", "--num-eval-envs", "50",
                          "--eval-seed", "582784", "--out", out]) == 0  # fmt: skip
    with open(out) as f:
        result = json.load(f)
    got = [r["eval/success_rate"] for r in result["settings"][0]["runs"]]
    assert result["checkpoint_step"] is None
    # 50 episodes: a standard error of about 0.04 at 0.9; 0.2 is five of them.
    np.testing.assert_allclose(got, recorded, atol=0.2)
    assert min(got) >= 0.7
