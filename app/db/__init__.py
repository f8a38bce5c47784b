"""The store: SQLAlchemy tables, engine set-up and migrations, and the repository (all SQL)."""
