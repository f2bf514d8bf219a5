"""The HTTP API (``/api/v1``): dependencies in ``deps``, one router per resource in ``routes``."""
