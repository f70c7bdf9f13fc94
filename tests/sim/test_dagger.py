"""The stateless SO-101 labeller and DAgger rollouts: labels for any state, recorded with the states a policy visits."""

import numpy as np
import pytest
from lerobot_env_so101.scripted import PickPlaceController
from lerobot_env_so101.scripted.pick_place import Phase

from pdvla_generate.policies import load_lerobot_policy
from pdvla_generate.sim.dagger import dagger_episode, mix_actions
from pdvla_generate.sim.episodes import ACTION, ENV_STATE, STATE
from pdvla_generate.sim.evaluate import rollout
from pdvla_generate.sim.record import load_lerobot_dataset, record_dataset
from pdvla_generate.sim.so101 import ACTION_SCALE, collect_so101_episode, make_so101_env, pick_place_label


@pytest.fixture(scope="module")
def state_env():
    env = make_so101_env(None)
    yield env
    env.close()


def label_of_frame(frame: dict, table_z: float) -> np.ndarray:
    """The labeller's action recomputed from a recorded frame alone (block, goal, block - grasp, jaw)."""
    env_state = frame[ENV_STATE].astype(np.float64)
    block, goal = env_state[:3], env_state[3:6]
    return pick_place_label(block - env_state[6:9], block, goal, float(frame[STATE][-1]), table_z)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_labeller_alone_succeeds_and_skips_the_blind_hold(state_env, seed):
    labelled = collect_so101_episode(seed, state_env, expert="labeller")
    scripted = collect_so101_episode(seed, state_env)
    assert labelled.success and scripted.success
    assert len(labelled) < len(scripted)  # it lifts once the jaw holds, not after a fixed 10 steps


def test_labeller_agrees_with_the_controller_on_its_own_path(state_env):
    """Outside the jaw-closing hold (which the controller times blind) both give the same action, but for
    a step or two at a phase's end, where the labeller (x-y within 1 cm) starts the next move sooner."""
    agree, total = 0, 0
    for seed in range(3):
        state_env.reset(seed=seed)
        controller, done = PickPlaceController(ACTION_SCALE), False
        while not done:
            action = controller.act(*state_env.expert_inputs())
            if controller.phase is not Phase.CLOSE:
                agree += int(np.abs(action - state_env.expert_label()).max() < 0.05)
                total += 1
            _, _, terminated, truncated, _ = state_env.step(action, render=False)
            done = terminated or truncated
    assert agree / total > 0.9


def test_labeller_takes_over_a_state_the_controller_did_not_reach_itself(state_env):
    """Mid-carry, a controller that did not bring the arm there would open the jaw; the labeller carries on."""
    state_env.reset(seed=4)
    controller = PickPlaceController(ACTION_SCALE)
    while controller.phase is not Phase.TRAVERSE:
        state_env.step(controller.act(*state_env.expert_inputs()), render=False)
    fresh = PickPlaceController(ACTION_SCALE).act(*state_env.expert_inputs())
    assert fresh[3] == 1.0  # negative control: its HOVER phase lets go of the block
    assert state_env.expert_label()[3] == 0.0
    info, done, steps = {}, False, 0
    while not done:
        _, _, terminated, truncated, info = state_env.step(state_env.expert_label(), render=False)
        done, steps = terminated or truncated, steps + 1
    assert info["is_success"] and steps < 40


def test_labeller_recovers_from_noisy_motion(state_env):
    """DAgger's point: from off-course states the labels still lead to success."""
    rng = np.random.default_rng(0)
    for seed in range(3):
        state_env.reset(seed=seed)
        info, done = {}, False
        while not done:
            action = state_env.expert_label().copy()
            action[:3] = np.clip(action[:3] + rng.normal(0.0, 0.15, 3), -1.0, 1.0)
            _, _, terminated, truncated, info = state_env.step(action, render=False)
            done = terminated or truncated
        assert info["is_success"], seed


def test_mix_actions_picks_by_beta():
    rng = np.random.default_rng(0)
    policy, label = np.zeros(4), np.ones(4)
    assert mix_actions(policy, label, 0.0, rng) is policy and mix_actions(policy, label, 1.0, rng) is label
    picks = [mix_actions(policy, label, 0.3, rng) is label for _ in range(2000)]
    assert 0.25 < np.mean(picks) < 0.35
    with pytest.raises(ValueError, match="probability"):
        mix_actions(policy, label, 1.5, rng)


def test_dagger_rollout_follows_the_policy_and_records_expert_labels(so101_checkpoint):
    policy = load_lerobot_policy(so101_checkpoint)
    env = make_so101_env(32)
    try:
        episode = dagger_episode(policy, env, seed=7, beta=0.0)
        table_z = env.reset(seed=7)[0]["environment_state"][2]
        reference = rollout(policy, env, seed=7)
        expert = dagger_episode(policy, env, seed=7, beta=1.0)
        labelled = collect_so101_episode(7, env, expert="labeller")
    finally:
        env.close()
    assert len(episode) == reference.length  # beta = 0: the policy drove, step for step
    labels = episode.actions()
    assert not np.allclose(labels, reference.actions)  # frames hold the expert's labels, not the policy's actions
    for frame in episode.frames:
        np.testing.assert_allclose(frame[ACTION], label_of_frame(frame, float(table_z)), atol=1e-3)
    np.testing.assert_allclose(expert.actions(), labelled.actions(), atol=1e-6)  # beta = 1: the labeller's own run
    assert expert.success


def test_failed_dagger_rollouts_are_kept_and_counted(tmp_path, so101_checkpoint):
    policy = load_lerobot_policy(so101_checkpoint)
    env = make_so101_env(32, max_steps=12)  # too short to succeed
    try:
        summary = record_dataset(
            lambda s: dagger_episode(policy, env, s), [0, 1], tmp_path / "d", "t/d", 10, progress=False,
            keep_failed=True,
        )  # fmt: skip
    finally:
        env.close()
    assert (summary.episodes, summary.failed, summary.failed_seeds, summary.frames) == (2, 2, [0, 1], 24)
    assert load_lerobot_dataset(tmp_path / "d").meta.total_frames == 24


def test_expert_label_needs_a_reset_and_an_expert():
    import gymnasium as gym

    from pdvla_generate.sim.env import TaskEnv

    env = make_so101_env(None)
    try:
        with pytest.raises(RuntimeError, match="reset the env"):
            env.expert_label()
    finally:
        env.close()
    with pytest.raises(NotImplementedError, match="DAgger needs one"):
        TaskEnv(gym.make("CartPole-v1")).expert_label()
