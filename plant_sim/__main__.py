"""``python -m plant_sim``: the same as the ``plant-sim`` console script."""

from __future__ import annotations

from plant_sim.cli import main

if __name__ == "__main__":
    main()
