"""Celery workers: tasks validate a job message and call a plain handler (workers.handlers).

Start one with `celery -A workers.celery_app:app worker --pool solo -Q indoornav`
(`indoornav serve` does it for you).
"""
