"""Form fields that carry JSON (pose, intrinsics) -> validated domain values, or InputError."""
from __future__ import annotations

import json

from pipeline.camera import Intrinsics
from pipeline.errors import InputError


def json_field(value: str | None, field: str):
    if value is None:
        return None
    try:
        return json.loads(value)
    except (json.JSONDecodeError, TypeError):
        raise InputError(field, "is not valid JSON") from None


def intrinsics_field(value: str | None, field: str = "intrinsics", required: bool = True) -> Intrinsics | None:
    obj = json_field(value, field)
    if obj is None:
        if required:
            raise InputError(field, 'is required: {"fx": .., "fy": .., "cx": .., "cy": ..} in pixels')
        return None
    return Intrinsics.parse(obj, field)
