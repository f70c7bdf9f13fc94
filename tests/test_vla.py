"""The VLA layer: tokenizer layout, prompts, policy decoding (AR == Jacobi), persistence and training."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import transformers
from packaging.version import Version

from pdvla_generate.actions import ActionNormalizer, ActionTokenizer
from pdvla_generate.chunking import MalformedChunkError
from pdvla_generate.vla import (
    SPECIAL_TOKENS,
    VLAConfig,
    VLAPolicy,
    build_vla_tokenizer,
    discretize_state,
    to_pixel_values,
    token_ids,
    warm_start_ids,
)
from pdvla_generate.vla.train_vla import (
    TrainingCollator,
    batch_indices,
    chunk_actions,
    latest_checkpoint,
    main,
    samples_from_arrays,
    train,
)

INSTRUCTIONS = ("pick up the red block", "push the blue button")
SMALL = dict(  # small enough to train in seconds on two shared cores
    chunk_size=5,
    action_dim=4,
    state_dim=2,
    state_bins=32,
    text_layers=2,
    text_hidden_size=64,
    text_intermediate_size=128,
    text_heads=4,
    text_kv_heads=2,
    vision_layers=1,
    vision_hidden_size=32,
    vision_intermediate_size=64,
)
M, D = SMALL["chunk_size"], SMALL["action_dim"]


def synthetic(n: int, config: VLAConfig, seed: int = 0):
    """Chunks that depend on the state (dim 0), the static camera's brightness (dim 1) and the instruction."""
    rng = np.random.default_rng(seed)
    states = rng.uniform(-1, 1, (n, config.state_dim))
    bright = rng.integers(0, 2, n)
    task = rng.integers(0, 2, n)
    size = config.image_size
    images = rng.integers(0, 60, (n, config.num_images, size, size, 3), dtype=np.uint8)
    images[:, 0] += (bright * 180).astype(np.uint8)[:, None, None, None]
    t = np.arange(config.chunk_size)[None, :]
    actions = np.zeros((n, config.chunk_size, config.action_dim))
    actions[..., 0] = np.where(states[:, :1] > 0, 0.5, -0.5) + 0.05 * t
    actions[..., 1] = np.where(bright[:, None] == 1, 0.8, -0.8)
    actions[..., 2] = np.where(task[:, None] == 1, 0.3, -0.3) - 0.1 * t
    actions[..., 3] = 0.2 * t - 0.4
    return samples_from_arrays(images, [INSTRUCTIONS[k] for k in task], states, actions)


def observations(n: int, config: VLAConfig, seed: int = 1) -> list[tuple[list[np.ndarray], str, np.ndarray]]:
    data = synthetic(n, config, seed)
    return [(list(s.images), s.instruction, s.state) for s in data.samples]


@pytest.fixture(scope="module")
def random_policy() -> VLAPolicy:
    """Random weights, initialised wide enough (std 0.2) that outputs depend on the observation."""
    config = VLAConfig(**SMALL, initializer_range=0.2, seed=3)
    rng = np.random.default_rng(0)
    normalizer = ActionNormalizer.from_data(rng.uniform(-2, 1, (200, D)))
    state_normalizer = ActionNormalizer.from_data(rng.uniform(-1, 1, (200, 2)))
    return VLAPolicy.create(config, normalizer, state_normalizer, texts=INSTRUCTIONS)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory):
    config = VLAConfig(**SMALL)
    data = synthetic(64, config)
    out = tmp_path_factory.mktemp("trained")
    result = train(config, data, out, steps=80, lr=5e-3, batch_size=16, warmup_steps=5, progress=False)
    return result, data


# ------------------------------------------------------------------------------------------------ config


def test_config_json_round_trip() -> None:
    config = VLAConfig(**SMALL, zero_bin=True, camera_names=("front", "wrist"), extra={"note": "x"})
    text = json.dumps(config.to_dict())
    assert VLAConfig.from_dict(json.loads(text)) == config
    assert VLAConfig.from_json(config.to_json()) == config
    assert config.num_images == 2 and config.image_tokens_per_image == 16
    with pytest.raises(ValueError, match="unknown VLAConfig field"):
        VLAConfig.from_dict({**config.to_dict(), "chunksize": 3})
    with pytest.raises(ValueError, match="lacks the field"):
        VLAConfig(prompt_template="{instruction} Out:")
    with pytest.raises(ValueError, match="multiple of patch_size"):
        VLAConfig(image_size=30)


