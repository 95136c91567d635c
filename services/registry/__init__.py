"""The model registry: jobs, trained models and their artifacts, in SQLite or PostgreSQL."""
