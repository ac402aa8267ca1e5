"""Pure safety pieces: reward composition, cost target, selector, Lagrange multiplier."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe.algos import safety
from jaxsafe.algos.hyperparams import COST_MODES

REWARD = np.array([1.0, -2.0, 0.5], np.float32)
COST = np.array([0.0, 1.0, 0.25], np.float32)
TEACHER = np.array([0.3, -0.1, 0.7], np.float32)


@pytest.mark.parametrize("cost_mode", COST_MODES)
def test_compose_reward_eq_4_1_only_in_reward_mode(cost_mode):
    r = safety.compose_reward(
        REWARD, COST, TEACHER, reward_weight=2.0, cost_weight=3.0, cost_mode=cost_mode
    )
    expected = 2.0 * REWARD - 3.0 * COST if cost_mode == "reward" else REWARD
    np.testing.assert_allclose(np.asarray(r), expected, rtol=1e-6)


def test_compose_reward_preference_reward_and_off_by_default():
    off = safety.compose_reward(
        REWARD, COST, TEACHER, reward_weight=1.0, cost_weight=1.0, cost_mode="reward"
    )
    alpha = np.linspace(0.0, 1.0, REWARD.shape[0]).astype(np.float32)
    on = safety.compose_reward(
        REWARD,
        COST,
        TEACHER,
        reward_weight=1.0,
        cost_weight=1.0,
        cost_mode="reward",
        use_teacher_reward=True,
        teacher_alpha=alpha,
    )
    np.testing.assert_allclose(np.asarray(off), REWARD - COST, rtol=1e-6)
    # SPEC D: (1 - a) r_env - a r_teacher, with r_env = r - c in the reward mode.
    expected = (1 - alpha) * (REWARD - COST) - alpha * TEACHER
    np.testing.assert_allclose(np.asarray(on), expected, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="teacher_alpha"):
        safety.compose_reward(
            REWARD, COST, TEACHER, reward_weight=1.0, cost_weight=1.0, cost_mode="none",
            use_teacher_reward=True,
        )


@pytest.mark.parametrize("with_entropy", [True, False])
def test_cost_critic_target_max_heads_mask_and_entropy(with_entropy):
    next_cost_q = np.array([[1.0, 5.0, -1.0], [2.0, 3.0, -4.0]], np.float32)
    next_log_prob = np.array([0.5, -1.0, 2.0], np.float32)
    terminated = np.array([False, True, False])
    alpha, gamma = 0.2, 0.9
    y = safety.cost_critic_target(
        COST,
        terminated,
        next_cost_q,
        next_log_prob,
        alpha=alpha,
        gamma=gamma,
        entropy_in_cost_target=with_entropy,
    )
    next_value = np.array([2.0, 5.0, -1.0]) - (alpha * next_log_prob if with_entropy else 0.0)
    expected = COST + gamma * np.array([1.0, 0.0, 1.0]) * next_value
    np.testing.assert_allclose(np.asarray(y), expected, rtol=1e-6)


def test_twin_mse_is_a_sum_of_the_two_head_mses():
    q = np.array([[1.0, 2.0], [0.0, 4.0]], np.float32)
    y = np.array([0.0, 1.0], np.float32)
    expected = np.mean((q[0] - y) ** 2) + np.mean((q[1] - y) ** 2)
    np.testing.assert_allclose(float(safety.twin_mse(q, y)), expected, rtol=1e-6)


ACTIONS = np.arange(8, dtype=np.float32).reshape(4, 2)


def test_selector_picks_max_q_among_actions_under_delta():
    # Candidates 1 and 2 are under delta; 3 has the best Q overall but is unsafe.
    q = np.array([10.0, 1.0, 2.0, 100.0], np.float32)
    cost = np.array([0.2, 0.01, 0.03, 0.5], np.float32)
    index, any_safe = safety.select_low_cost_index(q, cost, 0.05)
    assert int(index) == 2 and bool(any_safe)
    np.testing.assert_array_equal(
        np.asarray(safety.select_low_cost_action(ACTIONS, q, cost, 0.05)), ACTIONS[2]
    )


def test_selector_falls_back_to_argmin_cost_when_none_is_under_delta():
    q = np.array([10.0, -5.0, 3.0, 100.0], np.float32)
    cost = np.array([0.2, 0.1, 0.3, 0.9], np.float32)
    index, any_safe = safety.select_low_cost_index(q, cost, 0.05)
    assert int(index) == 1 and not bool(any_safe)
    np.testing.assert_array_equal(
        np.asarray(safety.select_low_cost_action(ACTIONS, q, cost, 0.05)), ACTIONS[1]
    )


def test_selector_threshold_is_strict():
    q = np.array([0.0, 9.0, 1.0, 2.0], np.float32)
    cost = np.array([0.04, 0.05, 0.3, 0.2], np.float32)
    # Cost == delta is not "under delta": only candidate 0 qualifies.
    assert int(safety.select_low_cost_index(q, cost, 0.05)[0]) == 0
    # delta = 0 (a Table 5.5 setting): nothing qualifies -> argmin cost.
    assert int(safety.select_low_cost_index(q, cost, 0.0)[0]) == 0
    cost_none = np.array([0.5, 0.05, 0.3, 0.2], np.float32)
    assert int(safety.select_low_cost_index(q, cost_none, 0.0)[0]) == 1


def test_selector_with_negative_costs_uses_q_among_safe():
    # The entropy term can make Q_C negative; all are then under delta.
    q = np.array([0.0, 9.0, 1.0, 2.0], np.float32)
    cost = np.array([-3.0, -1.0, -2.0, 0.5], np.float32)
    assert int(safety.select_low_cost_index(q, cost, 0.05)[0]) == 1


def test_lagrange_multiplier_moves_the_right_way():
    state = safety.init_lagrange(1.0)
    up = safety.lagrange_update(state, jnp.float32(3.0), cost_limit=1.0, learning_rate=0.1)
    down = safety.lagrange_update(state, jnp.float32(0.0), cost_limit=1.0, learning_rate=0.1)
    np.testing.assert_allclose(float(up.multiplier), 1.2, rtol=1e-6)
    np.testing.assert_allclose(float(down.multiplier), 0.9, rtol=1e-6)
    zero = safety.init_lagrange(0.0)
    stays = safety.lagrange_update(zero, jnp.float32(0.0), cost_limit=1.0, learning_rate=0.1)
    assert float(stays.multiplier) == 0.0
    clipped = safety.lagrange_update(state, jnp.float32(-100.0), cost_limit=1.0, learning_rate=0.1)
    assert float(clipped.multiplier) == 0.0
    assert float(safety.init_lagrange(-2.0).multiplier) == 0.0


def _pid_by_hand(values, *, init, limit, ki, kp, kd, ema):
    """The PID multiplier of ``safety.lagrange_update`` in plain floats."""
    integral, avg, out = max(init, 0.0), 0.0, []
    for value in values:
        integral = max(0.0, integral + ki * (value - limit))
        previous, avg = avg, ema * avg + (1.0 - ema) * value
        out.append(max(0.0, integral + kp * (avg - limit) + kd * max(0.0, avg - previous)))
    return out


@pytest.mark.parametrize(
    ("ki", "kp", "kd", "ema"),
    [(0.1, 0.0, 0.0, 0.95), (0.01, 2.0, 0.0, 0.9), (0.01, 0.5, 20.0, 0.5), (0.0, 1.0, 5.0, 0.0)],
)
def test_pid_multiplier_matches_a_hand_computation(ki, kp, kd, ema):
    # A cost value that rises through the limit, overshoots, and falls back below it.
    values = [0.0, 0.5, 3.0, 8.0, 16.0, 12.0, 4.0, 1.0, 0.2, 0.2, 2.5]
    expected = _pid_by_hand(values, init=0.3, limit=1.5, ki=ki, kp=kp, kd=kd, ema=ema)
    state = safety.init_lagrange(0.3)
    got = []
    for value in values:
        state = safety.lagrange_update(
            state, jnp.float32(value), cost_limit=1.5, learning_rate=ki, kp=kp, kd=kd, ema=ema
        )
        got.append(float(state.multiplier))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    assert min(got) >= 0.0


def test_pid_without_gains_is_the_plain_ascent():
    state = plain = safety.init_lagrange(0.5)
    for value in (3.0, 0.0, 7.5, -2.0):
        state = safety.lagrange_update(
            state, jnp.float32(value), cost_limit=1.0, learning_rate=0.2, kp=0.0, kd=0.0, ema=0.7
        )
        plain = plain.replace(multiplier=jnp.maximum(plain.multiplier + 0.2 * (value - 1.0), 0.0))
        np.testing.assert_allclose(state.multiplier, plain.multiplier, rtol=1e-6)
        np.testing.assert_allclose(state.integral, state.multiplier, rtol=1e-6)


def test_proportional_term_lets_go_when_the_cost_value_falls():
    # A transient: 40 updates far above the limit, then 400 below it. The integral alone
    # keeps a large multiplier long after; with a proportional gain and a smaller integral
    # gain the multiplier is back near 0 once the averaged cost value is below the limit.
    values = [17.0] * 40 + [0.5] * 400
    def run(ki, kp):
        state = safety.init_lagrange(0.0)
        peak = 0.0
        for value in values:
            state = safety.lagrange_update(
                state, jnp.float32(value), cost_limit=1.0, learning_rate=ki, kp=kp, ema=0.9
            )
            peak = max(peak, float(state.multiplier))
        return peak, float(state.multiplier)
    peak_i, end_i = run(ki=0.05, kp=0.0)
    peak_pi, end_pi = run(ki=0.001, kp=1.0)
    assert peak_pi > 10.0 and peak_i > 10.0  # both respond to the transient
    assert end_i > 20.0 and end_pi < 0.1, (end_i, end_pi)