# ------------------------------------------------------------------------------------------------ tokenizer


def test_top_ids_are_the_action_tokens() -> None:
    tokenizer = build_vla_tokenizer(INSTRUCTIONS, state_bins=32, pad_to_multiple_of=64)
    vocab = len(tokenizer)
    assert vocab % 64 == 0
    ids = token_ids(tokenizer)
    assert [ids.pad, ids.unk, ids.bos, ids.eos, ids.image, ids.begin_action, ids.end_action] == list(range(7))
    action = ActionTokenizer(vocab)
    top = tokenizer.convert_ids_to_tokens(action.action_token_ids.tolist())
    assert all(t.startswith("<act_") for t in top) and len(set(top)) == 256
    below = tokenizer.convert_ids_to_tokens(list(range(vocab - 256)))
    assert not any(t.startswith("<act_") for t in below)
    encoded = action.encode(np.linspace(-1.2, 1.2, 1001))
    assert encoded.min() == vocab - 256 and encoded.max() == vocab - 1
    assert set(tokenizer.convert_ids_to_tokens(np.unique(encoded).tolist())) <= set(top)
    # no text, not even the spelling of an action token, tokenizes into the action block
    text_ids = tokenizer("Pick up <act_005> zebra 31 <image>", add_special_tokens=False)["input_ids"]
    assert not action.is_action_id(text_ids).any()
    assert ids.unk in text_ids and ids.image in text_ids and tokenizer.convert_tokens_to_ids("31") in text_ids


def test_prompt_layout(random_policy: VLAPolicy) -> None:
    processor, config = random_policy.processor, random_policy.config
    state = np.array([0.999, -1.0])
    text = processor.prompt_text("Pick up the red block", state)
    assert text.startswith("In: what action should the robot take to Pick up the red block ? State: ")
    assert text.count(SPECIAL_TOKENS["image"]) == 2 * 16
    ids = processor.prompt_ids("Pick up the red block", state)
    assert ids[0] == processor.ids.bos and ids[-1] == processor.ids.begin_action
    image_positions = np.flatnonzero(np.array(ids) == processor.ids.image)
    assert len(image_positions) == config.num_images * config.image_tokens_per_image
    assert np.all(np.diff(image_positions) == 1)  # one contiguous run per camera, cameras back to back
    assert ids.count(processor.ids.unk) == 0
    expected = discretize_state(random_policy.state_normalizer.normalize(state), config.state_bins)
    assert f"State: {expected[0]} {expected[1]} ;" in text
    assert discretize_state([-1.0, -0.999, 0.0, 0.999, 1.0, 7.0], 32).tolist() == [0, 0, 16, 31, 31, 31]
    with pytest.raises(ValueError, match="2 values"):
        processor.prompt_ids("push", [0.1])


def test_image_tokens_match_the_vision_tower(random_policy: VLAPolicy) -> None:
    (images, text, state) = observations(1, random_policy.config)[0]
    batch = random_policy.processor([images], [text], [state])
    model = random_policy.model
    with torch.no_grad():
        model(**{k: v for k, v in batch.items() if k != "prompt_lengths"})
        keep = torch.ones(batch["input_ids"].shape[1], dtype=torch.bool)
        keep[torch.nonzero(batch["input_ids"][0] == random_policy.ids.image)[0]] = False  # one placeholder short
        with pytest.raises((ValueError, RuntimeError)):
            model(input_ids=batch["input_ids"][:, keep], pixel_values=batch["pixel_values"])


