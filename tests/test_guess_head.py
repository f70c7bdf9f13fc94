"""The learned guess head: any head (trained, untrained, deliberately wrong, absent) keeps greedy's output,
a head that knows the answer makes a block converge in one pass, and its files round-trip or fail clearly."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import ar_and_jacobi, inputs, model, same
from test_vla import trained  # noqa: F401  (a fixture)

from pdvla_generate.guess_head import CONFIG_NAME, WEIGHTS_NAME, GuessHead, GuessHeadConfig, GuessHeadError
from pdvla_generate.guesses import make_initial_guess, prefill_hidden
from pdvla_generate.vla.train_guess_head import (
    GuessTargets,
    collect_targets,
    evaluate_head,
    fit_guess_head,
    train_guess_head,
)

ARCHS = ("llama", "qwen2", "gpt2", "llava")
NEW = 12


def _answers(m, batch: dict, max_new_tokens: int = NEW) -> tuple[torch.Tensor, torch.LongTensor]:
    """The prefill's hidden state and greedy's new tokens for a batch (what a head trains on)."""
    with prefill_hidden(m, True) as caught:
        out = m.generate(**batch, max_new_tokens=max_new_tokens, do_sample=False)
    return caught.hidden, out[:, batch["input_ids"].shape[1] :]


def _head(m, kind: str = "mlp", length: int = NEW) -> GuessHead:
    hidden = m.get_output_embeddings().weight.shape[1]
    vocab = m.get_output_embeddings().weight.shape[0]
    torch.manual_seed(0)
    return GuessHead(GuessHeadConfig(hidden, length, list(range(vocab)), kind=kind, width=64, dropout=0.0)).eval()


def _memorise(head: GuessHead, hidden: torch.Tensor, tokens: torch.LongTensor, steps: int = 300) -> GuessHead:
    """Fit the head to a few known answers, so that it guesses every token of them right."""
    optimizer = torch.optim.Adam(head.parameters(), lr=1e-2)
    head.train()
    for _ in range(steps):
        loss = torch.nn.functional.cross_entropy(head(hidden).flatten(0, 1), tokens.flatten())
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
    head.eval()
    assert torch.equal(head.predict(hidden), tokens), "the head did not memorise the answers"
    return head


def _wrong(head: GuessHead, avoid: torch.LongTensor) -> GuessHead:
    """A head that guesses, at every position, a token greedy does not emit there."""
    with torch.no_grad():
        head.out.weight.zero_()
        bias = torch.zeros(head.config.length, len(head.config.token_ids))
        for position in range(head.config.length):
            taken = set(avoid[:, position].tolist())
            bias[position, next(t for t in range(bias.shape[1]) if t not in taken)] = 10.0
        head.out.bias.copy_(bias.flatten())
    return head


@pytest.mark.parametrize("arch", ARCHS)
def test_every_head_keeps_greedy_output_and_logits(arch: str) -> None:
    m = model(arch)
    batch = inputs(m, seed=3, batch_size=3, padding=True)
    hidden, answer = _answers(m, batch)
    heads = {
        "untrained": _head(m),
        "memorised": _memorise(_head(m), hidden, answer),
        "wrong": _wrong(_head(m), answer),
        "linear": _memorise(_head(m, "linear"), hidden, answer),
        "decoder": _head(m, "decoder"),
    }
    # negative control: the wrong head's guess differs from greedy everywhere, so equality below is earned
    assert (heads["wrong"].predict(hidden) != answer).all()
    for name, head in heads.items():
        for per_row in (True, False):
            ar, jac = ar_and_jacobi(m, batch, NEW, init=head, per_row=per_row, output_logits=True, horizon=NEW)
            assert same(ar, jac), (arch, name, per_row)
            for a, j in zip(ar.logits, jac.logits):
                torch.testing.assert_close(a, j, rtol=1e-4, atol=1e-4)
    # the memorised head guesses every token right: one pass verifies the whole block
    _, jac = ar_and_jacobi(m, batch, NEW, init=heads["memorised"], horizon=NEW)
    assert jac.jacobi.forward_passes == 1
    _, wrong = ar_and_jacobi(m, batch, NEW, init=heads["wrong"], horizon=NEW)
    assert wrong.jacobi.forward_passes > 1


def test_head_guesses_each_block_at_its_own_positions() -> None:
    """With several blocks, block k reads the head's guesses for its own positions (one pass per block)."""
    m = model("llama")
    batch = inputs(m, seed=5, batch_size=2, padding=True)
    hidden, answer = _answers(m, batch)
    head = _memorise(_head(m), hidden, answer)
    ar, jac = ar_and_jacobi(m, batch, NEW, init=head, horizon=4)
    assert same(ar, jac)
    blocks = -(-(NEW - 1) // 4)  # the prefill gives the first token
    assert jac.jacobi.forward_passes == blocks


def test_head_with_warm_start_overlap() -> None:
    m = model("llama")
    batch = inputs(m, seed=6)
    hidden, answer = _answers(m, batch)
    head = _wrong(_head(m), answer)
    combined = head.with_warm_start(answer[:, :6], overlap=6)  # the overlap is right, the rest wrong
    guess = combined.from_prefill(hidden)(answer[:, :1], 1, NEW)  # generated position 0 onwards
    assert torch.equal(guess[:, :6], answer[:, :6]) and (guess[:, 6:] != answer[:, 6:]).all()
    ar, jac = ar_and_jacobi(m, batch, NEW, init=combined, horizon=NEW)
    assert same(ar, jac)


def test_prefill_guess_needs_the_hidden_state() -> None:
    m = model("llama")
    with pytest.raises(ValueError, match="prefill's hidden state"):
        make_initial_guess(_head(m), vocab_size=64, pad_token_id=0)


def test_prefill_hidden_is_the_lm_head_input_and_removes_itself() -> None:
    m = model("llama")
    batch = inputs(m, seed=1)
    with prefill_hidden(m, True) as caught:
        out = m(**batch)
        m(**{**batch, "input_ids": batch["input_ids"].flip(1)})  # a second call must not overwrite the prefill's
    torch.testing.assert_close(m.get_output_embeddings()(caught.hidden), out.logits[:, -1])
    assert not m.get_output_embeddings()._forward_pre_hooks


# ------------------------------------------------------------------------------------------------ files


def test_save_load_round_trip(tmp_path: Path) -> None:
    m = model("llama")
    hidden = torch.randn(4, m.config.hidden_size)
    for kind in ("linear", "mlp", "decoder"):
        head = _head(m, kind)
        head.config.training = {"steps": 3}
        head.save(tmp_path / kind)
        loaded = GuessHead.load(tmp_path / kind)
        assert loaded.config == head.config
        assert torch.equal(loaded.predict(hidden), head.predict(hidden))
        assert not list((tmp_path / kind).glob(".*tmp*"))  # nothing half-written left behind


@pytest.mark.parametrize(
    "damage, message",
    [
        ("no_weights", "is missing"),
        ("no_config", "is missing"),
        ("bad_json", "not valid JSON"),
        ("other_weights", "sha256 differs"),
        ("not_safetensors", "not a safetensors file"),
        ("wrong_shape", "does not fit"),
        ("bad_kind", "kind must be one of"),
        ("bad_version", "format_version"),
        ("unknown_field", "unknown guess head config fields"),
    ],
)
def test_bad_head_files_raise_clear_errors(tmp_path: Path, damage: str, message: str) -> None:
    m = model("llama")
    head = _head(m)
    head.save(tmp_path)
    config_path, weights_path = tmp_path / CONFIG_NAME, tmp_path / WEIGHTS_NAME
    config = json.loads(config_path.read_text())
    if damage == "no_weights":
        weights_path.unlink()
    elif damage == "no_config":
        config_path.unlink()
    elif damage == "bad_json":
        config_path.write_text("{not json")
    elif damage == "other_weights":
        _head(m, "linear").save(tmp_path / "other")
        weights_path.write_bytes((tmp_path / "other" / WEIGHTS_NAME).read_bytes())
    elif damage == "not_safetensors":
        weights_path.write_bytes(b"garbage")
        config_path.write_text(json.dumps({k: v for k, v in config.items() if k != "weights_sha256"}))
    elif damage == "wrong_shape":
        config_path.write_text(json.dumps({**config, "width": 32, "weights_sha256": None}))
    else:
        key, value = {"bad_kind": ("kind", "lstm"), "bad_version": ("format_version", 99)}.get(damage, ("extra", 1))
        config_path.write_text(json.dumps({**config, key: value}))
    with pytest.raises(GuessHeadError, match=message):
        GuessHead.load(tmp_path)


def test_head_for_another_model_is_refused() -> None:
    head = _head(model("llama"))
    other = GuessHead(GuessHeadConfig(head.config.hidden_size * 2, NEW, [0, 1]))
    with pytest.raises(GuessHeadError, match="hidden states"):
        other.check_model(model("llama"))
    with pytest.raises(GuessHeadError, match="hidden states"):
        other(torch.randn(1, head.config.hidden_size))
    outside = GuessHead(GuessHeadConfig(head.config.hidden_size, NEW, [0, 10_000]))
    with pytest.raises(GuessHeadError, match="outside this model's vocabulary"):
        outside.check_model(model("llama"))


# ------------------------------------------------------------------------------------------------ VLA


@pytest.fixture(scope="module")
def vla(trained):  # noqa: F811  test_vla's small trained policy (imported fixture, built once for this module)
    result, data = trained
    return result.policy, data


def test_vla_head_trains_saves_loads_and_keeps_ar_actions(vla, tmp_path: Path) -> None:
    policy, data = vla
    targets = collect_targets(policy, data.samples, groups=[i // 8 for i in range(len(data))], progress=False)
    assert targets.tokens.shape[1] == policy.chunk_format.n_action_tokens + 1
    head, rows = fit_guess_head(policy, targets, tmp_path / "work", ("linear", "mlp"), steps=150, progress=False)
    assert {r["kind"] for r in rows} == {"linear", "mlp"}
    assert evaluate_head(head, targets)["token_accuracy"] > 0.5  # it learnt the model's chunks
    policy.attach_guess_head(head)
    try:
        passes = {"autoregressive": [], "random": [], "head": [], "head_warm_start": []}
        previous = None
        for s in data.samples[:6]:
            ar, stats = policy.predict_action_chunk(s.images, s.instruction, s.state, decoding="autoregressive")
            passes["autoregressive"].append(stats["forward_passes"])
            for init in ("random", "head", "head_warm_start"):
                warm = None if previous is None or init != "head_warm_start" else previous[2:]
                jac, stats = policy.predict_action_chunk(s.images, s.instruction, s.state, init=init, warm_start=warm)
                np.testing.assert_array_equal(ar, jac)
                passes[init].append(stats["forward_passes"])
            previous = ar
        print("passes per chunk:", {k: float(np.mean(v)) for k, v in passes.items()})
        assert np.mean(passes["head"]) < np.mean(passes["random"])
        policy.save_pretrained(tmp_path / "saved")
        loaded = type(policy).from_pretrained(tmp_path / "saved")
        assert loaded.guess_head is not None and loaded.guess_head.config == head.config
        s = data.samples[0]
        a, _ = loaded.predict_action_chunk(s.images, s.instruction, s.state, init="head")
        b, _ = policy.predict_action_chunk(s.images, s.instruction, s.state, decoding="autoregressive")
        np.testing.assert_array_equal(a, b)
    finally:
        policy.attach_guess_head(None)
    with pytest.raises(ValueError, match="needs a guess head"):
        policy.predict_action_chunk(s.images, s.instruction, s.state, init="head")


def test_vla_stale_head_warns_and_wrong_length_is_refused(vla) -> None:
    policy, _ = vla
    hidden = policy.model.get_output_embeddings().weight.shape[1]
    n_tokens = policy.chunk_format.n_action_tokens + 1
    stale = GuessHead(GuessHeadConfig(hidden, n_tokens, [0, 1], base_model="0" * 16))
    with pytest.warns(RuntimeWarning, match="other weights"):
        policy.attach_guess_head(stale)
    policy.attach_guess_head(None)
    with pytest.raises(GuessHeadError, match="chunk has"):
        policy.attach_guess_head(GuessHead(GuessHeadConfig(hidden, n_tokens + 1, [0, 1])))


def test_training_resumes_to_the_same_head(tmp_path: Path) -> None:
    m = model("llama")
    generator = torch.Generator().manual_seed(0)
    targets = GuessTargets(
        torch.randn(40, m.config.hidden_size, generator=generator),
        torch.randint(200, 210, (40, 5), generator=generator),
        torch.arange(40) // 4,
    )

    class Policy:  # what train_guess_head reads of a policy: its model and candidate ids
        model = m
        action_tokenizer = type("T", (), {"action_token_ids": list(range(200, 210))})()
        chunk_format = type("F", (), {"end_token_id": 210})()

    options = dict(kind="mlp", width=32, batch_size=8, progress=False, save_every=10)
    straight = train_guess_head(Policy, targets, tmp_path / "straight", 20, resume=False, **options)

    def interrupt(step: int, loss: float) -> None:
        if step == 13:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_guess_head(Policy, targets, tmp_path / "resumed", 20, callback=interrupt, **options)
    resumed = train_guess_head(Policy, targets, tmp_path / "resumed", 20, **options)
    assert resumed.start_step == 10
    for (name, a), b in zip(straight.head.state_dict().items(), resumed.head.state_dict().values()):
        torch.testing.assert_close(a, b, msg=name)
    with pytest.raises(ValueError, match="another configuration"):
        train_guess_head(Policy, targets, tmp_path / "resumed", 30, **{**options, "width": 16})


def test_head_on_the_compiled_path() -> None:
    """The static-cache path: the hook is gone before the first fixed-shape pass, and the head still lands."""
    m = model("llama")
    batch = inputs(m, seed=7, batch_size=2, padding=True)
    hidden, answer = _answers(m, batch)
    head = _memorise(_head(m), hidden, answer)
    ar, jac = ar_and_jacobi(m, batch, NEW, init=head, horizon=NEW, compile={"backend": "eager"})  # traced by dynamo
    assert same(ar, jac) and jac.jacobi.forward_passes == 1


# ------------------------------------------------------------------------------------------------ #36: head ideas


def _first_token_head(m, tokens: torch.LongTensor) -> GuessHead:
    """A head that reads the first token and guesses from it alone: it copies the first answer's row for one
    first token and the second answer's for the other (the hidden state is zeroed out of it)."""
    hidden = m.get_output_embeddings().weight.shape[1]
    vocab = m.get_output_embeddings().weight.shape[0]
    config = GuessHeadConfig(hidden, tokens.shape[1], list(range(vocab)), kind="linear", first_token=True)
    head = GuessHead(config).eval()
    with torch.no_grad():
        head.body = torch.nn.Identity()
        head.out.weight.zero_()
        head.out.bias.fill_(0.0)
        head.first.weight.zero_()
        for row in range(tokens.shape[0]):
            head.first.weight[int(tokens[row, 0]), row] = 1.0  # the first token selects hidden unit `row`
            scores = torch.full((tokens.shape[1], vocab), 0.0)
            scores[torch.arange(tokens.shape[1]), tokens[row]] = 10.0
            head.out.weight[:, row] = scores.flatten()
    return head


def test_first_token_head_reads_the_committed_first_token_and_keeps_greedy() -> None:
    m = model("llama")
    batch = inputs(m, seed=8, batch_size=2, padding=True)
    hidden, answer = _answers(m, batch)
    assert answer[0, 0] != answer[1, 0] and not torch.equal(answer[0], answer[1])  # two first tokens to tell apart
    head = _first_token_head(m, answer)
    with pytest.raises(GuessHeadError, match="first generated token"):
        head.predict(hidden)
    zero = torch.zeros_like(hidden)  # the guess comes from the first token alone
    assert torch.equal(head.predict(zero, answer[:, 0]), answer)
    assert torch.equal(head.predict(zero, answer[:, 0].flip(0)), answer.flip(0))  # negative control: it reads it
    sequence = torch.cat([batch["input_ids"], answer[:, :1]], 1)  # the prefill's token is committed
    guess = head.from_prefill(zero)(sequence, batch["input_ids"].shape[1], NEW - 1)
    assert torch.equal(guess, answer[:, 1:])  # generated positions 1.., guessed from the committed first token
    for per_row in (True, False):
        ar, jac = ar_and_jacobi(m, batch, NEW, init=head, per_row=per_row, horizon=NEW)
        assert same(ar, jac), per_row


def test_first_token_head_round_trips(tmp_path: Path) -> None:
    m = model("llama")
    batch = inputs(m, seed=8, batch_size=2, padding=True)
    hidden, answer = _answers(m, batch)
    head = _first_token_head(m, answer)
    head.body = torch.nn.LayerNorm(head.config.hidden_size)  # the saved layout is the linear kind's
    head.save(tmp_path)
    loaded = GuessHead.load(tmp_path)
    assert loaded.config.first_token
    assert torch.equal(loaded.predict(hidden, answer[:, 0]), head.predict(hidden, answer[:, 0]))


def test_ordinal_targets() -> None:
    from pdvla_generate.vla.train_guess_head import ordinal_targets

    labels = torch.tensor([[0, 5, 9, 10]])  # bins 0..9, class 10 is the end token
    plain = ordinal_targets(labels, bins=10, classes=11, sigma=0.0)
    assert torch.equal(plain, torch.nn.functional.one_hot(labels, 11).float())
    soft = ordinal_targets(labels, bins=10, classes=11, sigma=1.0)
    torch.testing.assert_close(soft.sum(-1), torch.ones(1, 4))
    assert torch.equal(soft.argmax(-1), labels)  # the right bin keeps the most mass
    assert soft[0, 1, 4] == soft[0, 1, 6] > soft[0, 1, 3] > 0 and soft[0, 1, 10] == 0  # neighbours, symmetric
    assert torch.equal(soft[0, 3], plain[0, 3])  # the end token stays one-hot


def test_ordinal_and_first_token_training(tmp_path: Path) -> None:
    """Both options train through train_guess_head; the ordinal loss puts wrong guesses nearer the right bin."""
    m = model("llama")
    generator = torch.Generator().manual_seed(0)
    bins = 40
    centre = torch.randint(5, 35, (200, 1), generator=generator)
    hidden = torch.randn(200, m.config.hidden_size, generator=generator)
    hidden[:, 0] = centre[:, 0].float() / bins  # the bin is readable from one feature, roughly
    tokens = 100 + (centre + torch.randint(-3, 4, (200, 4), generator=generator)).clamp(0, bins - 1)

    class Policy:
        model = m
        action_tokenizer = type("T", (), {"action_token_ids": list(range(100, 100 + bins))})()
        chunk_format = type("F", (), {"end_token_id": 100 + bins})()

    targets = GuessTargets(hidden, tokens, torch.arange(200) // 10)
    options = dict(kind="mlp", width=32, batch_size=32, progress=False, resume=False, dropout=0.0)
    plain = train_guess_head(Policy, targets, tmp_path / "plain", 150, **options).head
    ordinal = train_guess_head(Policy, targets, tmp_path / "ordinal", 150, ordinal=3.0, **options).head
    first = train_guess_head(Policy, targets, tmp_path / "first", 150, first_token=True, **options)
    assert first.head.config.first_token and first.train_metrics["token_accuracy"] > 0
    assert ordinal.config.training["ordinal"] == 3.0

    def distance(head: GuessHead) -> float:
        return (head.predict(hidden) - tokens).abs().float().mean().item()

    assert distance(ordinal) < distance(plain)
    with pytest.raises(ValueError, match="another configuration, loss"):  # a resumed run cannot switch its loss
        train_guess_head(Policy, targets, tmp_path / "ordinal", 200, **{**options, "resume": True})
