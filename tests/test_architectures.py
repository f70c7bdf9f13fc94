"""Families beyond attention-only decoders: exact Jacobi, or a clear refusal / fallback; never a crash or a
silent mismatch.

- State-space and hybrid models (Mamba, Mamba2, FalconMamba, Jamba; Qwen3-Next and Qwen3.5, linear
  (gated delta-net) and full attention mixed): exact at horizons > 1 on transformers
  >= 5.27, whose caches record per-token recurrent states that a crop restores; refused with the reason on
  older releases, whose state-space caches cannot take a guess back.
- The hybrids Bamba, GraniteMoeHybrid, Zamba2 and KimiLinear (Mamba2 or delta-rule layers beside attention):
  the same. Zamba's Mamba layers record no per-token states: one token per pass with a warning.
- Multi-head latent attention (DeepSeek V2, V3; keys and values of different widths): exact on every release,
  jointly and row by row with the holes squeezed out of the cache.
- Encoder-decoder models (T5, BART): exact over the decoder.
- RWKV (an RNN state outside any cache): refused, saying what is missing (not "use use_cache=True").
- RecurrentGemma (state inside its modules) and Whisper (generate post-processes into segments): refused.
Tokens and raw logits are both compared: a wrong state can hide behind unchanged argmaxes.
"""

from __future__ import annotations

import warnings

import pytest
import torch
import transformers
from packaging.version import Version

import pdvla_generate as pg

RECORDS_RECURRENT_STATES = hasattr(
    getattr(transformers.cache_utils, "LinearAttentionLayer", None), "activate_past_recording"
)
NEW_TOKENS = 12
# a state-space layer beside an attention one, as layer_types names them (5.27 renamed "mamba" and "attention")
HYBRID_LAYERS = ["linear_attention", "full_attention"] if RECORDS_RECURRENT_STATES else ["mamba", "attention"]
TEXT = dict(vocab_size=96, hidden_size=32, num_hidden_layers=2)
HEADS = dict(num_attention_heads=2, num_key_value_heads=2, intermediate_size=64, pad_token_id=0, bos_token_id=1,
             eos_token_id=2)  # fmt: skip

SPECS = {
    "mamba": ("MambaConfig", "MambaForCausalLM", dict(TEXT, state_size=8)),
    "mamba2": ("Mamba2Config", "Mamba2ForCausalLM",
               dict(TEXT, state_size=8, num_heads=4, head_dim=16, n_groups=1, expand=2, chunk_size=8)),
    "falcon_mamba": ("FalconMambaConfig", "FalconMambaForCausalLM", dict(TEXT, state_size=8)),
    "jamba": ("JambaConfig", "JambaForCausalLM",
              dict(TEXT, num_attention_heads=2, num_key_value_heads=1, intermediate_size=64, mamba_d_state=8,
                   attn_layer_period=2, attn_layer_offset=1, expert_layer_period=2, expert_layer_offset=1,
                   num_experts=2, use_mamba_kernels=False)),
    "qwen3_next": ("Qwen3NextConfig", "Qwen3NextForCausalLM",
                   dict(TEXT, num_hidden_layers=4, num_attention_heads=2, num_key_value_heads=1, head_dim=16,
                        intermediate_size=64, moe_intermediate_size=32, num_experts=2, num_experts_per_tok=1,
                        shared_expert_intermediate_size=32, linear_num_value_heads=2, linear_num_key_heads=1,
                        linear_key_head_dim=8, linear_value_head_dim=8, linear_conv_kernel_dim=4,
                        full_attention_interval=2)),
    "qwen3_5": ("Qwen3_5TextConfig", "Qwen3_5ForCausalLM",
                dict(TEXT, num_hidden_layers=4, num_attention_heads=2, num_key_value_heads=1, head_dim=16,
                     intermediate_size=64, linear_num_value_heads=2, linear_num_key_heads=1, linear_key_head_dim=8,
                     linear_value_head_dim=8, linear_conv_kernel_dim=4, full_attention_interval=2)),
    "bamba": ("BambaConfig", "BambaForCausalLM",
              dict(TEXT, **HEADS, attn_layer_indices=[1], mamba_n_heads=4, mamba_d_head=16, mamba_d_state=8,
                   mamba_chunk_size=8)),
    "granitemoehybrid": ("GraniteMoeHybridConfig", "GraniteMoeHybridForCausalLM",
                         dict(TEXT, **HEADS, layer_types=HYBRID_LAYERS, mamba_n_heads=4,
                              mamba_d_head=16, mamba_d_state=8, mamba_chunk_size=8)),
    "zamba2": ("Zamba2Config", "Zamba2ForCausalLM",
               dict(TEXT, **HEADS, num_hidden_layers=4, hybrid_layer_ids=[1, 3], n_mamba_heads=4, mamba_headdim=16,
                    layers_block_type=[HYBRID_LAYERS[0], "hybrid"] * 2, mamba_d_state=8,
                    use_mamba_kernels=False)),
    "kimi_linear": ("KimiLinearConfig", "KimiLinearForCausalLM",
                    dict(TEXT, **HEADS, layer_types=["linear_attention", "full_attention"], kv_lora_rank=16,
                         qk_rope_head_dim=8, qk_nope_head_dim=8, v_head_dim=16, linear_head_dim=16, linear_num_heads=2,
                         num_experts=2, num_experts_per_token=1, moe_intermediate_size=16)),
    "zamba": ("ZambaConfig", "ZambaForCausalLM",
              dict(TEXT, **HEADS, num_hidden_layers=6, attn_layer_period=2, attn_layer_offset=1, n_mamba_heads=2,
                   mamba_d_state=8, use_mamba_kernels=False)),
    # latent attention: keys 16 wide (nope + rope), values 24, so a cache copy that takes one width for both fails
    "deepseek_v2": ("DeepseekV2Config", "DeepseekV2ForCausalLM",
                    dict(TEXT, **HEADS, kv_lora_rank=16, q_lora_rank=16, qk_rope_head_dim=8, qk_nope_head_dim=8,
                         v_head_dim=24, n_routed_experts=4, n_shared_experts=1, num_experts_per_tok=2,
                         moe_intermediate_size=16, first_k_dense_replace=1, topk_method="greedy")),
    "deepseek_v3": ("DeepseekV3Config", "DeepseekV3ForCausalLM",
                    dict(TEXT, **HEADS, kv_lora_rank=16, q_lora_rank=16, qk_rope_head_dim=8, qk_nope_head_dim=8,
                         v_head_dim=24, n_routed_experts=4, num_experts_per_tok=2, moe_intermediate_size=16,
                         first_k_dense_replace=1, n_group=1, topk_group=1)),
    "t5": ("T5Config", "T5ForConditionalGeneration",
           dict(vocab_size=96, d_model=32, d_kv=8, d_ff=64, num_layers=2, num_heads=2, decoder_start_token_id=0)),
    "bart": ("BartConfig", "BartForConditionalGeneration",
             dict(vocab_size=96, d_model=32, encoder_layers=1, decoder_layers=2, encoder_attention_heads=2,
                  decoder_attention_heads=2, encoder_ffn_dim=64, decoder_ffn_dim=64)),
    "rwkv": ("RwkvConfig", "RwkvForCausalLM", dict(TEXT, attention_hidden_size=32, intermediate_size=64)),
    "recurrent_gemma": ("RecurrentGemmaConfig", "RecurrentGemmaForCausalLM",
                        dict(TEXT, num_hidden_layers=3, num_attention_heads=2, num_key_value_heads=1,
                             intermediate_size=64, lru_width=32, attention_window_size=16,
                             block_types=["recurrent", "recurrent", "attention"])),
}  # fmt: skip
STATE_SPACE = ("mamba", "mamba2", "falcon_mamba", "jamba", "bamba", "granitemoehybrid", "zamba2", "kimi_linear",
               "qwen3_next", "qwen3_5")  # fmt: skip
