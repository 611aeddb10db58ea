"""`python -m services.learner`: run one robot."""

from services.learner.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
