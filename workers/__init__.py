"""Celery jobs: learn (base, continual, multitask), transfer and evaluate."""