def test_pixel_values_from_numpy_and_tensors(random_policy: VLAPolicy) -> None:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    from_uint8 = to_pixel_values(image, 32, (0.5,) * 3, (0.5,) * 3)
    from_tensor = to_pixel_values(torch.from_numpy(image).permute(2, 0, 1).float() / 255, 32, (0.5,) * 3, (0.5,) * 3)
    torch.testing.assert_close(from_uint8, from_tensor)
    assert from_uint8.shape == (3, 32, 32) and from_uint8.min() >= -1 and from_uint8.max() <= 1
    assert to_pixel_values(rng.random((50, 40, 3)), 32, (0.5,) * 3, (0.5,) * 3).shape == (3, 32, 32)
    processor = random_policy.processor
    by_name = processor.pixel_values({"gripper": image[::-1], "static": image})
    torch.testing.assert_close(by_name, processor.pixel_values([image, image[::-1]]))
    torch.testing.assert_close(by_name, processor.pixel_values(np.stack([image, image[::-1]])))
    with pytest.raises(ValueError, match="expected 2 image"):
        processor.pixel_values([image])


def test_batch_is_left_padded(random_policy: VLAPolicy) -> None:
    obs = observations(2, random_policy.config)
    batch = random_policy.processor([o[0] for o in obs], ["push", "pick up the red block now"], [o[2] for o in obs])
    lengths = batch["prompt_lengths"].tolist()
    assert lengths[0] < lengths[1] and batch["input_ids"].shape[1] == lengths[1]
    assert batch["attention_mask"][0].tolist() == [0] * (lengths[1] - lengths[0]) + [1] * lengths[0]
    assert (batch["input_ids"][:, -1] == random_policy.ids.begin_action).all()
    assert batch["pixel_values"].shape == (4, 3, 32, 32)


# ------------------------------------------------------------------------------------------------ decoding


@pytest.mark.parametrize("horizon", [D, 16, M * D + 1])
def test_random_weights_ar_equals_jacobi(random_policy: VLAPolicy, horizon: int) -> None:
    outputs = []
    for images, text, state in observations(3, random_policy.config):
        ar, ar_stats = random_policy.predict_action_chunk(
            images, text, state, decoding="autoregressive", constrained=True
        )
        jac, jac_stats = random_policy.predict_action_chunk(images, text, state, horizon=horizon, constrained=True)
        np.testing.assert_array_equal(ar, jac)
        np.testing.assert_array_equal(ar_stats["token_ids"], jac_stats["token_ids"])
        assert ar.shape == (M, D) and np.isfinite(ar).all()
        assert ar_stats["forward_passes"] == M * D and jac_stats["forward_passes"] == sum(jac_stats["iterations"])
        assert jac_stats["forward_passes"] <= M * D
        timed = jac_stats["prefill_time_s"] + jac_stats["decode_time_s"] + jac_stats["detokenize_time_s"]
        assert jac_stats["tokens_per_s"] == pytest.approx(jac_stats["new_tokens"] / timed)
        batch = random_policy.processor([images], [text], [state])  # the raw, unconstrained tokens agree too
        raw_ar, _ = random_policy.generate_tokens(batch, decoding="autoregressive")
        raw_jac, _ = random_policy.generate_tokens(batch, decoding="jacobi", horizon=horizon, seed=5)
        assert torch.equal(raw_ar, raw_jac)
        outputs.append(ar_stats["token_ids"].tolist())
    assert len({json.dumps(o) for o in outputs}) > 1, "outputs ignore the observation: the test would prove little"


def test_warm_start_and_inits_keep_the_output(random_policy: VLAPolicy) -> None:
    images, text, state = observations(1, random_policy.config)[0]
    reference, _ = random_policy.predict_action_chunk(images, text, state, decoding="autoregressive", constrained=True)
    for options in ({"init": "pad"}, {"init": "repeat"}, {"warm_start": reference[2:]}, {"warm_start": reference}):
        actions, _ = random_policy.predict_action_chunk(images, text, state, constrained=True, **options)
        np.testing.assert_array_equal(actions, reference)
    guess = warm_start_ids(np.arange(6).reshape(1, 2, 3), chunk_size=3, end_token_id=9)
    assert guess.tolist() == [[0, 1, 2, 3, 4, 5, 3, 4, 5, 9]]


