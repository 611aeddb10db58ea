"""`python -m services.recorder`: the study's recorder."""

from services.recorder.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
