"""`python -m services.trainer`: the feedback-model trainer."""

from services.bus.service import run_main
from services.trainer.cli import main

if __name__ == "__main__":
    raise SystemExit(run_main(main))