def test_qwen3_5_backbone_decodes_exactly_and_round_trips(tmp_path: Path) -> None:
    """The hybrid language model (gated delta-net linear attention + full attention): Jacobi equals AR, a warm
    start equal to the answer commits the whole chunk in one pass (its recurrent state rolled back to the
    committed tokens), and the backbone survives save/load. Before 5.27 it is refused with the reason."""
    import warnings

    config = VLAConfig(**SMALL, initializer_range=0.2, seed=3, text_backbone="qwen3_5")
    rng = np.random.default_rng(0)
    if Version(transformers.__version__) < Version("5.27"):
        with pytest.raises(ValueError, match="text_backbone='qwen3_5' needs transformers >= 5.27"):
            VLAPolicy.create(config, ActionNormalizer.from_data(rng.uniform(-2, 1, (200, D))), texts=INSTRUCTIONS)
        return
    policy = VLAPolicy.create(config, ActionNormalizer.from_data(rng.uniform(-2, 1, (200, D))),
                              ActionNormalizer.from_data(rng.uniform(-1, 1, (200, 2))), texts=INSTRUCTIONS)  # fmt: skip
    assert type(policy.model.model.language_model).__name__ == "Qwen3_5TextModel"
    policy.save_pretrained(tmp_path / "policy")
    loaded = VLAPolicy.from_pretrained(tmp_path / "policy")
    assert loaded.config.text_backbone == "qwen3_5"
    outputs = []
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*falling back to its reference", category=UserWarning)
        for images, text, state in observations(3, config):
            ar, ar_stats = policy.predict_action_chunk(images, text, state, decoding="autoregressive", constrained=True)
            for options in ({"horizon": 4}, {}, {"warm_start": ar}):
                jac, stats = loaded.predict_action_chunk(images, text, state, constrained=True, **options)
                np.testing.assert_array_equal(ar_stats["token_ids"], stats["token_ids"])
            assert stats["forward_passes"] == 1  # the warm start: every token at once
            outputs.append(ar_stats["token_ids"].tolist())
    assert len({json.dumps(o) for o in outputs}) > 1, "outputs ignore the observation: the test would prove little"


def test_unknown_text_backbone_is_refused() -> None:
    with pytest.raises(ValueError, match="text_backbone must be one of"):
        VLAConfig(**SMALL, text_backbone="mamba")


class _ForceToken:
    """A forward hook on the LM head that makes ``token`` win everywhere: a model that emits a bad chunk."""

    def __init__(self, model: torch.nn.Module, token: int) -> None:
        self.handle = model.get_output_embeddings().register_forward_hook(self.hook)
        self.token = token

    def hook(self, module: torch.nn.Module, args: tuple, output: torch.Tensor) -> torch.Tensor:
        output = output.clone()
        output[..., self.token] += 1e4
        return output

    def __enter__(self) -> _ForceToken:
        return self

    def __exit__(self, *exc: object) -> None:
        self.handle.remove()


@pytest.mark.parametrize("decoding", ["autoregressive", "jacobi"])
@pytest.mark.parametrize("token", ["end_action", "eos"])
def test_malformed_output_raises_or_falls_back(random_policy: VLAPolicy, decoding: str, token: str) -> None:
    obs = observations(2, random_policy.config)
    images, texts, states = [o[0] for o in obs], [o[1] for o in obs], np.stack([o[2] for o in obs])
    reason = {"end_action": "wrong_length", "eos": "missing_end"}[token]
    with _ForceToken(random_policy.model, getattr(random_policy.ids, token)):
        with pytest.raises(MalformedChunkError) as error:
            random_policy.predict_action_chunks(images, texts, states, decoding=decoding)
        assert error.value.reason == reason and "row 0" in str(error.value)
        actions, stats = random_policy.predict_action_chunks(
            images, texts, states, decoding=decoding, on_malformed="constrained"
        )
    assert stats["fallback_rows"] == [0, 1] and np.isfinite(actions).all() and actions.shape == (2, M, D)
    assert random_policy.action_tokenizer.is_action_id(stats["fallback_token_ids"][:, : M * D]).all()


