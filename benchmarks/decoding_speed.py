"""Decoding speed of the trained VLA: ``python benchmarks/decoding_speed.py --dataset DATA`` (= ``pdvla bench``).

``python benchmarks/decoding_speed.py scaling`` and ``... model --model tiny:llama`` run the other two
benchmarks (see ``pdvla_generate.bench``). Each writes JSON plus a Markdown table and PNGs under
benchmarks/results/.
"""

import sys

from pdvla_generate.bench import main

if __name__ == "__main__":
    main(sys.argv[1:])
