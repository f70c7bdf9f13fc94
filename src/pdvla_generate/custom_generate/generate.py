"""Hub-style entry point for ``generate(custom_generate=<folder>, trust_remote_code=True, decoding="jacobi")``.

transformers hands every generate argument to this file's ``generate``; it needs the
``pdvla-generate`` package installed (listed in requirements.txt beside it).
"""

from typing import Any

from pdvla_generate.api import generate as _route


def generate(*args: Any, model: Any, decoding: str = "autoregressive", **kwargs: Any) -> Any:
    kwargs.pop("custom_generate", None)
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    return _route(model, *args, decoding=decoding, **kwargs)