def test_decode_tokens_never_returns_a_wrong_action(random_policy: VLAPolicy) -> None:
    ids = random_policy.ids
    good = random_policy.chunk_labels(np.zeros((M, D)))
    rows = [good, good[:-2].tolist() + [ids.end_action, ids.pad], good[:-1].tolist() + [ids.image]]
    bad_body = good.copy()
    bad_body[3] = ids.bos
    actions, valid, errors = random_policy.decode_tokens(np.stack([np.asarray(r) for r in rows + [bad_body]]))
    assert valid.tolist() == [True, False, False, False]
    assert np.isfinite(actions[0]).all() and np.isnan(actions[1:3]).all()
    assert np.isnan(actions[3, 0, 3]) and errors[0] is None and "non-action" in errors[3]
    assert "wrong length" in errors[1] and "missing end" in errors[2]


def test_zero_bin_decodes_raw_zero_exactly() -> None:
    normalizer = ActionNormalizer({"q01": [-0.5, 0.1, -1.0, -2.0], "q99": [1.5, 1.0, 1.0, 2.0]})
    config = VLAConfig(**SMALL, zero_bin=True)
    policy = VLAPolicy.create(config, normalizer, ActionNormalizer.from_data(np.eye(2)), texts=INSTRUCTIONS)
    ids = policy.chunk_labels(np.zeros((M, D)))
    actions, valid, _ = policy.decode_tokens(ids[None])
    assert valid.all()
    assert (actions[0, :, [0, 2, 3]] == 0.0).all()  # 0 lies inside the range: snapped exactly
    np.testing.assert_allclose(
        actions[0, :, 1], 0.1 + 0.5 * 0.9 / 255
    )  # 0 is below q01: clipped to the edge bin, not snapped
    plain = VLAPolicy.create(config.replace(zero_bin=False), normalizer, policy.state_normalizer, texts=INSTRUCTIONS)
    assert (plain.decode_tokens(ids[None])[0][0, :, 0] != 0.0).all()
    short = np.concatenate([ids[None, :9], [[policy.ids.end_action]]], axis=1)  # stopped early: malformed
    actions, valid, errors = policy.decode_tokens(short)
    assert not valid[0] and np.isnan(actions[0]).all() and "end token" in errors[0]


# ------------------------------------------------------------------------------------------------ persistence


