"""Jacobi decoding as a drop-in for ``model.generate``: same tokens as greedy, fewer sequential passes.

Runs on any causal LM of transformers (a vision-language model takes its processor's inputs the same
way). With no arguments it builds a small, randomly initialised Llama from a config (offline): a random
model has nothing to predict, so it converges as slowly as AR. Pass ``--model <local folder>`` for your
own checkpoint (``AutoModelForCausalLM`` + ``AutoTokenizer``) and ``--prompt`` for its text.

    python examples/generate_with_jacobi.py
    python examples/generate_with_jacobi.py --model path/to/model --prompt "In: What action should" --horizon 16
"""

from __future__ import annotations

import argparse

import torch

import pdvla_generate as pg


def load(
    model_path: str | None, tokenizer_path: str | None, prompt: str
) -> tuple[torch.nn.Module, dict[str, torch.Tensor]]:
    """A model in eval mode and its tokenised prompt."""
    if model_path is None:
        from pdvla_generate.tiny import build_tiny_model, tiny_inputs

        model = build_tiny_model("llama")
        return model.eval(), tiny_inputs(model, seed=0)
    from transformers import AutoModelForCausalLM, AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(tokenizer_path or model_path)
    model = AutoModelForCausalLM.from_pretrained(model_path, dtype=torch.float32)
    inputs = dict(tokenizer(prompt, return_tensors="pt", return_token_type_ids=False))
    if inputs["input_ids"].shape[-1] == 0:
        raise SystemExit(f"the tokenizer of {tokenizer_path or model_path} turns {prompt!r} into no tokens")
    return model.eval(), inputs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", help="a local transformers checkpoint (default: a tiny random Llama)")
    p.add_argument("--tokenizer", help="its tokenizer, where it is not in the model folder")
    p.add_argument("--prompt", default="The robot picks up the", help="prompt text (with --model)")
    p.add_argument("--max-new-tokens", type=int, default=37)
    p.add_argument("--horizon", type=int, default=None, help="Jacobi block size (default: all new tokens)")
    args = p.parse_args()
    model, inputs = load(args.model, args.tokenizer, args.prompt)
    greedy_kwargs = {"max_new_tokens": args.max_new_tokens, "do_sample": False}

    greedy = model.generate(**inputs, **greedy_kwargs)
    pg.enable(model)
    out = model.generate(
        **inputs, **greedy_kwargs, decoding="jacobi", horizon=args.horizon, seed=0, return_dict_in_generate=True
    )
    pg.disable(model)
    # the same engine without enable(), through transformers' custom_generate hook
    hooked = model.generate(**inputs, **greedy_kwargs, custom_generate=pg.jacobi_generate, horizon=args.horizon)

    stats = out.jacobi
    same = torch.equal(out.sequences, greedy) and torch.equal(hooked, greedy)
    print(f"new tokens:            {stats.new_tokens}")
    print(f"forward passes:        Jacobi {stats.forward_passes}, greedy {stats.new_tokens - 1}")
    print(f"passes per block:      {stats.iterations}")
    print(f"fixed tokens:          {stats.fixed_tokens}")
    print(f"same tokens as greedy: {same}")
    if not same:
        raise SystemExit("Jacobi output differs from greedy generate: please report this with your model")


if __name__ == "__main__":
    main()
