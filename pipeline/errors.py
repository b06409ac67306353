"""Errors raised by the pipeline and the store, translated to HTTP in one place (service.errors)."""


class DsmlocError(Exception):
    """Base class: every error a user can cause carries a message that says what is wrong."""


class InputError(DsmlocError):
    """A request field is malformed. ``field`` names it so clients can point at the culprit."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class NotFoundError(DsmlocError):
    """An unknown scene, frame or job id."""


class ConflictError(DsmlocError):
    """The request is well-formed but the state does not allow it (e.g. localize on an empty scene)."""


class DamagedSceneError(DsmlocError):
    """A scene's files on disk are unreadable; the scene is reported, the others keep serving."""
