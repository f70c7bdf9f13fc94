"""An enabled model deep-copies, pickles and saves like a stock one, and a copy decodes with its own weights."""

from __future__ import annotations

import copy
import io
import pickle

import pytest
import torch
from helpers import inputs
from transformers import GenerationMixin

import pdvla_generate as pg
from pdvla_generate.tiny import build_tiny_model

GREEDY = dict(max_new_tokens=16, do_sample=False)


def _stock(m, kwargs: dict) -> torch.LongTensor:
    """The class's own greedy generate, whatever the instance carries."""
    return GenerationMixin.generate(m, **kwargs, **GREEDY)


def _perturbed(m) -> None:
    """Change the weights enough that greedy decoding changes (checked by the caller)."""
    with torch.no_grad():
        m.lm_head.weight.mul_(-1.0)


@pytest.fixture()
def enabled():
    return pg.enable(build_tiny_model("llama", sharpness=8.0))


@pytest.mark.parametrize("decoding", ["autoregressive", "jacobi"])
def test_deepcopy_decodes_with_its_own_weights(enabled, decoding):
    kwargs = inputs(enabled, seed=1)
    clone = copy.deepcopy(enabled)
    assert pg.is_enabled(clone) and clone.generate.model is clone
    _perturbed(clone)
    mine, theirs = _stock(clone, kwargs), _stock(enabled, kwargs)
    assert not torch.equal(mine, theirs), "negative control: the perturbation must change greedy output"
    extra = {"decoding": "jacobi", "horizon": 16} if decoding == "jacobi" else {}
    assert torch.equal(clone.generate(**kwargs, **GREEDY, **extra), mine)
    assert torch.equal(enabled.generate(**kwargs, **GREEDY, **extra), theirs)


def test_a_closure_bound_generate_is_the_bug_this_guards(enabled):
    """Negative control: the old ``enable`` (a closure over the model) gives the copy the original's output."""
    kwargs = inputs(enabled, seed=1)
    original = enabled

    def closure(*args, **kw):
        return GenerationMixin.generate(original, *args, **kw)

    plain = build_tiny_model("llama", sharpness=8.0)
    plain.generate = closure
    clone = copy.deepcopy(plain)
    _perturbed(clone)
    assert torch.equal(clone.generate(**kwargs, **GREEDY), _stock(original, kwargs))
    assert not torch.equal(clone.generate(**kwargs, **GREEDY), _stock(clone, kwargs))


@pytest.mark.parametrize("how", ["pickle", "torch.save"])
def test_enabled_model_round_trips(enabled, how):
    kwargs = inputs(enabled, seed=2)
    if how == "pickle":
        loaded = pickle.loads(pickle.dumps(enabled))
    else:
        buffer = io.BytesIO()
        torch.save(enabled, buffer)
        buffer.seek(0)
        loaded = torch.load(buffer, weights_only=False)
    assert pg.is_enabled(loaded) and loaded.generate.model is loaded
    jac = loaded.generate(**kwargs, **GREEDY, decoding="jacobi", horizon=7)
    assert torch.equal(jac, _stock(enabled, kwargs))
    _perturbed(loaded)
    assert torch.equal(loaded.generate(**kwargs, **GREEDY, decoding="jacobi"), _stock(loaded, kwargs))
    assert not torch.equal(_stock(loaded, kwargs), _stock(enabled, kwargs))


def test_disable_after_copy_restores_the_class_generate(enabled):
    clone = pg.disable(copy.deepcopy(enabled))
    assert not pg.is_enabled(clone) and "generate" not in vars(clone)
    assert pg.is_enabled(enabled)


def test_decoding_on_a_model_never_enabled_says_to_enable():
    m = build_tiny_model("llama")
    with pytest.raises(ValueError, match=r"(?s)not used by the model.*pdvla_generate.enable\(model\)"):
        m.generate(**inputs(m), max_new_tokens=4, decoding="jacobi")


def test_other_unused_kwargs_keep_transformers_message():
    m = build_tiny_model("llama")
    with pytest.raises(ValueError, match="not used by the model") as err:
        m.generate(**inputs(m), max_new_tokens=4, bogus_keyword=1)
    assert "pdvla_generate" not in str(err.value)


@pytest.mark.parametrize("refine", ["ngram", 3])
def test_refine_must_be_a_refiner(enabled, refine):
    match = "PDVLAConfig.refine" if isinstance(refine, str) else "refine must be a Refiner"
    with pytest.raises(TypeError, match=match):
        enabled.generate(**inputs(enabled), max_new_tokens=4, decoding="jacobi", refine=refine)
