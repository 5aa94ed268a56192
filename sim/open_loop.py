"""Thin script: one open-loop manoeuvre on the truth plant (same as `jax4wis open-loop`).

    python sim/open_loop.py --manoeuvre sine-dwell --speed-kmh 80 --mu 0.85 --out runs/ol
"""

import sys

from jax4wis.cli import main

if __name__ == "__main__":
    sys.exit(main(["open-loop", *sys.argv[1:]]))
