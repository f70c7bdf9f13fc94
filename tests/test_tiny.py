"""Checks that the tiny models are fit for exactness tests: small, sharp, position- and image-sensitive."""

from __future__ import annotations

import contextlib
import logging
import math
import warnings
from collections.abc import Iterator

import pytest
import torch
from transformers.utils import logging as hf_logging

from pdvla_generate.tiny import (
    ARCHITECTURES,
    EOS_TOKEN_ID,
    MULTIMODAL_ARCHITECTURES,
    PAD_TOKEN_ID,
    build_tiny_model,
    constant_logits_model,
    image_token_id,
    num_image_tokens,
    tiny_inputs,
)

TEXT_ARCHITECTURES = tuple(a for a in ARCHITECTURES if a not in MULTIMODAL_ARCHITECTURES)
_CACHE: dict[tuple, torch.nn.Module] = {}


def tiny(arch: str, **kwargs) -> torch.nn.Module:
    """Models are cheap but not free on 2 cores: build each configuration once per session."""
    key = (arch, tuple(sorted(kwargs.items(), key=lambda kv: kv[0])))
    if key not in _CACHE:
        _CACHE[key] = build_tiny_model(arch, **kwargs)
    return _CACHE[key]


@contextlib.contextmanager
def captured_messages() -> Iterator[list[str]]:
    """Collect transformers log records and Python warnings.

    transformers' logger does not propagate to pytest's caplog; ``warning_once`` messages only show up the
    first time in a process, so these checks are best-effort.
    """
    messages: list[str] = []

    class _Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            messages.append(record.getMessage())

    handler = _Collect(level=logging.WARNING)
    root = hf_logging.get_logger("transformers")
    root.addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            yield messages
        messages.extend(str(w.message) for w in caught)
    finally:
        root.removeHandler(handler)


def greedy_without_cache(model, input_ids, position_ids, steps: int) -> torch.Tensor:
    """Reference greedy loop with explicit position ids (full recompute, no KV cache)."""
    ids, pos = input_ids, position_ids
    new = []
    with torch.no_grad():
        for _ in range(steps):
            nxt = model(input_ids=ids, position_ids=pos).logits[:, -1].argmax(-1, keepdim=True)
            new.append(nxt)
            ids = torch.cat([ids, nxt], dim=1)
            pos = torch.cat([pos, torch.full_like(nxt, ids.shape[1] - 1)], dim=1)
    return torch.cat(new, dim=1)


def attention_entropy(model, inputs: dict, skip: int = 8) -> float:
    """Mean attention entropy (nats) over layers, heads and queries after the first ``skip``."""
    with torch.no_grad():
        attentions = model(**inputs, output_attentions=True).attentions
    ents = [-(a * a.clamp_min(1e-30).log()).sum(-1)[:, :, skip:].mean() for a in attentions]
    return torch.stack(ents).mean().item()


# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_builds_small_and_generates_without_warnings(arch: str) -> None:
    model = tiny(arch)
    assert not model.training
    text = model.config.get_text_config()
    # GPT2Config maps these generic names onto n_embd / n_layer / n_head.
    assert (text.hidden_size, text.num_hidden_layers, text.num_attention_heads) == (64, 2, 4)
    if arch != "gpt2":
        assert text.num_key_value_heads == 2
        assert text.intermediate_size == 128
        assert text.max_position_embeddings >= 512
    else:
        assert text.n_positions >= 512
    assert sum(p.numel() for p in model.parameters()) < 300_000
    gen = model.generation_config
    assert gen.pad_token_id == PAD_TOKEN_ID and gen.eos_token_id == EOS_TOKEN_ID
    assert 0 <= gen.eos_token_id < text.vocab_size

    inputs = tiny_inputs(model, batch_size=3, prompt_len=8, padding=True)
    with captured_messages() as messages:
        out = model.generate(**inputs, max_new_tokens=20, do_sample=False)
        if arch in TEXT_ARCHITECTURES:  # no attention mask: must not warn either (pad != eos)
            model.generate(tiny_inputs(model)["input_ids"], max_new_tokens=3, do_sample=False)
    bad = [m for m in messages if "pad" in m.lower() or "attention mask" in m.lower() or "token_type" in m]
    assert not bad, bad
    assert out.shape == (3, inputs["input_ids"].shape[1] + 20)


