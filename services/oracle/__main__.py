"""`python -m services.oracle`: the headless teacher."""

from services.bus.service import run_main
from services.oracle.cli import main

if __name__ == "__main__":
    raise SystemExit(run_main(main))
