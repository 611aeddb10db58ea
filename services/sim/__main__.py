"""`python -m services.sim`: serve environments."""

from services.sim.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