ENCODER_DECODER = ("t5", "bart")
LATENT_ATTENTION = ("deepseek_v2", "deepseek_v3")  # latent attention: keys and values of other widths in the cache


def build(name: str, sharpness: float = 4.0) -> torch.nn.Module:
    """A tiny random model of the family, its weight matrices scaled up so a stale state changes the output."""
    config_class, model_class, kwargs = SPECS[name]
    if not hasattr(transformers, model_class):
        pytest.skip(f"transformers {transformers.__version__} has no {model_class}")
    torch.manual_seed(0)
    model = getattr(transformers, model_class)(getattr(transformers, config_class)(**kwargs)).eval()
    return pg.enable(sharpen(model, sharpness))


def sharpen(model: torch.nn.Module, factor: float = 4.0) -> torch.nn.Module:
    """Weight matrices scaled up: attention stops being near uniform, so a wrong position or state shows."""
    with torch.no_grad():
        for parameter in model.parameters():
            if parameter.dim() > 1:
                parameter.mul_(factor)
    return model


def prompts(model, count: int = 3) -> list[torch.LongTensor]:
    generator = torch.Generator().manual_seed(1)
    return [torch.randint(3, model.config.vocab_size, (1, 6), generator=generator) for _ in range(count)]


def decode(model, input_ids: torch.LongTensor, **jacobi) -> transformers.utils.ModelOutput:
    kwargs = dict(input_ids=input_ids, max_new_tokens=NEW_TOKENS, do_sample=False, min_new_tokens=NEW_TOKENS,
                  return_dict_in_generate=True, output_logits=True)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # kernels falling back to their reference code
        return model.generate(**kwargs, **jacobi)


def assert_same(ar, jac) -> None:
    assert torch.equal(ar.sequences, jac.sequences)
    for a, j in zip(ar.logits, jac.logits, strict=True):
        torch.testing.assert_close(j, a, rtol=1e-4, atol=1e-4)


def assert_falls_back(model, ids: torch.LongTensor, reason: str, horizon: int = NEW_TOKENS, **inputs):
    """One token per pass with a RuntimeWarning that gives ``reason``, and greedy's tokens and logits."""
    with pytest.warns(RuntimeWarning, match=reason):
        jac = decode(model, ids, **inputs, decoding="jacobi", horizon=horizon)
    assert_same(decode(model, ids, **inputs), jac)
    assert jac.jacobi.fell_back_to_autoregressive and set(jac.jacobi.accepted_per_iteration) == {1}
    return jac


@pytest.fixture(scope="module", params=STATE_SPACE + ENCODER_DECODER + LATENT_ATTENTION)
def exact_family(request):
    if request.param in STATE_SPACE and not RECORDS_RECURRENT_STATES:
        pytest.skip("this release cannot roll recurrent states back (see the fallback test)")
    return request.param, build(request.param)


@pytest.mark.parametrize("horizon", [1, 4, NEW_TOKENS])
def test_exact_tokens_and_logits(exact_family, horizon):
    _, model = exact_family
    for ids in prompts(model):
        assert_same(decode(model, ids), decode(model, ids, decoding="jacobi", horizon=horizon, seed=0))


