"""AR vs Jacobi decoding speed on one model: ``python benchmarks/decoding_speed.py --help``.

Same as ``pdvla bench``; writes JSON plus a Markdown table (default benchmarks/results/).
"""

from pdvla_generate.bench import main

if __name__ == "__main__":
    main()
