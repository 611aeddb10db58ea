"""`python -m services.recorder`: the study's recorder."""

from services.bus.service import run_main
from services.recorder.cli import main

if __name__ == "__main__":
    raise SystemExit(run_main(main))