def test_exact_when_passes_commit_several_tokens(exact_family):
    """A warm start equal to greedy except every third position: passes commit several tokens, and the
    recurrent state must come back to the last committed one each time."""
    name, model = exact_family
    committed_several = False
    for ids in prompts(model):
        ar = decode(model, ids)
        new = ar.sequences[:, -NEW_TOKENS:].clone()
        new[:, 2::3] = (new[:, 2::3] + 1) % model.config.vocab_size
        jac = decode(model, ids, decoding="jacobi", horizon=NEW_TOKENS, init=new)
        assert_same(ar, jac)
        committed_several |= max(jac.jacobi.accepted_per_iteration) > 1
    assert committed_several, f"{name}: no pass committed more than one token"


@pytest.mark.skipif(not RECORDS_RECURRENT_STATES, reason="needs recorded recurrent states (5.27)")
@pytest.mark.parametrize("name", ["bamba", "qwen3_5"])
def test_a_rollback_that_keeps_the_advanced_recurrent_state_differs(monkeypatch, name):
    """Negative control: a crop that restores the lengths and conv windows but leaves the recurrent state where
    the rejected guesses took it changes Jacobi's logits (the exactness tests can see a stale state)."""
    model = build(name)
    mixin = transformers.cache_utils.LinearAttentionCacheLayerMixin
    crop = mixin.crop

    def crop_keeping_the_state(self, tokens_to_remove):
        advanced = {i: s.clone() if torch.is_tensor(s) else s for i, s in self.recurrent_states.items()}
        crop(self, tokens_to_remove)
        self.recurrent_states = advanced

    monkeypatch.setattr(mixin, "crop", crop_keeping_the_state)
    differs = False
    for ids in prompts(model):
        ar = decode(model, ids)
        guess = ar.sequences[:, -NEW_TOKENS:].clone()
        guess[:, 2::3] = (guess[:, 2::3] + 1) % model.config.vocab_size
        try:
            assert_same(ar, decode(model, ids, decoding="jacobi", horizon=NEW_TOKENS, init=guess))
        except AssertionError:
            differs = True
    assert differs


@pytest.mark.parametrize("name", ENCODER_DECODER)
def test_encoder_decoder_padded_batch(name):
    """A padded batch: the encoder's attention_mask stays the prompt's (it once grew with every pass: a crash)."""
    model = build(name)
    ids = torch.cat(prompts(model), dim=0)
    mask = torch.ones_like(ids)
    mask[1, :2] = mask[2, :4] = 0
    ar = decode(model, ids, attention_mask=mask)
    for horizon in (4, NEW_TOKENS):
        jac = decode(model, ids, attention_mask=mask, decoding="jacobi", horizon=horizon, seed=0)
        assert_same(ar, jac)
        assert not jac.jacobi.per_row


