"""The scripted ALOHA transfer-cube expert (``pdvla_generate.sim.aloha``)."""

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from pdvla_generate.sim.aloha import (  # noqa: E402
    EPISODE_STEPS,
    START_LEFT,
    START_RIGHT,
    TASK,
    collect_aloha_episode,
    cube_pose,
    interpolate_waypoints,
    transfer_waypoints,
)
from pdvla_generate.sim.episodes import ACTION, ENV_STATE, IMAGE_PREFIX, STATE  # noqa: E402

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def episodes():
    return {seed: collect_aloha_episode(seed, render=False) for seed in SEEDS}


def test_expert_transfers_the_cube(episodes):
    for seed, episode in episodes.items():
        assert episode.success, seed
        assert len(episode) == EPISODE_STEPS
        assert episode.frames[-1][ENV_STATE][2] > 0.15, "the left gripper should still hold the cube up at the end"


def test_same_seed_same_actions(episodes):
    again = collect_aloha_episode(SEEDS[0], render=False)
    np.testing.assert_array_equal(again.actions(), episodes[SEEDS[0]].actions())


def test_seeds_place_the_cube_differently(episodes):
    starts = np.stack([episodes[seed].frames[0][ENV_STATE] for seed in SEEDS])
    np.testing.assert_allclose(starts, np.stack([cube_pose(seed)[:3] for seed in SEEDS]), atol=1e-6)
    assert len({tuple(p) for p in starts.round(4)}) == len(SEEDS)
    assert np.all((starts[:, 0] >= 0) & (starts[:, 0] <= 0.2) & (starts[:, 1] >= 0.4) & (starts[:, 1] <= 0.6))


def test_frames_keys_shapes_and_dtypes(episodes):
    episode = collect_aloha_episode(SEEDS[0], image_size=(48, 64))
    assert episode.task == TASK and episode.seed == SEEDS[0] and episode.cameras() == ["top"]
    expected = {IMAGE_PREFIX + "top": ((48, 64, 3), np.uint8), STATE: ((14,), np.float32)}
    expected |= {ENV_STATE: ((3,), np.float32), ACTION: ((14,), np.float32)}
    for frame in (episode.frames[0], episode.frames[-1]):
        assert {k: (v.shape, v.dtype) for k, v in frame.items()} == expected
    assert episode.frames[0][IMAGE_PREFIX + "top"].std() > 10  # a scene, not a blank frame
    np.testing.assert_array_equal(episode.actions(), episodes[SEEDS[0]].actions())
    assert set(episodes[SEEDS[0]].frames[0]) == {STATE, ENV_STATE, ACTION}


def test_waypoints_are_met_and_the_last_is_held():
    left, right = transfer_waypoints(cube_pose(3)[:3])
    for waypoints in (left, right):
        path = interpolate_waypoints(waypoints, EPISODE_STEPS)
        np.testing.assert_allclose(path[waypoints[:, 0].astype(int)], waypoints[:, 1:], atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(path[:, 3:7], axis=1), 1.0, atol=1e-9)
        np.testing.assert_allclose(path[-1], waypoints[-1, 1:], atol=1e-9)


def test_start_poses_match_the_robot():
    from dm_control import mujoco
    from gym_aloha.constants import ASSETS_DIR, START_ARM_POSE

    physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / "bimanual_viperx_end_effector_transfer_cube.xml"))
    physics.data.qpos[:16] = START_ARM_POSE
    physics.forward()
    for side, start in (("left", START_LEFT), ("right", START_RIGHT)):
        np.testing.assert_allclose(physics.named.data.xpos[f"vx300s_{side}/gripper_link"], start[:3], atol=1e-5)
        np.testing.assert_allclose(physics.named.data.xquat[f"vx300s_{side}/gripper_link"], start[3:], atol=1e-5)


def test_wrapper_reports_state_cube_and_renders_on_request():
    from pdvla_generate.sim.aloha import make_aloha_env

    env = make_aloha_env((48, 64), max_steps=5)
    try:
        obs, info = env.reset(seed=1)
        assert obs["pixels"]["top"].shape == (48, 64, 3) and obs["pixels"]["top"].std() > 10
        np.testing.assert_allclose(obs["environment_state"], cube_pose(1)[:3], atol=1e-6)
        assert obs["agent_pos"].shape == (14,) and info["is_success"] is False
        obs, _, _, _, info = env.step(np.asarray(obs["agent_pos"], np.float32), render=False)
        assert "pixels" not in obs and info["is_success"] is False
        assert env.task_description == TASK
    finally:
        env.close()


def test_zero_policy_scores_zero_through_lerobot_eval():
    from lerobot.envs.factory import make_env
    from sim_helpers import zero_policy_success

    from pdvla_generate.lerobot import AlohaPDVLAEnv

    envs = make_env(AlohaPDVLAEnv(episode_length=6, image_height=48, image_width=64), n_envs=1)
    assert zero_policy_success(envs["aloha_pdvla"][0], action_dim=14) == 0.0


def test_wrist_spring_keeps_every_demonstration_in_one_posture(monkeypatch):
    """Without the spring the right wrist's two redundant rolls drift to +-3.1 rad on some seeds (a posture
    a cloned policy cannot tell apart); with it they stay near zero and the handover still succeeds."""
    from pdvla_generate.sim import aloha

    flipped_seed = 1000  # flips without the spring
    right_rolls = [10, 12]
    with_spring = aloha.expert_joint_trajectory(cube_pose(flipped_seed))
    assert np.abs(with_spring[:, right_rolls]).max() < 0.5
    monkeypatch.setattr(aloha, "WRIST_SPRING", {})
    without = aloha.expert_joint_trajectory(cube_pose(flipped_seed))
    assert np.abs(without[:, right_rolls]).max() > 2.5  # negative control


def test_expert_label_follows_the_plan_for_the_step_the_episode_is_at():
    """DAgger's ALOHA labels: the expert's plan for the reset cube, indexed by the episode's step."""
    from pdvla_generate.sim.aloha import expert_joint_trajectory, make_aloha_env

    env = make_aloha_env()
    try:
        with pytest.raises(RuntimeError, match="reset the env"):
            env.expert_label()
        env.reset(seed=4)
        plan = expert_joint_trajectory(cube_pose(4))
        labels, success = [], False
        for _ in range(EPISODE_STEPS):
            labels.append(env.expert_label())
            info = env.step(labels[-1], render=False)[4]
            success = success or info["is_success"]
        np.testing.assert_array_equal(np.stack(labels), plan)
        assert success
        env.reset(seed=4)
        env.step(np.zeros(14), render=False)  # a stray step: the label moves on with the clock, not the state
        np.testing.assert_array_equal(env.expert_label(), plan[1])
    finally:
        env.close()
