"""Suite-wide options.

``--env-option KEY=VALUE`` (repeatable) runs the tests with other env settings, for
example the physics and parity tests at fewer substeps or solver iterations::

    python -m pytest tests/envs/test_physics.py tests/envs/test_parity.py \\
        --env-option n_substeps=10 --env-option solver_iterations=3

Each option becomes a default of every ``jaxsafe.envs.make`` call of the session (a
test's own keyword arguments win; ``cost_geometry`` only reaches FetchPushBarrier).
``experiments/solver_settings.py`` runs those tests over a grid of settings this way.
"""

from __future__ import annotations

import functools
import os
import sys

# The tests' compilation cache keeps every program, not only those compiling for >= 1 s
# (JAX's default): the suite compiles many sub-second programs, which then load instead
# of compiling again on the next run. Subprocesses (the CLI and multi-process tests)
# inherit the variable; the programs themselves are unchanged.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
if "jax" in sys.modules:
    sys.modules["jax"].config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
    )


def pytest_addoption(parser):
    parser.addoption(
        "--env-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="FetchConfig default for every env the tests make (repeatable), e.g. n_substeps=10",
    )


def pytest_configure(config):
    options = config.getoption("--env-option")
    if not options:
        return
    import jaxsafe.envs as envs
    from jaxsafe.config_checks import parse_env_options

    forced = parse_env_options(tuple(options))
    envs.make("FetchPushBarrier", **forced)  # unknown keys or bad values fail here, named
    make = envs.make

    @functools.wraps(make)
    def make_with_options(name, **kwargs):
        defaults = {
            k: v for k, v in forced.items() if k != "cost_geometry" or name == "FetchPushBarrier"
        }
        return make(name, **{**defaults, **kwargs})

    envs.make = make_with_options
    config._jaxsafe_env_options = forced


def pytest_report_header(config):
    forced = getattr(config, "_jaxsafe_env_options", None)
    if forced:
        return f"jaxsafe env options for every env: {forced}"
    return None
