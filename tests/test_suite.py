"""``pdvla bench suite``'s bookkeeping: the policy's call log read back into episodes, and the per-episode
comparison with AR (a changed token, a missing call or a missing episode must show)."""

import json

import pytest

from pdvla_generate.bench.suite import episode_chunks, read_call_log, same_episodes, settings_for


def _chunk(rows: list[list[int]]) -> dict:
    return {"event": "chunk", "token_ids": rows, "batch_size": len(rows)}


def test_call_log_splits_into_rollouts_and_episodes(tmp_path):
    lines = [{"event": "reset"}, {"event": "reset"}, _chunk([[1, 2], [3, 4]]), _chunk([[5, 6], [7, 8]]),
             {"event": "reset"}, _chunk([[9, 9], [8, 8]])]  # fmt: skip
    path = tmp_path / "calls.jsonl"
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    rollouts = read_call_log(path)
    assert [len(r) for r in rollouts] == [2, 1]  # the empty rollout (the constructor's reset) is dropped
    assert episode_chunks(rollouts) == [[[1, 2], [5, 6]], [[3, 4], [7, 8]], [[9, 9]], [[8, 8]]]


def test_same_episodes_catches_every_difference():
    ar = [[[1, 2], [3, 4]], [[5, 6]]]
    assert same_episodes(ar, [[[1, 2], [3, 4]], [[5, 6]]]) == [True, True]
    assert same_episodes(ar, [[[1, 2], [3, 5]], [[5, 6]]]) == [False, True]  # one token
    assert same_episodes(ar, [[[1, 2]], [[5, 6], [0, 0]]]) == [True, True]  # the calls both made agree
    assert same_episodes(ar, [[[1, 2], [3, 4]]]) == [True, False]  # a missing episode
    assert same_episodes(ar, [[], [[5, 6]]]) == [False, True]  # no call at all


def test_settings_put_ar_first_and_refuse_unknown_names():
    settings = settings_for(["jacobi_best", "jacobi"], horizons=[7, 16])
    assert list(settings) == ["ar", "jacobi_best", "jacobi", "jacobi_h7", "jacobi_h16"]
    assert "--policy.horizon=16" in settings["jacobi_h16"] and "--policy.init=random" in settings["jacobi_h16"]
    with pytest.raises(ValueError, match="unknown settings"):
        settings_for(["beam"])
