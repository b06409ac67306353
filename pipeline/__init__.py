"""The localization pipeline: retrieval -> backbone -> correlation/top-K -> heads -> PnP.

Nothing in here knows about HTTP; the service translates requests into calls of
:func:`pipeline.localize.localize` and the store's registration API.
"""
