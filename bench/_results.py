"""Shared by the benchmark scripts: where and how results are written."""

import json
import os

RESULTS = os.path.join(os.path.dirname(__file__), "results")


def write(result, path):
    """Write ``result`` as indented JSON to ``path`` (folders created) and say where."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(result, f, indent=1)
    print(f"-> {path}")
