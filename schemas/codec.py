"""JSON encoding of messages, with the protocol version checked on the way in."""

from __future__ import annotations

import json
from typing import Annotated, Any, TypeVar, Union

from pydantic import Field, TypeAdapter, ValidationError

from schemas.messages import ALL_MESSAGES, Message
from schemas.version import PROTOCOL_VERSION, compatible

M = TypeVar("M", bound=Message)


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type."""


class ProtocolVersionError(DecodeError):
    """A payload from a peer speaking an incompatible protocol version."""


_ANY_MESSAGE: Any = Annotated[Union[tuple(ALL_MESSAGES)], Field(discriminator="type")]  # noqa: UP007
_ANY: TypeAdapter[Any] = TypeAdapter(_ANY_MESSAGE)


def encode(message: Message) -> bytes:
    """The message as UTF-8 JSON."""
    # The model's own serializer: model_dump_json's JSON, without its wrapper and re-encoding.
    return message.__pydantic_serializer__.to_json(message, by_alias=True)


def _check_version(data: bytes) -> None:
    try:
        header = json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise DecodeError(f"not JSON: {exc}") from None
    if not isinstance(header, dict):
        raise DecodeError(f"expected a JSON object, got {type(header).__name__}")
    version = header.get("protocol")
    if not isinstance(version, str):
        raise DecodeError("no 'protocol' field: not a message of this protocol")
    if not compatible(version):
        raise ProtocolVersionError(
            f"peer speaks protocol {version}, this service speaks {PROTOCOL_VERSION}: "
            "upgrade the older side"
        )


def _check_type(data: bytes, cls: type[Message]) -> None:
    """A payload whose type tag is not `cls`'s: say so, rather than which field is missing."""
    field = cls.model_fields.get("type")
    expected = field.default if field is not None else None
    got = json.loads(data).get("type")
    if isinstance(expected, str) and got != expected:
        known = {m.model_fields["type"].default for m in ALL_MESSAGES if "type" in m.model_fields}
        if got is None:
            what = "no type tag"
        else:
            what = f"a {got!r} message" if got in known else f"unknown type tag {got!r}"
        raise DecodeError(f"{what} where a {expected!r} ({cls.__name__}) belongs")


def _summarise(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors()[:3]:
        where = ".".join(str(p) for p in err["loc"]) or "(message)"
        parts.append(f"{where}: {err['msg']}")
    more = exc.error_count() - len(parts)
    return "; ".join(parts) + (f" (+{more} more)" if more > 0 else "")


def decode(data: bytes, cls: type[M]) -> M:
    """Decode a payload as `cls`, raising DecodeError (or ProtocolVersionError) with a reason."""
    try:  # the model's own validator: model_validate_json, without its wrapper
        message: M = cls.__pydantic_validator__.validate_json(data)
    except ValidationError as exc:
        _check_version(data)
        _check_type(data, cls)
        raise DecodeError(f"not a valid {cls.__name__}: {_summarise(exc)}") from None
    if message.protocol != PROTOCOL_VERSION and not compatible(message.protocol):
        _check_version(data)
    return message


def decode_any(data: bytes) -> Message:
    """Decode a payload of any message type, by its ``type`` tag."""
    try:
        message: Message = _ANY.validate_json(data)
    except ValidationError as exc:
        _check_version(data)
        raise DecodeError(f"not a valid message: {_summarise(exc)}") from None
    if not compatible(message.protocol):
        _check_version(data)
    return message
