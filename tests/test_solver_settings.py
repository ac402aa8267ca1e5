"""Solver options of the envs and the settings grid that runs the physics tests under them."""

import pytest

import jaxsafe.envs as envs
from experiments import solver_settings


def test_solver_iterations_reach_the_mjx_model():
    env = envs.make("FetchReach", solver_iterations=3, ls_iterations=2)
    assert (env.mj_model.opt.iterations, env.mj_model.opt.ls_iterations) == (3, 2)
    assert (env.mjx_model.opt.iterations, env.mjx_model.opt.ls_iterations) == (3, 2)
    default = envs.make("FetchReach")
    assert (default.mjx_model.opt.iterations, default.mjx_model.opt.ls_iterations) == (4, 4)


@pytest.mark.parametrize("field", ["solver_iterations", "ls_iterations"])
@pytest.mark.parametrize("value", [0, -1, 2.5, True])
def test_bad_iterations_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        envs.make("FetchReach", **{field: value})


def test_settings_grid_runs_tests_under_each_option(monkeypatch):
    probe = ("tests/env_option_probe.py",)
    monkeypatch.setenv("PROBE_ITERATIONS", "3")
    row = solver_settings.run_setting({"n_substeps": 10, "solver_iterations": 3}, probe, 1)
    assert row["green"] and row["num_passed"] == 3 and row["failed"] == {}
    monkeypatch.setenv("PROBE_FAIL", "1")
    row = solver_settings.run_setting({"n_substeps": 10, "solver_iterations": 3}, probe, 1)
    assert not row["green"]
    assert list(row["failed"]) == ["env_option_probe::test_a_failure_is_reported"]
    assert "probe asked to fail" in row["failed"]["env_option_probe::test_a_failure_is_reported"]


def test_unknown_env_option_names_the_allowed_ones():
    with pytest.raises(RuntimeError, match="allowed"):
        solver_settings.run_setting({"n_substep": 10}, ("tests/env_option_probe.py",), 1)