@pytest.mark.parametrize("arch", ["gpt2", "llama", "llava"])
def test_no_warnings_when_a_row_finishes_early(arch: str) -> None:
    """After EOS generate() feeds pad tokens; transformers 5.27 GPT-2 warned here when config had a pad id."""
    model = tiny(arch)
    for seed in range(100, 110):
        inputs = tiny_inputs(model, batch_size=16, prompt_len=8, seed=seed)
        with captured_messages() as messages:
            out = model.generate(**inputs, max_new_tokens=30, do_sample=False)
        new = out[:, inputs["input_ids"].shape[1] :]
        if (new[:, :-1] == EOS_TOKEN_ID).any():
            bad = [m for m in messages if "pad" in m.lower() or "attention" in m.lower()]
            assert not bad, bad
            return
    pytest.fail("no prompt hit EOS; pick other seeds")


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_inputs_layout(arch: str) -> None:
    model = tiny(arch)
    inputs = tiny_inputs(model, batch_size=3, prompt_len=8, padding=True)
    ids, mask = inputs["input_ids"], inputs["attention_mask"]
    lengths = mask.sum(1).tolist()
    assert len(set(lengths)) > 1 and lengths[0] == ids.shape[1]
    assert (ids[mask == 0] == PAD_TOKEN_ID).all()
    # left padding: once a row starts it never stops
    assert (mask.diff(dim=1) >= 0).all()
    if arch in MULTIMODAL_ARCHITECTURES:
        n = num_image_tokens(model)
        assert ((ids == image_token_id(model)).sum(1) == n).all()
        assert "pixel_values" in inputs
        if arch == "paligemma":
            assert inputs["token_type_ids"].shape == ids.shape
    else:
        assert set(inputs) == {"input_ids", "attention_mask"}
    unpadded = tiny_inputs(model, batch_size=2, prompt_len=5)
    assert unpadded["attention_mask"].all()


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_padded_batch_matches_single_rows(arch: str) -> None:
    """Left padding is real padding: each row generates what it generates on its own."""
    model = tiny(arch)
    inputs = tiny_inputs(model, batch_size=3, prompt_len=8, padding=True, seed=3)
    batched = model.generate(**inputs, max_new_tokens=8, do_sample=False)[:, inputs["input_ids"].shape[1] :]
    for row in range(3):
        keep = inputs["attention_mask"][row].bool()
        single = {
            k: v[row : row + 1][:, keep] if k in ("input_ids", "attention_mask", "token_type_ids") else v[row : row + 1]
            for k, v in inputs.items()
        }
        alone = model.generate(**single, max_new_tokens=8, do_sample=False)[0, int(keep.sum()) :]
        assert torch.equal(alone, batched[row, : alone.numel()])
        assert (batched[row, alone.numel() :] == PAD_TOKEN_ID).all()  # finished early on EOS


