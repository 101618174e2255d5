"""Print the reproduction's Markdown table and claims from a metrics.json.

The README's copy is written by ``scripts/readme_tables.py`` (which this
script shares its renderer with); this one prints any run's file, e.g. a
``--quick`` run's.

Usage: python scripts/metrics_table.py results/metrics.json
"""

from __future__ import annotations

import sys
from pathlib import Path

from readme_tables import render_reproduction


def main(path: str) -> None:
    print(render_reproduction(Path(path)))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "results/metrics.json")