@pytest.mark.skipif(RECORDS_RECURRENT_STATES, reason="this release records recurrent states (exact above)")
@pytest.mark.parametrize("name", STATE_SPACE)
def test_state_space_without_recorded_states_falls_back_or_is_refused(name):
    """Before 5.27 a state-space layer cannot take a guess back: one token per pass with a warning (hybrids
    whose cache holds the layer), or a refusal naming the release (models with their own state cache)."""
    model = build(name)
    ids = prompts(model, 1)[0]
    try:
        ar = decode(model, ids)
    except (ValueError, RuntimeError) as err:
        pytest.skip(f"this release's own greedy generate fails on the tiny {name}: {err}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            jac = decode(model, ids, decoding="jacobi", horizon=4)
        except ValueError as err:
            assert "cannot take back rejected guesses on this transformers release" in str(err)
            return
    fallbacks = [w for w in caught if w.category is RuntimeWarning and "one token per pass" in str(w.message)]
    assert fallbacks and jac.jacobi.fell_back_to_autoregressive
    assert_same(ar, jac)


def test_zamba_decodes_one_token_per_pass_where_it_records_no_per_token_states():
    """Zamba's Mamba layers give the cache only a window's last state: a rejected guess cannot be taken back,
    so it decodes one token per pass (exact) with the reason; 4.57 refuses its own cache class."""
    model = build("zamba")
    ids = prompts(model, 1)[0]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            jac = decode(model, ids, decoding="jacobi", horizon=NEW_TOKENS)
        except ValueError as err:  # 4.57: its own cache class, refused before any pass
            assert not RECORDS_RECURRENT_STATES and "cannot take back rejected guesses" in str(err)
            return
    reason = "ZambaForCausalLM: its Mamba layers hand the cache only the last"
    assert any(w.category is RuntimeWarning and reason in str(w.message) for w in caught)
    assert_same(decode(model, ids), jac)
    assert jac.jacobi.fell_back_to_autoregressive


@pytest.mark.skipif(not RECORDS_RECURRENT_STATES, reason="the multi-token path needs recorded states (5.27)")
def test_zamba_without_its_fallback_cannot_roll_back(monkeypatch):
    """Without the entry, the first multi-token pass cannot restore the state: a clear error, not a crash."""
    from pdvla_generate import support

    monkeypatch.delitem(support.FALLBACK, "zamba")
    model = build("zamba")
    with pytest.raises(pg.CacheRollbackError, match="hand the cache only a window's last state"):
        decode(model, prompts(model, 1)[0], decoding="jacobi", horizon=4)


def prophetnet() -> torch.nn.Module:
    config = transformers.ProphetNetConfig(vocab_size=96, hidden_size=32, encoder_ffn_dim=64, decoder_ffn_dim=64,
                                           num_encoder_layers=2, num_decoder_layers=2, num_encoder_attention_heads=2,
                                           num_decoder_attention_heads=2, ngram=2,
                                           decoder_start_token_id=0)  # fmt: skip
    torch.manual_seed(0)
    return pg.enable(transformers.ProphetNetForConditionalGeneration(config).eval())


def test_prophetnet_decodes_one_token_per_pass_with_a_warning():
    """ProphetNet's cached forward asserts a one-token decoder window: one token per pass, exact."""
    model = prophetnet()
    ids = prompts(model, 1)[0]
    assert_falls_back(model, ids, "ProphetNetForConditionalGeneration: its cached forward accepts one")


def test_prophetnet_without_its_fallback_is_refused_not_crashed(monkeypatch):
    """Without the entry its own assertion in a multi-token pass becomes the package's clear error."""
    from pdvla_generate import support

    monkeypatch.delitem(support.FALLBACK, "prophetnet")
    model = prophetnet()
    with pytest.raises(support.UnsupportedModelError, match="4-token pass of ProphetNetForConditionalGeneration"):
        decode(model, prompts(model, 1)[0], decoding="jacobi", horizon=4)


def test_rwkv_refusal_says_what_is_missing():
    model = build("rwkv")
    with pytest.raises(ValueError, match="needs a KV cache it can roll back") as err:
        decode(model, prompts(model, 1)[0], decoding="jacobi", horizon=4)
    assert "RwkvForCausalLM" in str(err.value) and "use_cache=True" not in str(err.value)


def test_use_cache_false_still_gets_the_use_cache_advice():
    model = build("mamba")
    with pytest.raises(ValueError, match="call generate with use_cache=True"):
        decode(model, prompts(model, 1)[0], decoding="jacobi", horizon=4, use_cache=False)


@pytest.mark.parametrize("horizon", [1, 4])
def test_recurrent_gemma_is_refused(horizon):
    model = build("recurrent_gemma")
    with pytest.raises(ValueError, match="RecurrentGemmaForCausalLM.*inside its modules"):
        decode(model, prompts(model, 1)[0], decoding="jacobi", horizon=horizon)


def test_fallback_family_decodes_one_token_per_pass_with_a_warning(monkeypatch):
    """The fallback path (Idefics v1's entry), exercised on a model of another family marked the same way."""
    from pdvla_generate import support

    model = build("t5")
    monkeypatch.setitem(support.FALLBACK, "t5", "a test reason")
    ids = prompts(model, 1)[0]
    assert_falls_back(model, ids, "T5ForConditionalGeneration: a test reason")


@pytest.mark.skipif(Version(transformers.__version__) < Version("4.57"), reason="custom_generate route")
def test_whisper_is_refused_before_decoding():
    config = transformers.WhisperConfig(vocab_size=96, d_model=32, encoder_layers=1, decoder_layers=1,
                                        encoder_attention_heads=2, decoder_attention_heads=2, encoder_ffn_dim=64,
                                        decoder_ffn_dim=64, num_mel_bins=16, max_source_positions=16,
                                        max_target_positions=32, decoder_start_token_id=1, pad_token_id=0,
                                        eos_token_id=2, bos_token_id=1)  # fmt: skip
    model = pg.enable(transformers.WhisperForConditionalGeneration(config).eval())
    features = torch.randn(1, 16, 32)
    with pytest.raises(ValueError, match="WhisperForConditionalGeneration.*segments"):
        model.generate(input_features=features, max_new_tokens=4, decoding="jacobi", horizon=4)


def test_idefics_falls_back_to_one_token_per_pass_with_a_warning():
    vision = dict(
        embed_dim=32, image_size=16, patch_size=8, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64
    )
    perceiver = dict(resampler_n_latents=4, resampler_depth=1, resampler_n_heads=2, resampler_head_dim=8)
    sizes = dict(vocab_size=96, additional_vocab_size=2, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                 num_attention_heads=2, cross_layer_interval=1, use_resampler=False)  # fmt: skip
    config = transformers.IdeficsConfig(**sizes, vision_config=vision, perceiver_config=perceiver)
    torch.manual_seed(0)
    model = pg.enable(transformers.IdeficsForVisionText2Text(config).eval())
    ids = prompts(model, 1)[0]
    image = dict(pixel_values=torch.randn(1, 1, 3, 16, 16), image_attention_mask=torch.ones(1, 6, 1, dtype=torch.long))
    assert_falls_back(model, ids, "IdeficsForVisionText2Text: its gated cross-attention", **image)


def bert(is_decoder: bool) -> torch.nn.Module:
    config = transformers.BertConfig(vocab_size=96, hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                                     intermediate_size=64, is_decoder=is_decoder)  # fmt: skip
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return pg.enable(transformers.BertLMHeadModel(config).eval())


def test_bidirectional_model_falls_back_to_one_token_per_pass():
    """A BERT-style *ForCausalLM built without is_decoder=True attends both ways: a window of guesses would
    leak backwards, so the causality probe sends it to one token per pass (exact)."""
    model = bert(is_decoder=False)
    ids = prompts(model, 1)[0]
    assert_falls_back(model, ids, "attention is not causal")


def test_bidirectional_model_without_the_probe_differs(monkeypatch):
    """Negative control: with the probe forced to say "causal", Jacobi gives other logits than greedy."""
    from pdvla_generate import support

    model = bert(is_decoder=False)
    monkeypatch.setattr(support, "is_causal", lambda m: True)
    ids = prompts(model, 1)[0]
    ar, jac = decode(model, ids), decode(model, ids, decoding="jacobi", horizon=NEW_TOKENS)
    with pytest.raises(AssertionError):
        assert_same(ar, jac)


def test_the_same_model_as_a_decoder_is_decoded_in_parallel():
    model = bert(is_decoder=True)
    ids = prompts(model, 1)[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        jac = decode(model, ids, decoding="jacobi", horizon=NEW_TOKENS)
    assert_same(decode(model, ids), jac)
    assert not jac.jacobi.fell_back_to_autoregressive


def xlm() -> torch.nn.Module:
    config = transformers.XLMConfig(vocab_size=96, emb_dim=32, n_layers=2, n_heads=2, causal=True)
    torch.manual_seed(0)
    return pg.enable(transformers.XLMWithLMHeadModel(config).eval())


def test_xlm_falls_back_to_one_token_per_pass():
    """XLM (causal) computes a multi-token window on a warm cache differently from one-token steps: without
    its FALLBACK entry Jacobi returns other tokens (the negative control below)."""
    model = xlm()
    ids = prompts(model, 1)[0]
    assert_falls_back(model, ids, "XLMWithLMHeadModel: its cached forward", horizon=4)


def test_xlm_without_its_fallback_differs(monkeypatch):
    from pdvla_generate import support

    monkeypatch.delitem(support.FALLBACK, "xlm")
    model = xlm()
    ids = prompts(model, 1)[0]
    with pytest.raises(AssertionError):
        assert_same(decode(model, ids), decode(model, ids, decoding="jacobi", horizon=4))


def git_model() -> torch.nn.Module:
    vision = dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, image_size=16,
                  patch_size=8)  # fmt: skip
    config = transformers.GitConfig(vocab_size=96, hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                                    intermediate_size=64, vision_config=vision)  # fmt: skip
    torch.manual_seed(0)
    model = transformers.GitForCausalLM(config).eval()
    sharpen(model)
    return pg.enable(model)


GIT_WINDOWS_WORK = Version(transformers.__version__) >= Version("5.27")


def test_git_is_exact_in_parallel_or_falls_back_where_its_windows_are_wrong():
    """GIT's multi-token cached forward is wrong before 5.27 (found by the architecture sweep on 5.5.4)."""
    model = git_model()
    ar = decode(model, prompts(model, 1)[0])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        jac = decode(model, prompts(model, 1)[0], decoding="jacobi", horizon=4)
    assert_same(ar, jac)
    fell_back = any("builds the mask" in str(w.message) for w in caught)
    assert fell_back is (not GIT_WINDOWS_WORK) is jac.jacobi.fell_back_to_autoregressive


@pytest.mark.skipif(
    not Version("5.5") <= Version(transformers.__version__) < Version("5.27"), reason="measured on 5.5.x"
)
def test_git_without_the_fallback_differs(monkeypatch):
    """Negative control: multi-token windows on this release give another answer than greedy decoding."""
    from pdvla_generate import support

    monkeypatch.setattr(support, "FALLBACK_BEFORE", {})
    model = git_model()
    outcomes = [
        torch.equal(decode(model, ids).sequences, decode(model, ids, decoding="jacobi", horizon=4).sequences)
        for ids in prompts(model, 3)
    ]
    assert not all(outcomes)


def test_a_model_that_keeps_no_cache_is_still_exact():
    """OpenAI GPT ignores the cache (generate re-reads the sequence): nothing to roll back, AR's output."""
    torch.manual_seed(0)
    config = transformers.OpenAIGPTConfig(vocab_size=96, n_embd=32, n_layer=2, n_head=2, n_positions=64)
    model = pg.enable(transformers.OpenAIGPTLMHeadModel(config).eval())
    for ids in prompts(model, 2):
        assert_same(decode(model, ids), decode(model, ids, decoding="jacobi", horizon=4))


def _padded_rows_run(model):
    """AR and Jacobi (tokens only) on a left-padded batch of three whose guesses make rows accept differently."""
    ids = torch.cat(prompts(model), dim=0)
    mask = torch.ones_like(ids)
    mask[1, :2] = mask[2, :4] = 0
    kwargs = dict(input_ids=ids, attention_mask=mask, max_new_tokens=NEW_TOKENS, do_sample=False,
                  min_new_tokens=NEW_TOKENS, return_dict_in_generate=True)  # fmt: skip
    ar = model.generate(**kwargs)
    guesses = ar.sequences[:, -NEW_TOKENS:].clone()
    for row, cell in enumerate((2, 5, 3)):
        guesses[row, cell] = (guesses[row, cell] + 1) % model.config.vocab_size
    return ar, model.generate(**kwargs, decoding="jacobi", horizon=NEW_TOKENS, init=guesses)


@pytest.mark.skipif(not GIT_WINDOWS_WORK, reason="GIT's windows are exact from 5.27 on (it falls back before)")
def test_git_decodes_a_batch_jointly_and_row_by_row_would_differ(monkeypatch):
    """GIT builds its image-prefix mask its own way: holes in the cache change its output (the --rows sweep)."""
    from pdvla_generate import rows

    model = git_model()
    ar, jac = _padded_rows_run(model)
    assert torch.equal(ar.sequences, jac.sequences) and not jac.jacobi.per_row
    assert "git" in jac.jacobi.joint_reason
    monkeypatch.setattr(rows, "ROWS_REFUSED", {})
    ar, jac = _padded_rows_run(model)
    assert jac.jacobi.per_row and not torch.equal(ar.sequences, jac.sequences)


@pytest.mark.parametrize("name", LATENT_ATTENTION)
def test_latent_attention_padded_batch_row_by_row_with_compaction(monkeypatch, name):
    """Keys and values of different widths: compaction gathers each with its own width (it once took the keys'
    for both: a crash, or values silently cut). A compaction that does so again fails: the negative control."""
    from pdvla_generate import rows

    model = build(name)
    widths = []
    compact = rows.RowForward.compact

    def counted(self):
        widths.extend((layer.keys.shape[-1], layer.values.shape[-1]) for layer in self.cache.layers)
        compact(self)

    monkeypatch.setattr(rows, "COMPACT_WASTE", 0.0)  # squeeze the holes out after every pass
    monkeypatch.setattr(rows.RowForward, "compact", counted)
    ar, jac = _padded_rows_run(model)
    assert torch.equal(ar.sequences, jac.sequences) and jac.jacobi.per_row
    assert widths and all(keys != values for keys, values in widths), "the test needs keys and values apart"

    key_width = widths[0][0]

    def with_the_keys_width(states, index):
        return states.gather(2, index[:, None, :, None].expand(-1, states.shape[1], -1, key_width))

    monkeypatch.setattr(rows, "_gather_slots", with_the_keys_width)
    try:
        ar, jac = _padded_rows_run(model)
    except Exception:  # noqa: BLE001 (a crash is how the bug showed)
        return
    assert not torch.equal(ar.sequences, jac.sequences)


# ------------------------------------------------------------------------------------------------
# classes with a generate or a cache of their own, and outputs Jacobi does not compute
# ------------------------------------------------------------------------------------------------


AUDIO_LAYER = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                   num_key_value_heads=2, head_dim=16)  # fmt: skip


