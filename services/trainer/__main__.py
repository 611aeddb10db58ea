"""`python -m services.trainer`: the feedback-model trainer."""

from services.trainer.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
