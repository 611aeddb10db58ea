"""The recorder: every message of a study, appended to a durable store (see docs/store.md)."""
