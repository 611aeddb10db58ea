"""`python -m services.learner`: run one robot."""

from services.bus.service import run_main
from services.learner.cli import main

if __name__ == "__main__":
    raise SystemExit(run_main(main))
