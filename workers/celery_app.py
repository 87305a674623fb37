"""The worker's Celery app: the queue configuration of contracts.queue plus our tasks."""

from __future__ import annotations

import os

# pycolmap's logging installs C signal handlers that abort on SIGTERM; imported before
# Celery installs its own, a SIGTERM is still Celery's warm shutdown.
import pycolmap  # noqa: F401

from contracts.queue import make_celery
from contracts.settings import get_settings, require_safe_settings
from workers import tasks

# Outside development a worker refuses to start on the store's default secrets.
require_safe_settings(get_settings(), role="worker")
# Builds are batch work: below the services' priority on a shared machine (the Ray workers
# a build starts inherit it). Measured with bench/bench_services.py: /route during a build.
if get_settings().worker_nice > 0:
    os.nice(get_settings().worker_nice)
app = make_celery(get_settings(), main="indoornav-worker")
tasks.register(app)
# Ray (used by the map build) needs real stdout/stderr file descriptors: Celery's logging
# proxies have none.
app.conf.worker_redirect_stdouts = False