@pytest.mark.parametrize("arch", ["llama", "gpt2", "gemma", "llava", "paligemma", "idefics3"])
def test_sharp_attention_has_low_entropy(arch: str) -> None:
    # measured on 4.57 / 5.5 / 5.27: 2.6-3.7 nats at sharpness 1 (= uniform over the visible prefix),
    # 0.24-0.35 nats at sharpness 8
    ents = {}
    for s in (1.0, 8.0):
        model = tiny(arch, sharpness=s, attn_implementation="eager")
        ents[s] = attention_entropy(model, tiny_inputs(model, batch_size=4, prompt_len=24, seed=1))
    assert ents[8.0] < 0.25 * ents[1.0], ents
    assert ents[8.0] < 0.6, ents


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_sharp_logits_are_peaked_and_finite(arch: str) -> None:
    for dtype in (torch.float32, torch.float64):
        model = tiny(arch, dtype=dtype)
        inputs = tiny_inputs(model, batch_size=2, prompt_len=16)
        if "pixel_values" in inputs:
            assert inputs["pixel_values"].dtype == dtype
        with torch.no_grad():
            logits = model(**inputs).logits
        assert logits.dtype == dtype and torch.isfinite(logits).all()
        assert logits.abs().max() < 100
        top1 = logits[:, -16:].softmax(-1).amax(-1).mean().item()
        assert top1 > 0.2, top1  # measured ~0.4; uniform would be 1/512


def test_float64_greedy_matches_float32() -> None:
    """Peaked logits leave enough margin that precision does not flip greedy tokens."""
    for arch in ("llama", "llava"):
        outs = []
        for dtype in (torch.float32, torch.float64):
            model = tiny(arch, dtype=dtype)
            outs.append(model.generate(**tiny_inputs(model, batch_size=4, seed=5), max_new_tokens=12, do_sample=False))
        assert torch.equal(outs[0], outs[1]), arch


@pytest.mark.parametrize("arch", TEXT_ARCHITECTURES)
def test_greedy_continuation_depends_on_positions(arch: str) -> None:
    """Shuffling the prompt's position ids changes the continuation for most prompts at sharpness 8.

    At the default init (sharpness 1) the same shuffle leaves almost every continuation unchanged
    (RoPE models: 0-2 of 16), i.e. a decoder with broken positions would pass the exactness test.
    """
    batch, length, steps = 16, 12, 8
    changed = {}
    for s in (1.0, 8.0):
        model = tiny(arch, sharpness=s)
        ids = tiny_inputs(model, batch_size=batch, prompt_len=length, seed=7)["input_ids"]
        pos = torch.arange(length).expand(batch, -1)
        ref = greedy_without_cache(model, ids, pos, steps)
        generated = model.generate(ids, attention_mask=torch.ones_like(ids), max_new_tokens=steps, do_sample=False)
        stop = (ref == EOS_TOKEN_ID).cumsum(1) > 0  # generate pads after EOS; compare up to it
        assert torch.equal(generated[:, length:][~stop], ref[~stop])  # the reference loop is right
        gen = torch.Generator().manual_seed(0)
        shuffled = torch.stack([torch.randperm(length, generator=gen) for _ in range(batch)])
        out = greedy_without_cache(model, ids, shuffled, steps)
        changed[s] = (out != ref).any(1).float().mean().item()
    assert changed[8.0] >= 0.75, changed
    if arch != "gpt2":  # absolute positions dominate GPT-2 even at the default init
        assert changed[1.0] <= 0.5, changed


@pytest.mark.parametrize("arch", MULTIMODAL_ARCHITECTURES)
def test_multimodal_next_token_depends_on_positions(arch: str) -> None:
    model = tiny(arch)
    inputs = tiny_inputs(model, batch_size=4, prompt_len=16, seed=1)
    length = inputs["input_ids"].shape[1]
    offset = 1 if arch == "paligemma" else 0  # PaliGemma's position ids are 1-based
    gen = torch.Generator().manual_seed(0)
    shuffled = torch.stack([torch.randperm(length, generator=gen) for _ in range(4)]) + offset
    with torch.no_grad():
        ref = model(**inputs).logits[:, -16:].argmax(-1)
        out = model(**inputs, position_ids=shuffled).logits[:, -16:].argmax(-1)
    assert (out != ref).float().mean() > 0.6  # measured ~0.92-0.95


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_greedy_output_is_not_degenerate(arch: str) -> None:
    model = tiny(arch)
    inputs = tiny_inputs(model, batch_size=4, prompt_len=8, seed=2)
    out = model.generate(**inputs, max_new_tokens=30, do_sample=False)[:, inputs["input_ids"].shape[1] :]
    distinct = [len(set(row.tolist()) - {PAD_TOKEN_ID}) for row in out]
    assert min(distinct) >= 8 and sum(distinct) / len(distinct) >= 15, distinct
    if arch in MULTIMODAL_ARCHITECTURES:  # the image token's LM-head row is zeroed
        assert (out != image_token_id(model)).all()


