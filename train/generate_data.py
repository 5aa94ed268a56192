"""Thin script: generate an LSTM training set (same as `jax4wis generate`).

    python train/generate_data.py --scenarios 1024 --seconds 10 --rate-hz 1000 --out data/train
"""

import sys

from jax4wis.cli import main

if __name__ == "__main__":
    sys.exit(main(["generate", *sys.argv[1:]]))