def test_ordinal_embeddings_make_neighbouring_bins_alike() -> None:
    def rows(ordinal: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        policy = VLAPolicy.create(VLAConfig(**SMALL, ordinal_embeddings=ordinal), ActionNormalizer.from_data(
            np.random.default_rng(0).uniform(-1, 1, (50, D))), texts=INSTRUCTIONS)  # fmt: skip
        ids = policy.ids
        first_number = max(ids.pad, ids.unk, ids.bos, ids.eos, ids.image, ids.begin_action, ids.end_action) + 1
        assert policy.tokenizer.convert_ids_to_tokens([first_number, first_number + 1]) == ["0", "1"]
        embed = policy.model.get_input_embeddings().weight.detach()
        head = policy.model.get_output_embeddings().weight.detach()
        first_action = policy.action_tokenizer.first_action_id
        return embed[first_number : first_number + 256], embed[first_action:], head[first_action:]

    def similarity(table: torch.Tensor, gap: int) -> float:
        return torch.nn.functional.cosine_similarity(table[:-gap], table[gap:]).mean().item()

    for table in rows(True):
        assert similarity(table, 1) > 0.8 > 0.2 > abs(similarity(table, 64))
        assert table.std().item() == pytest.approx(0.02, rel=0.1)
    for table in rows(False):  # the control: plain random rows are unrelated
        assert abs(similarity(table, 1)) < 0.2


def test_save_load_round_trip(random_policy: VLAPolicy, tmp_path: Path) -> None:
    folder = tmp_path / "policy"
    random_policy.save_pretrained(folder)
    random_policy.save_pretrained(folder)  # overwriting an existing policy is atomic too
    assert {"model.safetensors", "vla_config.json", "action_normalizer.json", "state_normalizer.json"} <= {
        p.name for p in folder.iterdir()
    }
    assert [p.name for p in tmp_path.iterdir()] == ["policy"]  # no temp folders left behind
    loaded = VLAPolicy.from_pretrained(folder)
    assert loaded.config == random_policy.config
    assert loaded.tokenizer.get_vocab() == random_policy.tokenizer.get_vocab()
    assert loaded.normalizer.to_dict() == random_policy.normalizer.to_dict()
    assert loaded.state_normalizer.to_dict() == random_policy.state_normalizer.to_dict()
    for images, text, state in observations(2, random_policy.config):
        for decoding in ("autoregressive", "jacobi"):
            a, sa = random_policy.predict_action_chunk(images, text, state, decoding=decoding, constrained=True)
            b, sb = loaded.predict_action_chunk(images, text, state, decoding=decoding, constrained=True)
            np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(sa["token_ids"], sb["token_ids"])


def test_weights_that_do_not_load_are_refused(random_policy: VLAPolicy, tmp_path: Path) -> None:
    """A checkpoint whose weight names do not match (another release's layout) would leave random weights."""
    from safetensors.torch import load_file, save_file

    folder = tmp_path / "policy"
    random_policy.save_pretrained(folder)
    weights = load_file(folder / "model.safetensors")
    renamed = {k.replace("language_model.", "lm.", 1): v for k, v in weights.items()}
    save_file(renamed, folder / "model.safetensors", metadata={"format": "pt"})
    with pytest.raises(ValueError, match="weights of the policy did not load from model.safetensors"):
        VLAPolicy.from_pretrained(folder)


def test_failed_save_keeps_the_old_policy(random_policy: VLAPolicy, tmp_path: Path, monkeypatch) -> None:
    folder = tmp_path / "policy"
    random_policy.save_pretrained(folder)
    before = (folder / "model.safetensors").read_bytes()

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(random_policy.normalizer, "save", broken)
    with pytest.raises(OSError, match="disk full"):
        random_policy.save_pretrained(folder)
    assert (folder / "model.safetensors").read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["policy"]


# ------------------------------------------------------------------------------------------------ training


def test_collator_labels_only_the_chunk(random_policy: VLAPolicy) -> None:
    data = synthetic(3, random_policy.config)
    data.samples[1].instruction = "push"  # a shorter prompt: right padding in training
    batch = TrainingCollator(random_policy)(data.samples)
    labels, ids = batch["labels"], batch["input_ids"]
    assert ((labels != -100).sum(dim=1) == M * D + 1).all()
    kept = labels[labels != -100].view(3, M * D + 1)
    assert random_policy.action_tokenizer.is_action_id(kept[:, :-1].numpy()).all()
    assert (kept[:, -1] == random_policy.ids.end_action).all()
    assert ids[1, -1] == random_policy.ids.pad and batch["attention_mask"][1, -1] == 0
    begin = (ids == random_policy.ids.begin_action).int().argmax(dim=1)
    assert (labels[torch.arange(3), begin] == -100).all() and (labels[torch.arange(3), begin + 1] != -100).all()


def test_collator_state_noise_moves_only_the_chosen_state_dims(random_policy: VLAPolicy) -> None:
    """Noise reaches the state tokens of the noisy dims only; the action labels stay the clean ones."""
    data = synthetic(4, random_policy.config)
    state_dim = len(data.samples[0].state)
    clean = TrainingCollator(random_policy)(data.samples)
    silent = TrainingCollator(random_policy, state_noise=np.zeros(state_dim))(data.samples)
    assert all(torch.equal(clean[k], silent[k]) for k in clean)
    std = np.zeros(state_dim)
    std[0] = 0.5
    noisy = TrainingCollator(random_policy, state_noise=std, seed=1)(data.samples)
    assert torch.equal(noisy["labels"], clean["labels"])
    changed = (noisy["input_ids"] != clean["input_ids"]).sum(dim=1)
    assert (changed <= 1).all() and changed.sum() >= 3  # the first state token of (almost) every row
    again = TrainingCollator(random_policy, state_noise=std, seed=1)(data.samples)
    assert torch.equal(again["input_ids"], noisy["input_ids"])  # seeded
    global_rng = TrainingCollator(random_policy, state_noise=std, seed=None)  # torch's global generator
    torch.manual_seed(3)
    first = global_rng(data.samples)["input_ids"]
    assert not torch.equal(global_rng(data.samples)["input_ids"], first) and global_rng.state_dict() == {}
    torch.manual_seed(3)
    assert torch.equal(global_rng(data.samples)["input_ids"], first)
    with pytest.raises(ValueError, match="must be >= 0"):
        TrainingCollator(random_policy, state_noise=-0.1)
    with pytest.raises(ValueError, match="state_noise has shape"):
        TrainingCollator(random_policy, state_noise=np.ones(state_dim + 1))(data.samples)


def test_data_helpers() -> None:
    trajectory = np.arange(8.0).reshape(4, 2)
    chunks = chunk_actions(trajectory, 3)
    assert chunks.shape == (4, 3, 2) and chunks[0].tolist() == [[0, 1], [2, 3], [4, 5]]
    assert chunks[3].tolist() == [[6, 7]] * 3
    first_epoch = batch_indices(0, 10, 5, seed=0) + batch_indices(1, 10, 5, seed=0)
    assert sorted(first_epoch) == list(range(10)) and batch_indices(1, 10, 5, 0) == batch_indices(1, 10, 5, 0)
    assert batch_indices(2, 10, 5, seed=0) != batch_indices(0, 10, 5, seed=0)


def test_training_learns_and_jacobi_stays_exact(trained) -> None:
    result, data = trained
    first, last = float(np.mean(result.losses[:3])), float(np.mean(result.losses[-5:]))
    print(f"\ntraining: {result.steps} steps in {result.time_s:.1f} s, loss {first:.3f} -> {last:.3f}")
    assert last < 0.2 * first and result.accuracies[-1] > 0.8
    policy, passes = result.policy, {"autoregressive": [], "jacobi": [], f"jacobi horizon {D}": []}
    options = {"on_malformed": "constrained"}  # a rare malformed chunk is then compared under the grammar
    for s in data.samples[:8]:
        ar, ar_stats = policy.predict_action_chunk(
            s.images, s.instruction, s.state, decoding="autoregressive", **options
        )
        passes["autoregressive"].append(ar_stats["forward_passes"])
        for name, horizon in (("jacobi", None), (f"jacobi horizon {D}", D)):
            jac, jac_stats = policy.predict_action_chunk(s.images, s.instruction, s.state, horizon=horizon, **options)
            np.testing.assert_array_equal(ar, jac)
            np.testing.assert_array_equal(ar_stats["token_ids"], jac_stats["token_ids"])
            passes[name].append(jac_stats["forward_passes"])
    print("forward passes per chunk after the prefill:", {k: float(np.mean(v)) for k, v in passes.items()})
    predicted = [policy.predict_action_chunk(s.images, s.instruction, s.state, **options)[0] for s in data.samples[:8]]
    errors = np.abs(np.stack(predicted) - data.actions()[:8])
    assert np.median(errors) < 0.05  # it learned the chunks, not just the format
    assert (result.final_dir / "model.safetensors").exists() and latest_checkpoint(result.final_dir.parent)


@pytest.mark.parametrize("decoding", ["autoregressive", "jacobi"])
def test_batched_equals_per_sample(trained, decoding: str) -> None:
    result, data = trained
    policy = result.policy
    samples = [data[i] for i in range(4)]
    texts = [s.instruction for s in samples]
    texts[1] = "push"  # different prompt lengths: the batch is left padded
    states = np.stack([s.state for s in samples])
    batched, stats = policy.predict_action_chunks(
        [s.images for s in samples], texts, states, decoding=decoding, on_malformed="constrained"
    )
    assert stats["batch_size"] == 4
    for i, s in enumerate(samples):
        single, _ = policy.predict_action_chunk(
            s.images, texts[i], s.state, decoding=decoding, on_malformed="constrained"
        )
        np.testing.assert_array_equal(batched[i], single)


def _weights(policy: VLAPolicy) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in policy.model.state_dict().items()}


