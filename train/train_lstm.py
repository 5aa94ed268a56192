"""Thin script: train the LSTM tire-force estimator (same as ``jax4wis train``).

    python train/train_lstm.py --data data/train --out runs/lstm             # CPU-sized defaults
    python train/train_lstm.py --data data/train --out runs/paper --paper    # Table II values
    python train/train_lstm.py --data data/train --out runs/lstm             # again: resumes

See ``python train/train_lstm.py --help``.
"""

import sys

from jax4wis.train_cli import main as _main


def main(argv=None):
    return _main(argv, prog="train_lstm.py")


if __name__ == "__main__":
    sys.exit(main())
