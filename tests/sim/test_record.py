"""Demonstrations into a LeRobotDataset and back: exact round trip, dropped failures, crash safety."""

import json

import numpy as np
import pytest

from pdvla_generate.sim.episodes import ACTION, ENV_STATE, STATE, Episode
from pdvla_generate.sim.record import SUMMARY_NAME, load_lerobot_dataset, record_dataset, samples_from_lerobot
from pdvla_generate.sim.so101 import collect_so101_episode, make_so101_env
from pdvla_generate.vla.train_vla import chunk_actions


def test_dataset_round_trips_the_demonstrations(so101_dataset, so101_seeds):
    dataset = load_lerobot_dataset(so101_dataset)
    env = make_so101_env(32)
    try:
        episodes = [collect_so101_episode(s, env) for s in so101_seeds]
    finally:
        env.close()
    assert dataset.meta.total_episodes == len(episodes)
    assert dataset.meta.total_frames == sum(len(e) for e in episodes)
    assert list(dataset.meta.tasks.index) == [episodes[0].task]
    table = dataset.hf_dataset.with_format(None)
    first = episodes[0].frames
    for key in (STATE, ENV_STATE, ACTION):
        np.testing.assert_array_equal(
            np.asarray(table[key][: len(first)], np.float32), np.stack([f[key] for f in first])
        )
    item = dataset[3]
    image = np.rint(item["observation.images.front"].numpy().transpose(1, 2, 0) * 255).astype(np.uint8)
    np.testing.assert_array_equal(image, first[3]["observation.images.front"])  # PNG frames are lossless


def test_samples_carry_state_and_action_chunks(so101_dataset):
    dataset = load_lerobot_dataset(so101_dataset)
    samples = samples_from_lerobot(dataset, chunk_size=5, episodes=[0])
    table = dataset.hf_dataset.with_format(None)
    n = len(samples)
    actions = np.asarray(table[ACTION][:n], np.float64)
    np.testing.assert_array_equal(samples.actions(), chunk_actions(actions, 5))
    state = np.concatenate([np.asarray(table[STATE][:n]), np.asarray(table[ENV_STATE][:n])], axis=1)
    np.testing.assert_allclose(samples.states(), state)
    assert samples[0].images[0].shape == (32, 32, 3) and samples[0].images[0].dtype == np.uint8


def test_state_noise_is_on_the_joints_only(so101_dataset):
    """Training noise lines up with the state the samples concatenate: joints noisy, the block's position exact."""
    from pdvla_generate.sim.train import pdvla_config

    dataset = load_lerobot_dataset(so101_dataset)
    joints, block = (dataset.meta.features[k]["shape"][0] for k in (STATE, ENV_STATE))
    config = pdvla_config(dataset, state_noise=0.05)
    assert config.state_keys == [STATE, ENV_STATE]  # the order samples_from_lerobot concatenates
    assert config.state_noise_std() == [0.05] * joints + [0.0] * block
    assert len(config.state_noise_std()) == samples_from_lerobot(dataset, 5, episodes=[0]).states().shape[1]
    assert pdvla_config(dataset).state_noise_std() is None
    with pytest.raises(ValueError, match="must be >= 0"):
        pdvla_config(dataset, state_noise=-1.0)


def test_a_policy_of_several_datasets_knows_every_datasets_tasks(so101_dataset, tmp_path):
    """Datasets recorded apart (LIBERO's two halves) hold different tasks: the exported policy's config lists
    them all, in order, or its rebuilt tokenizer would not be the trained one (negative control: the first's)."""
    from pdvla_generate.sim.train import pdvla_config

    first = load_lerobot_dataset(so101_dataset)
    other = tmp_path / "other"
    record_dataset(lambda s: _fake_episode(s, True), [0], other, "pdvla/test_other", 10, progress=False)
    second = load_lerobot_dataset(other)
    tasks = [str(t) for t in first.meta.tasks.index] + [str(t) for t in second.meta.tasks.index]
    assert len(set(tasks)) == 2 and pdvla_config([first, second]).tasks == tasks
    assert pdvla_config(first).tasks == tasks[:1]


def _fake_episode(seed: int, success: bool) -> Episode:
    frame = {STATE: np.full(3, seed, np.float32), ACTION: np.zeros(2, np.float32)}
    return Episode("task", seed, [dict(frame), dict(frame)], success)


def test_failed_demonstrations_are_dropped_and_counted(tmp_path):
    summary = record_dataset(
        lambda s: _fake_episode(s, s % 2 == 0), range(5), tmp_path / "d", "t/d", 10, progress=False
    )
    assert (summary.episodes, summary.failed, summary.failed_seeds) == (3, 2, [1, 3])
    assert load_lerobot_dataset(tmp_path / "d").meta.total_episodes == 3
    assert json.loads((tmp_path / "d" / SUMMARY_NAME).read_text())["failed_seeds"] == [1, 3]


def test_a_crash_leaves_the_previous_dataset_intact(tmp_path):
    root = tmp_path / "d"
    record_dataset(lambda s: _fake_episode(s, True), range(2), root, "t/d", 10, progress=False)
    before = sorted(p.relative_to(root) for p in root.rglob("*"))

    def crash(seed):
        if seed == 1:
            raise KeyboardInterrupt
        return _fake_episode(seed, True)

    with pytest.raises(KeyboardInterrupt):
        record_dataset(crash, range(3), root, "t/d", 10, progress=False)
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before
    assert load_lerobot_dataset(root).meta.total_episodes == 2
    assert [p.name for p in tmp_path.iterdir()] == ["d"]  # no temporary folder left behind


def test_all_failed_is_an_error(tmp_path):
    with pytest.raises(RuntimeError, match="all 2 demonstrations failed"):
        record_dataset(lambda s: _fake_episode(s, False), range(2), tmp_path / "d", "t/d", 10, progress=False)


def test_missing_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="record one first"):
        load_lerobot_dataset(tmp_path)
