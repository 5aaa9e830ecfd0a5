"""Foxglove messages checked against Foxglove's published JSON Schemas, independently of the SDK.

A message is decoded from its protobuf bytes with the descriptor its channel advertises (as
Foxglove does), turned into Foxglove's JSON form (snake_case fields, times as {sec, nsec},
enums as numbers, bytes as base64) and validated with `jsonschema` against the schemas of
the npm package @foxglove/schemas 2.1.0 vendored in tests/data/foxglove (see its README).
"""

from __future__ import annotations

import base64
import json
from functools import lru_cache
from pathlib import Path

import jsonschema
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

SCHEMAS = Path(__file__).parent / "data" / "foxglove"


@lru_cache(maxsize=None)
def json_schema(name: str) -> dict:
    """The published JSON Schema of `foxglove.NAME`."""
    return json.loads((SCHEMAS / f"{name.split('.')[-1]}.json").read_text())


@lru_cache(maxsize=None)
def message_class(name: str, descriptor_set: bytes):
    fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def _fix(value, desc):
    """Protobuf's JSON form → Foxglove's: Timestamp/Duration as {sec, nsec}, bytes kept base64."""
    out = {}
    for field in desc.fields:
        key = field.name
        if key not in value:
            continue
        v = value[key]
        if field.message_type is not None:
            full = field.message_type.full_name
            if full in ("google.protobuf.Timestamp", "google.protobuf.Duration"):
                conv = (lambda m: {"sec": int(m.get("seconds", 0)), "nsec": int(m.get("nanos", 0))})
                v = [conv(x) for x in v] if isinstance(v, list) else conv(v)
            elif isinstance(v, list):
                v = [_fix(x, field.message_type) for x in v]
            else:
                v = _fix(v, field.message_type)
        out[key] = v
    return out


def to_foxglove_json(name: str, descriptor_set: bytes, data: bytes) -> dict:
    cls = message_class(name, descriptor_set)
    msg = cls.FromString(data)
    # Timestamps as {seconds, nanos} dicts: walk the message rather than its RFC 3339 strings
    value = _as_dict(msg)
    return _fix(value, cls.DESCRIPTOR)


def _as_dict(msg) -> dict:
    out = {}
    for field in msg.DESCRIPTOR.fields:
        v = getattr(msg, field.name)
        if field.message_type is not None:
            if field.is_repeated:
                out[field.name] = [_as_dict(x) for x in v]
            elif msg.HasField(field.name) or field.message_type.full_name.startswith("google.protobuf"):
                out[field.name] = _as_dict(v)
        elif field.is_repeated:
            out[field.name] = [base64.b64encode(x).decode() if isinstance(x, bytes) else x for x in v]
        elif field.type == field.TYPE_BYTES:
            out[field.name] = base64.b64encode(v).decode()
        elif field.enum_type is not None:
            out[field.name] = int(v)
        else:
            out[field.name] = v
    return out


def validate(name: str, descriptor_set: bytes, data: bytes) -> dict:
    """The message as Foxglove JSON, after validating it against the published schema."""
    value = to_foxglove_json(name, descriptor_set, data)
    jsonschema.validate(value, json_schema(name))
    return value


