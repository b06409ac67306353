"""The HTTP layer: routes translate requests into pipeline and store calls and back, nothing more."""
