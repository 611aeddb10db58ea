"""`python -m services.teacher_console`: open the teacher console."""

from services.teacher_console.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
