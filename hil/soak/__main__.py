"""``python -m hil.soak plant ...``: the plant process of a soak (hil/soak/plant.py)."""

import sys

from hil.soak.plant import plant_main

if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "plant":
        sys.exit(plant_main(sys.argv[2:]))
    print("usage: python -m hil.soak plant ... (use `truck-hil soak` to run a soak)",
          file=sys.stderr)
    sys.exit(2)
