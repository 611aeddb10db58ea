"""`python -m services.teacher_console`: open the teacher console."""

from services.bus.service import run_main
from services.teacher_console.cli import main

if __name__ == "__main__":
    raise SystemExit(run_main(main))