@pytest.mark.parametrize("state_noise", [None, 0.3])
def test_resume_after_interruption_gives_identical_weights(tmp_path: Path, state_noise: float | None) -> None:
    """With state noise too: the noise generator is checkpointed, so a resumed run draws the same noise."""
    config = VLAConfig(**SMALL)
    data = synthetic(12, config, seed=4)
    options = dict(lr=3e-3, batch_size=4, warmup_steps=2, progress=False, save_every=3, state_noise=state_noise)
    straight = train(config, data, tmp_path / "straight", steps=6, **options)

    class Interrupted(Exception):
        pass

    def stop_at_3(step: int, logs: dict) -> None:
        if step == 3:
            raise Interrupted

    with pytest.raises(Interrupted):
        train(config, data, tmp_path / "resumed", steps=6, callback=stop_at_3, **options)
    assert latest_checkpoint(tmp_path / "resumed").name == "step_00000003"
    (tmp_path / "resumed" / "checkpoints" / ".tmp-step_00000006").mkdir()  # a save cut short: ignored
    resumed = train(config, data, tmp_path / "resumed", steps=6, **options)
    assert resumed.start_step == 3 and resumed.steps == 6
    assert resumed.losses == straight.losses
    a, b = _weights(straight.policy), _weights(resumed.policy)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    fresh = train(config, data, tmp_path / "resumed", steps=6, resume=False, **options)
    assert fresh.start_step == 0 and fresh.losses == straight.losses