def dia() -> torch.nn.Module:
    if not hasattr(transformers, "DiaForConditionalGeneration"):
        pytest.skip(f"transformers {transformers.__version__} has no Dia")
    config = transformers.DiaConfig(
        encoder_config=dict(AUDIO_LAYER, vocab_size=64),
        decoder_config=dict(AUDIO_LAYER, cross_num_attention_heads=2, cross_head_dim=16, cross_num_key_value_heads=2,
                            cross_hidden_size=32, vocab_size=40, num_channels=2),  # fmt: skip
        delay_pattern=[0, 1], pad_token_id=39, eos_token_id=38, bos_token_id=37,
    )  # fmt: skip
    torch.manual_seed(0)
    return transformers.DiaForConditionalGeneration(config).eval()


def test_a_generate_that_drops_the_hook_is_refused_not_passed_off_as_jacobi():
    """Dia's own generate drops custom_generate: its stock output must not come back as Jacobi's."""
    model = dia()
    ids = torch.randint(3, 60, (1, 5), generator=torch.Generator().manual_seed(0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stock = model.generate(input_ids=ids, max_new_tokens=4, do_sample=False, custom_generate=pg.jacobi_generate)
        assert pg.last_stats(model) is None and stock is not None, "the control: the hook is dropped silently"
        pg.enable(model)
        with pytest.raises(pg.UnsupportedModelError, match="ignored transformers' custom_generate"):
            model.generate(input_ids=ids, max_new_tokens=4, do_sample=False, decoding="jacobi")


class OwnGenerateLlama(transformers.LlamaForCausalLM):
    """A class with a generate of its own that checks its keywords and knows no custom_generate (Musicgen's)."""

    def generate(self, input_ids=None, **kwargs):
        self._validate_model_kwargs(dict(kwargs))
        return super().generate(input_ids=input_ids, **kwargs)


def test_a_generate_without_the_hook_says_jacobi_cannot_run_not_what_to_pass():
    config = transformers.LlamaConfig(**TEXT, **HEADS)
    model = pg.enable(OwnGenerateLlama(config).eval())
    ids = torch.randint(3, 90, (1, 5))
    with pytest.raises(pg.UnsupportedModelError, match="does not take transformers' custom_generate") as caught:
        model.generate(input_ids=ids, max_new_tokens=4, do_sample=False, decoding="jacobi")
    assert "call pdvla_generate.enable" not in str(caught.value)
    with pytest.raises(ValueError, match="call pdvla_generate.enable"):  # never enabled: the usual advice
        transformers.LlamaForCausalLM(config).generate(input_ids=ids, max_new_tokens=4, decoding="jacobi")


@pytest.mark.skipif(not hasattr(transformers, "MiniMaxForCausalLM"), reason="no MiniMax on this release")
def test_minimax_refusal_names_the_cache_it_builds_itself():
    config = transformers.MiniMaxConfig(**TEXT, **HEADS, num_local_experts=2, num_experts_per_tok=1, head_dim=16,
                                        layer_types=["linear_attention", "full_attention"])  # fmt: skip
    model = pg.enable(transformers.MiniMaxForCausalLM(config).eval())
    with pytest.raises(ValueError, match=r"builds its own \(MiniMaxCache\) inside its forward"):
        model.generate(input_ids=torch.randint(3, 90, (1, 5)), max_new_tokens=4, do_sample=False, decoding="jacobi")


@pytest.mark.parametrize("flag", ["output_attentions", "output_hidden_states"])
def test_attentions_and_hidden_states_are_refused_with_the_way_out(flag):
    model = build("deepseek_v3")
    ids = prompts(model, 1)[0]
    asked = dict(max_new_tokens=4, do_sample=False, return_dict_in_generate=True, **{flag: True})
    assert getattr(model.generate(input_ids=ids, **asked), flag.removeprefix("output_")) is not None
    with pytest.raises(ValueError, match=f"not {flag}.*decoding='autoregressive'"):
        model.generate(input_ids=ids, **asked, decoding="jacobi")
    tokens = model.generate(input_ids=ids, max_new_tokens=4, do_sample=False, **{flag: True}, decoding="jacobi")
    assert torch.equal(tokens, model.generate(input_ids=ids, max_new_tokens=4, do_sample=False))  # no dict: ignored


@pytest.mark.parametrize("name", ENCODER_DECODER)
def test_encoder_decoders_return_greedys_output_type(name):
    model = build(name)
    ids = prompts(model, 1)[0]
    ar = decode(model, ids)
    jac = decode(model, ids, decoding="jacobi", horizon=4)
    assert isinstance(jac, type(ar)) and isinstance(jac, pg.JacobiEncoderDecoderOutput)
    assert_same(ar, jac)


def csm() -> torch.nn.Module:
    if not hasattr(transformers, "CsmForConditionalGeneration"):
        pytest.skip(f"transformers {transformers.__version__} has no CSM")
    config = transformers.CsmConfig(
        **AUDIO_LAYER, num_codebooks=4, vocab_size=16, text_vocab_size=64, codebook_pad_token_id=15,
        codebook_eos_token_id=0, pad_token_id=63, bos_token_id=62, eos_token_id=61, audio_token_id=60,
        audio_eos_token_id=59,
        depth_decoder_config=dict(AUDIO_LAYER, num_codebooks=4, backbone_hidden_size=32, vocab_size=16),
    )  # fmt: skip
    torch.manual_seed(0)
    return transformers.CsmForConditionalGeneration(config).eval()


def test_a_model_with_a_depth_decoder_is_refused_at_every_horizon(monkeypatch):
    """CSM emits a frame of audio codebooks per step through its depth decoder: refused with that reason. Without
    the refusal it differs from greedy even at horizon 1, or crashes (the control)."""
    from pdvla_generate import support

    model = pg.enable(csm())
    ids = torch.randint(1, 50, (1, 5), generator=torch.Generator().manual_seed(0))
    common = dict(input_ids=ids, max_new_tokens=6, min_new_tokens=6, do_sample=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        greedy = model.generate(**common)
        for horizon in (1, 4):
            with pytest.raises(ValueError, match="depth decoder"):
                model.generate(**common, decoding="jacobi", horizon=horizon)
        monkeypatch.setattr(support, "DEPTH_DECODER", None)
        try:
            unrefused = model.generate(**common, decoding="jacobi", horizon=1)
        except RuntimeError:  # 4.57: a shape error in its depth decoder's step
            return
        assert not torch.equal(unrefused, greedy)


def flaubert() -> torch.nn.Module:
    config = transformers.FlaubertConfig(vocab_size=96, emb_dim=32, n_layers=2, n_heads=2, causal=False)
    torch.manual_seed(0)
    model = transformers.FlaubertWithLMHeadModel(config).eval()
    sharpen(model)
    return pg.enable(model)


def test_flaubert_is_found_bidirectional_and_decoded_one_token_per_pass(monkeypatch):
    """XLM's code under another name, bidirectional: the causality probe must see it although its low ids are
    special tokens (2 is its padding). A probe on ids 1-5 took it for causal: tokens differed from step 1."""
    from pdvla_generate import support

    model = flaubert()
    for ids in prompts(model, 2):
        assert_falls_back(model, ids, "not causal", horizon=NEW_TOKENS)
    low = flaubert()
    monkeypatch.setattr(support, "_probe_ids", lambda vocab_size: torch.tensor([[1, 2, 3, 4], [1, 2, 3, 5]]))
    assert support.is_causal(low), "the control: the old probe took Flaubert for causal"


def mllama() -> tuple[torch.nn.Module, dict]:
    """A tiny Mllama with an image of two tiles, its cross-attention in text layer 1, and sharpened weights."""
    if not hasattr(transformers, "MllamaForConditionalGeneration"):
        pytest.skip(f"transformers {transformers.__version__} has no Mllama")
    vision = dict(hidden_size=16, num_hidden_layers=2, num_global_layers=1, num_attention_heads=2, intermediate_size=32,
                  vision_output_dim=32, image_size=28, patch_size=14, max_num_tiles=2, intermediate_layers_indices=[0],
                  supported_aspect_ratios=[[1, 1], [1, 2]])  # fmt: skip
    text = dict(vocab_size=99, hidden_size=32, num_hidden_layers=2, num_attention_heads=2, num_key_value_heads=2,
                intermediate_size=64, cross_attention_layers=[1], pad_token_id=0, bos_token_id=1,
                eos_token_id=2, rope_scaling={"rope_type": "default"})  # fmt: skip
    torch.manual_seed(0)
    model = transformers.MllamaForConditionalGeneration(
        transformers.MllamaConfig(vision_config=vision, text_config=text, image_token_index=98)
    ).eval()
    sharpen(model)
    generator = torch.Generator().manual_seed(0)
    ids = torch.randint(3, 90, (1, 7), generator=generator)
    ids[:, 1] = 98
    inputs = dict(input_ids=ids, attention_mask=torch.ones_like(ids), pixel_values=torch.randn(1, 1, 2, 3, 28, 28),
                  aspect_ratio_ids=torch.tensor([[1]]), aspect_ratio_mask=torch.tensor([[[1, 1]]]),
                  cross_attention_mask=torch.ones(1, 7, 1, 2, dtype=torch.long))  # fmt: skip
    return pg.enable(model), inputs


def test_mllama_cross_attention_layers_are_not_rolled_back(monkeypatch):
    """Mllama's cache holds the image's keys in its cross-attention layers: a roll-back that crops them as if they
    were the sequence's crashes or changes the output of windows of more than one token (the control). Its
    cross-attention mask gains a row per token, as its own generate extends it."""
    from pdvla_generate import jacobi

    model, inputs = mllama()
    for horizon in (1, 4, NEW_TOKENS):
        assert_same(decode(model, **inputs), decode(model, **inputs, decoding="jacobi", horizon=horizon, seed=0))
    if Version(transformers.__version__) < Version("5"):
        return  # 4.57's crop leaves cross-attention layers alone itself: no control to show
    monkeypatch.setattr(jacobi, "mark_cross_attention", lambda cache, model: None)
    try:
        unmarked = decode(model, **inputs, decoding="jacobi", horizon=4, seed=0)
    except pg.UnsupportedModelError:  # a shape error in the next pass
        return
    with pytest.raises(AssertionError):
        assert_same(decode(model, **inputs), unmarked)


def fsmt() -> torch.nn.Module:
    config = transformers.FSMTConfig(
        langs=["en", "de"], src_vocab_size=96, tgt_vocab_size=96, d_model=32, encoder_layers=1, decoder_layers=2,
        encoder_attention_heads=2, decoder_attention_heads=2, encoder_ffn_dim=64, decoder_ffn_dim=64, num_beams=1,
        pad_token_id=1, bos_token_id=0, eos_token_id=2, decoder_start_token_id=2,
    )  # fmt: skip
    torch.manual_seed(0)
    model = transformers.FSMTForConditionalGeneration(config).eval()
    sharpen(model)
    return pg.enable(model.double())


@pytest.mark.skipif(Version(transformers.__version__) < Version("5"), reason="4.x FSMT's own greedy fails on a cache")
def test_fsmt_decodes_one_token_per_pass_and_differs_without(monkeypatch):
    """FSMT's cached decoder forward builds no causal mask: a window's tokens see later guesses (found in float64,
    logits 0.25 off at horizon 4). One token per pass with a warning; without the fallback it differs."""
    from pdvla_generate import support

    model = fsmt()
    ids = torch.randint(3, 96, (1, 6), generator=torch.Generator().manual_seed(1))
    assert_falls_back(model, ids, "no causal mask", horizon=4)
    monkeypatch.delitem(support.FALLBACK, "fsmt")
    try:
        windows = decode(model, ids, decoding="jacobi", horizon=NEW_TOKENS, seed=0)
    except pg.UnsupportedModelError:  # 5.5: it returns logits for fewer tokens than the window
        return
    with pytest.raises(AssertionError):
        assert_same(decode(model, ids), windows)


def sparse_attention_model(name: str) -> torch.nn.Module:
    """DeepSeek V4 (compressed and sparse attention) and A.X-K2 (sparse-gated indexer) with the sizes of
    transformers' own model tests, whose top-k is below the sequence so the selection engages (float64)."""
    if name == "deepseek_v4":
        config = transformers.DeepseekV4Config(
            vocab_size=99, hidden_size=64, num_attention_heads=4, num_key_value_heads=1, num_hidden_layers=2,
            num_experts_per_tok=2, moe_intermediate_size=64, max_position_embeddings=64, head_dim=32,
            partial_rotary_factor=0.25, q_lora_rank=32, o_groups=2, o_lora_rank=16, n_routed_experts=4,
            n_shared_experts=1, mlp_layer_types=["moe", "moe"], sliding_window=8, hc_mult=2, index_n_heads=2,
            layer_types=["heavily_compressed_attention", "compressed_sparse_attention"], index_head_dim=16,
            index_topk=2, num_nextn_predict_layers=0, pad_token_id=0, bos_token_id=1, eos_token_id=None,
        )  # fmt: skip
        cls = transformers.DeepseekV4ForCausalLM
    else:
        config = transformers.AXK2Config(
            vocab_size=99, hidden_size=32, intermediate_size=37, num_hidden_layers=2, num_attention_heads=4,
            num_key_value_heads=4, n_routed_experts=8, num_experts_per_tok=2, kv_lora_rank=32, q_lora_rank=16,
            qk_nope_head_dim=64, qk_rope_head_dim=64, v_head_dim=32, index_n_heads=2, index_head_dim=64,
            index_topk=8, gated_norm_rank=4, mlp_layer_types=["dense", "sparse"], moe_intermediate_size=16,
            pad_token_id=0, bos_token_id=1, eos_token_id=None,
        )  # fmt: skip
        cls = transformers.AXK2ForCausalLM
    config._experts_implementation = "eager"  # the grouped kernels take no float64
    torch.manual_seed(0)
    model = cls(config).eval()
    with torch.no_grad():
        model.lm_head.weight.mul_(8.0)
    return pg.enable(model.double())


@pytest.mark.parametrize("name", ["deepseek_v4", "axk2"])
def test_sparse_attention_families_decode_one_token_per_pass_and_differ_without(name, monkeypatch):
    """Their window forward on a warm cache differs from one-token steps over the same correct tokens (a property
    of the model, found with transformers' own test sizes): one token per pass with a warning, greedy's tokens
    and logits; without the fallback (the negative control) the logits of the windows are off."""
    from pdvla_generate import support

    if not hasattr(transformers, "AXK2ForCausalLM" if name == "axk2" else "DeepseekV4ForCausalLM"):
        pytest.skip(f"{name} is not in transformers {transformers.__version__}")
    model = sparse_attention_model(name)
    ids = torch.randint(3, 99, (1, 7), generator=torch.Generator().manual_seed(0))
    assert_falls_back(model, ids, "one-token steps", horizon=4)
    monkeypatch.delitem(support.FALLBACK, name)
    with pytest.raises(AssertionError):
        assert_same(decode(model, ids), decode(model, ids, decoding="jacobi", horizon=4))


def test_voxtral_realtime_is_refused_with_its_reason():
    """It encodes a slice of audio per decoding step with encoder state outside the decoder's cache."""
    if not hasattr(transformers, "VoxtralRealtimeForConditionalGeneration"):
        pytest.skip(f"VoxtralRealtime is not in transformers {transformers.__version__}")
    text = dict(vocab_size=96, hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                num_key_value_heads=1, head_dim=16)  # fmt: skip
    audio = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                 num_key_value_heads=2, head_dim=16)  # fmt: skip
    config = transformers.VoxtralRealtimeConfig(text_config=text, audio_config=audio)
    model = pg.enable(transformers.VoxtralRealtimeForConditionalGeneration(config).eval())
    ids = torch.randint(3, 90, (1, 4), generator=torch.Generator().manual_seed(0))
    features = torch.randn(1, config.audio_config.num_mel_bins, 12 * 8, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="streams its audio"):
        model.generate(input_ids=ids, input_features=features, max_new_tokens=8, decoding="jacobi")
