"""Every session of the project has Zenoh's shared memory off (services/bus/config.py): with it
on, each process's messages over 3 KB went into a 16 MiB pool of its own that every receiver
mapped, and the 32-robot soak's router and recorder each grew by a pool per robot."""

from __future__ import annotations

import json
from pathlib import Path

from services.bus import ZenohOptions, zenoh_config


def shared_memory(options: ZenohOptions) -> bool:
    return bool(json.loads(zenoh_config(options).get_json("transport/shared_memory/enabled")))


def test_shared_memory_is_off_whatever_the_mode_or_the_file(tmp_path: Path) -> None:
    for mode in ("peer", "client", "router"):
        assert not shared_memory(ZenohOptions(mode=mode, listen=["tcp/127.0.0.1:0"]))
    file = tmp_path / "zenoh.json5"
    file.write_text(json.dumps({"transport": {"shared_memory": {"enabled": True}}}))
    assert not shared_memory(ZenohOptions(mode="client", config=file))