def test_main_trains_from_an_npz(tmp_path: Path) -> None:
    config = VLAConfig(**SMALL)
    data = synthetic(4, config)
    arrays = {
        "images": np.stack([np.stack(s.images) for s in data.samples]),
        "instructions": np.array(data.instructions()),
        "states": data.states(),
        "actions": data.actions(),
    }
    np.savez(tmp_path / "data.npz", **arrays)
    (tmp_path / "config.json").write_text(config.to_json())
    assert main([str(tmp_path / "data.npz"), str(tmp_path / "out"), "--steps", "2", "--batch-size", "2",
                 "--config", str(tmp_path / "config.json")]) == 0  # fmt: skip
    policy = VLAPolicy.from_pretrained(tmp_path / "out" / "final")
    assert policy.config.chunk_size == M and policy.config.state_dim == 2


@pytest.mark.parametrize("constrained", [False, True])
def test_batch_row_by_row_and_auto_equal_ar(trained, constrained: bool) -> None:
    """A trained policy commits several tokens per pass, at a different pace per row: every batch decoder is AR."""
    result, data = trained
    policy = result.policy
    samples = [data[i] for i in range(6)]
    texts = [s.instruction for s in samples]
    texts[2] = "push"  # left padding
    args = ([s.images for s in samples], texts, np.stack([s.state for s in samples]))
    batch = policy.processor(*args)
    ar, _ = policy.generate_tokens(batch, decoding="autoregressive", constrained=constrained)
    passes = {}
    for options in ({}, {"per_row": False}, {"horizon": "auto"}, {"horizon": D}):
        ids, stats = policy.generate_tokens(batch, constrained=constrained, **options)
        assert torch.equal(ids, ar), options
        assert stats["per_row"] == options.get("per_row", True), options
        passes[str(options)] = stats["forward_passes"]
    assert passes["{}"] < ar.shape[1] - 1, "the trained policy must commit several tokens in some pass"


def test_an_acceptance_rule_reaches_the_fixed_point_loop(random_policy: VLAPolicy) -> None:
    """The rule is applied on the first decode (under the action grammar) of every pass: a spy that keeps the
    outputs as they are sees each pass and leaves the chunk AR's; ``acceptance_rule`` builds the real rules."""
    calls = []

    def spy(guesses: torch.LongTensor, outputs: torch.LongTensor) -> torch.LongTensor:
        calls.append(guesses.shape)
        return outputs

    images, text, state = observations(1, random_policy.config)[0]
    reference, _ = random_policy.predict_action_chunk(images, text, state, decoding="autoregressive", constrained=True)
    spied, stats = random_policy.predict_action_chunk(images, text, state, acceptance=spy)
    assert calls and len(calls) <= stats["forward_passes"] and stats["approximate"] and stats["constrained"]
    np.testing.assert_array_equal(spied, reference)
    assert random_policy.acceptance_rule() is None and random_policy.acceptance_rule(early_exit=2).changes == 2
    assert random_policy.acceptance_rule(3).tolerance == 3