@pytest.mark.parametrize("arch", MULTIMODAL_ARCHITECTURES)
def test_output_depends_on_the_image(arch: str) -> None:
    model = tiny(arch)
    inputs = tiny_inputs(model, batch_size=3, seed=0)
    other = dict(inputs, pixel_values=tiny_inputs(model, batch_size=3, seed=1)["pixel_values"])
    a = model.generate(**inputs, max_new_tokens=10, do_sample=False)
    b = model.generate(**other, max_new_tokens=10, do_sample=False)
    assert (a != b).any(1).all()


def test_mistral_sliding_window_is_active() -> None:
    mistral, llama = tiny("mistral"), tiny("llama")
    assert mistral.config.sliding_window == 16
    assert tiny("mistral", sliding_window=8).config.sliding_window == 8
    # Same seed -> same weights; only the window differs, so outputs agree until the window bites.
    inputs = tiny_inputs(mistral, batch_size=2, prompt_len=8)
    a = mistral.generate(**inputs, max_new_tokens=24, do_sample=False)
    b = llama.generate(**inputs, max_new_tokens=24, do_sample=False)
    assert torch.equal(a[:, :16], b[:, :16])
    assert not torch.equal(a, b)


def test_qwen2_sliding_window_option() -> None:
    model = tiny("qwen2", sliding_window=8)
    full = tiny("qwen2")
    inputs = tiny_inputs(model, batch_size=2, prompt_len=4)
    a = model.generate(**inputs, max_new_tokens=20, do_sample=False)
    b = full.generate(**inputs, max_new_tokens=20, do_sample=False)
    assert torch.equal(a[:, :8], b[:, :8]) and not torch.equal(a, b)


@pytest.mark.parametrize("arch", ["llama", "gpt2", "gemma", "llava"])
def test_constant_logits_model(arch: str) -> None:
    model = constant_logits_model(arch, token_id=42)
    with torch.no_grad():
        a = model(**tiny_inputs(model, batch_size=2, seed=0)).logits
        b = model(**tiny_inputs(model, batch_size=2, seed=1)).logits
    assert torch.equal(a, b)
    assert torch.equal(a[0, 0], a[1, -1])
    inputs = tiny_inputs(model, batch_size=2, padding=True)
    out = model.generate(**inputs, max_new_tokens=10, do_sample=False)[:, inputs["input_ids"].shape[1] :]
    assert (out == 42).all()


def test_seed_sharpness_and_dtype_control_the_weights() -> None:
    a, b, c = tiny("llama"), build_tiny_model("llama", seed=0), build_tiny_model("llama", seed=1)
    wa, wb, wc = (m.model.layers[0].self_attn.q_proj.weight for m in (a, b, c))
    assert torch.equal(wa, wb) and not torch.equal(wa, wc)
    default = tiny("llama", sharpness=1.0).model.layers[0].self_attn.q_proj.weight
    assert math.isclose(default.std().item(), 0.02, rel_tol=0.1)
    assert torch.allclose(wa, default * 8.0**1.5)
    f64 = tiny("llama", dtype=torch.float64)
    assert all(p.dtype == torch.float64 for p in f64.parameters())
    assert torch.equal(f64.model.layers[0].self_attn.q_proj.weight, wa.double())


def test_unknown_architecture_is_rejected() -> None:
    with pytest.raises(ValueError):
        build_tiny_model("bert")
