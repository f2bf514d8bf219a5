"""One router per resource, assembled in ``backend.api.main``."""
