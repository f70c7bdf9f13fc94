"""``pdvla sim demo`` and the interleaved evaluation behind it: seed by seed, every setting in turn."""

from __future__ import annotations

import json

import pytest

from pdvla_generate.lerobot.modeling_pdvla import PDVLAPolicy
from pdvla_generate.sim import cli, evaluate, tasks
from pdvla_generate.sim.evaluate import Setting
from pdvla_generate.sim.so101 import make_so101_env


def short_so101(monkeypatch, steps: int = 8) -> None:
    env = tasks.SimEnv("so101", "t", 10, "so101", lambda: make_so101_env(32, max_steps=steps), None)
    monkeypatch.setitem(tasks.ENVS, "so101", lambda: env)


def test_settings_run_interleaved_and_keep_their_own_pool(so101_checkpoint, monkeypatch):
    """Jacobi listed before AR still finds its reference; the n-gram setting's pool survives across its own
    episodes only; each seed runs under every setting before the next seed starts."""
    policy = PDVLAPolicy.from_pretrained(str(so101_checkpoint))
    ran, real = [], evaluate.rollout

    def spy(p, env, seed):
        pool_before = p.ngram_pool
        result = real(p, env, seed)
        ran.append((seed, p.config.decoding, p.config.refine, pool_before, p.ngram_pool))
        return result

    monkeypatch.setattr(evaluate, "rollout", spy)
    settings = [Setting("jacobi", 21, "warm_start", 5, "ngram"), Setting("autoregressive", chunk_size=5)]
    records = evaluate.evaluate(policy, lambda: make_so101_env(32, max_steps=10), "so101", settings, [0, 1], False)
    assert [(s, d) for s, d, *_ in ran] == [(0, "jacobi"), (0, "autoregressive"), (1, "jacobi"), (1, "autoregressive")]
    assert records[0]["same_actions_as_ar"] is True and records[1]["same_actions_as_ar"] is None
    first, second = ran[0], ran[2]
    assert first[3] is None and first[4] is not None, "the pool is made by the setting's first chunk"
    assert second[3] is first[4], "the n-gram setting continues its own pool on the next seed"
    assert all(entry[3] is None and entry[4] is None for entry in (ran[1], ran[3])), "AR never sees a pool"
    assert len(records[0]["episode_hz"]) == 2 and all(hz > 0 for hz in records[0]["episode_hz"])


@pytest.mark.parametrize(
    "settings, message",
    [
        ('[{"decoding": "jacobi-ish"}]', "setting decoding must be one of"),
        ('[{"decoding": "jacobi", "init": "psychic"}]', "setting init must be one of"),
        ('[{"decoding": "jacobi", "horizon": 0}]', "setting horizon must be a positive integer"),
        ('[{"decoding": "jacobi", "refine": "ngrams"}]', "setting refine must be one of"),
    ],
)
def test_bad_settings_are_one_clear_message(settings, message, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["eval", "--run", "so101=x", "--episodes", "1", "--out", str(tmp_path), "--settings", settings])
    assert message in str(exit_info.value) and "--settings must be a JSON list" in str(exit_info.value)


def record(setting: str, decoding: str, chunk: int, hz: float, episode_hz: list[float], same=None) -> dict:
    return {"setting": setting, "decoding": decoding, "chunk_size": chunk, "hz": hz, "episode_hz": episode_hz,
            "forward_passes_per_chunk": 20.0 if decoding == "autoregressive" else 8.0,
            "same_actions_as_ar": same}  # fmt: skip


def test_demo_ratios_pair_each_jacobi_setting_with_ar_of_its_chunking():
    records = [record("AR c5", "autoregressive", 5, 50.0, [40.0, 60.0]),
               record("AR c1", "autoregressive", 1, 10.0, [10.0, 10.0]),
               record("Jacobi c5", "jacobi", 5, 75.0, [80.0, 90.0], True),
               record("Jacobi c1", "jacobi", 1, 12.0, [11.0, 13.0], False)]  # fmt: skip
    lines = cli.demo_ratios(records)
    assert len(lines) == 2
    assert "1.50x AR (50.0 -> 75.0 Hz; per-seed median 1.75x)" in lines[0] and lines[0].endswith("yes")
    assert "1.20x AR (10.0 -> 12.0 Hz; per-seed median 1.20x)" in lines[1] and lines[1].endswith("NO")


def test_demo_prints_threads_ratios_files_and_what_healthy_looks_like(so101_checkpoint, tmp_path, monkeypatch, capsys):
    short_so101(monkeypatch)
    out = tmp_path / "demo"
    cli.main(["demo", "--policy", str(so101_checkpoint), "--episodes", "1", "--out", str(out)])
    printed = capsys.readouterr().out
    assert "torch threads: 1 (pinned" in printed
    assert printed.count("same actions as AR: yes") == 3
    assert f"wrote {out / 'sim_eval.json'}" in printed and cli.DEMO_HEALTHY in printed
    runs = json.loads((out / "sim_eval.json").read_text())["runs"]
    assert [r["setting"] for r in runs][0] == "AR c5" and len(runs) == 5
