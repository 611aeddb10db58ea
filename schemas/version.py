"""The protocol version every message carries on the wire."""

PROTOCOL_VERSION = "1.8"
"""Major.minor. Peers with the same major version understand each other; a minor bump only adds
optional fields."""


def major(version: str) -> str:
    """The major part of a version string ("1.0" -> "1")."""
    return version.split(".", 1)[0]


def compatible(version: str) -> bool:
    """Whether a peer speaking `version` can be understood by this one."""
    return version == PROTOCOL_VERSION or major(version) == major(PROTOCOL_VERSION)
