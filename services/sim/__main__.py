"""`python -m services.sim`: serve environments."""

from services.bus.service import run_main
from services.sim.cli import main

if __name__ == "__main__":
    raise SystemExit(run_main(main))
