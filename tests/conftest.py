import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import torch  # noqa: E402

# Tiny matmuls gain nothing from threads: on 2 shared cores, 2 threads made parts of the suite ~30x
# slower, and one thread keeps training bitwise reproducible.
torch.set_num_threads(1)
