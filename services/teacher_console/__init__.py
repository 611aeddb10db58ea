"""The teacher console: a Textual terminal UI for a human teacher of the study.

`state` is the pure bookkeeping (queue, labels, distractor), `bridge` the Zenoh side, `app` the
Textual app, `cli` the command line (`amps console`, `python -m services.teacher_console`).
"""
