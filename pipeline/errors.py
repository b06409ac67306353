"""Errors raised by the pipeline and the store, translated to HTTP in one place (service.errors)."""


class DsmlocError(Exception):
    """Base class: every error a user can cause carries a message that says what is wrong."""


class InputError(DsmlocError):
    """A request field is malformed. ``field`` names it so clients can point at the culprit."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


def finite_number(value, field: str, name: str) -> float:
    """A JSON number (not a bool, not NaN or infinite, not too large for a float) -> float, else an
    InputError that names ``field`` and the element ``name``."""
    import math

    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(field, f"{name} must be a number, got {value!r}")
    try:
        value = float(value)
    except OverflowError:
        raise InputError(field, f"{name} is too large") from None
    if not math.isfinite(value):
        raise InputError(field, f"{name} must be finite, got {value!r}")
    return value


class NotFoundError(DsmlocError):
    """An unknown scene, frame or job id."""


class ConflictError(DsmlocError):
    """The request is well-formed but the state does not allow it (e.g. localize on an empty scene)."""


class DamagedSceneError(DsmlocError):
    """A scene's files on disk are unreadable; the scene is reported, the others keep serving."""
