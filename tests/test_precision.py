"""``precision.float32_logits``: the LM head in float32 for both decoders; the bf16 benchmark's small parts."""

from __future__ import annotations

import pytest
import torch
from helpers import inputs, same
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM

from pdvla_generate import enable
from pdvla_generate.bench.precision import Arm, first_difference, parse_arm
from pdvla_generate.bench.tables import wilson_interval
from pdvla_generate.precision import Float32Linear, float32_logits, has_float32_logits
from pdvla_generate.tiny import build_tiny_model

TOKENS = {"do_sample": False, "return_dict_in_generate": True, "max_new_tokens": 24}


def test_a_bf16_tie_is_broken_by_the_float32_head():
    """Two logits 2^-10 apart round to the same bf16 value (its spacing near 1 is 2^-7): the plain head ties them
    and argmax takes the lower id (the negative control); the float32 head keeps them apart."""
    head = nn.Linear(2, 2, bias=False).to(torch.bfloat16)
    with torch.no_grad():
        head.weight.copy_(torch.tensor([[1.0, 0.0], [1.0, 2.0**-10]]))
    x = torch.ones(1, 2, dtype=torch.bfloat16)
    head.requires_grad_(False)
    plain = head(x)
    assert plain[0, 0] == plain[0, 1] and int(plain.argmax()) == 0
    head.__class__ = Float32Linear
    wide = head(x)
    assert wide.dtype == torch.float32 and int(wide.argmax()) == 1
    assert float(wide[0, 1] - wide[0, 0]) == pytest.approx(2.0**-10)


def test_the_switch_keeps_weights_names_and_tying():
    config = LlamaConfig(vocab_size=64, hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                         num_attention_heads=2, tie_word_embeddings=True)  # fmt: skip
    m = LlamaForCausalLM(config).to(torch.bfloat16).eval()
    keys, head = list(m.state_dict()), m.get_output_embeddings()
    assert head.weight is m.get_input_embeddings().weight
    ids = torch.tensor([[1, 5, 9, 17]])
    assert m(input_ids=ids).logits.dtype == torch.bfloat16
    assert float32_logits(m) is m and float32_logits(m) is m  # idempotent
    assert has_float32_logits(m) and m(input_ids=ids).logits.dtype == torch.float32
    assert list(m.state_dict()) == keys and m.get_output_embeddings() is head
    assert head.weight is m.get_input_embeddings().weight
    float32_logits(m, False)
    assert type(head) is nn.Linear and not has_float32_logits(m)
    assert m(input_ids=ids).logits.dtype == torch.bfloat16


@pytest.mark.parametrize("arch", ["llama", "qwen2"])
def test_both_decoders_read_the_float32_head(arch):
    """With the head in float32 on a float32 model, Jacobi (eager, and traced by Dynamo on the static path) still
    returns AR's tokens, and AR's tokens are those of the plain head: the switch changes no result in float32."""
    m = enable(build_tiny_model(arch))
    kwargs = inputs(m, batch_size=2, padding=True)
    plain = m.generate(**kwargs, **TOKENS)
    float32_logits(m)
    try:
        ar = m.generate(**kwargs, **TOKENS)
        assert same(plain, ar)
        for options in ({}, {"compile": {"backend": "eager"}}):
            jac = m.generate(**kwargs, **TOKENS, decoding="jacobi", horizon=8, **options)
            assert same(ar, jac), options
    finally:
        float32_logits(m, False)
        torch._dynamo.reset()


def test_a_head_that_is_not_a_linear_is_refused():
    m = build_tiny_model("llama")
    m.set_output_embeddings(nn.Sequential(nn.Linear(8, 8)))
    with pytest.raises(ValueError, match="nn.Linear"):
        float32_logits(m)


def test_wilson_interval():
    low, high = wilson_interval(25, 50)
    assert (round(low, 3), round(high, 3)) == (0.366, 0.634)
    assert wilson_interval(0, 50)[0] == 0.0 and 0.06 < wilson_interval(0, 50)[1] < 0.08
    assert wilson_interval(50, 50)[1] == 1.0 and wilson_interval(0, 0) == (0.0, 1.0)


def test_arms_parse_and_name_their_reference():
    arm = parse_arm("bf16-jacobi-f32head-compiled")
    assert arm == Arm("bf16", "jacobi", True, True) and arm.name == "bf16-jacobi-f32head-compiled"
    assert arm.reference == Arm("bf16", "autoregressive", True, True)
    assert parse_arm("bf16-ar").reference == Arm("fp32", "autoregressive")
    assert parse_arm("fp32-ar").reference is None
    with pytest.raises(Exception, match="fp32|bf16"):
        parse_arm("fp16-ar")


def test_first_difference_finds_a_flipped_chunk():
    chunk = [[5, 9, 9, 2]]
    assert first_difference(chunk, [[5, 9, 9, 2]]) is None
    assert first_difference(chunk, [[5, 9, 8, 2]]) == 2
    assert first_difference(chunk, [[5, 9, 9]]) == 3  # a chunk cut short by an early end token
