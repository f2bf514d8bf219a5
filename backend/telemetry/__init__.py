"""Telemetry storage, one job per module: ``codec``, ``store`` (ingest), ``completeness``,
``reads``. ``backend.telemetry_store`` hands them on under their old names."""
