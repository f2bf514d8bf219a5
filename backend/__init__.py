"""HE-LRR Studio backend: the clinical record service (FastAPI, SQLAlchemy 2, Alembic)."""
