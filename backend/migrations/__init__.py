"""Alembic migration scripts, shipped in the package (the repo root's migrations/ links here)."""
