"""Run by tests/test_solver_settings.py with ``--env-option``: checks the options arrive."""

import os

import jaxsafe.envs as envs


def test_options_reach_the_model():
    expected = int(os.environ["PROBE_ITERATIONS"])
    env = envs.make("FetchPush")
    assert env.mj_model.opt.iterations == expected
    assert env.mjx_model.opt.iterations == expected
    assert env.config.n_substeps == 10


def test_explicit_keyword_wins():
    assert envs.make("FetchReach", n_substeps=20).config.n_substeps == 20


def test_a_failure_is_reported():
    assert os.environ.get("PROBE_FAIL") != "1", "probe asked to fail"
