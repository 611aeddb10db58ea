"""`python -m services.oracle`: the headless teacher."""

from services.oracle.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
