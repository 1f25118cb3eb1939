"""The Celery application, configured from ``ECPLAN_*`` environment variables.

The API imports this module only to send tasks by name; it does not import ``worker.tasks``
(which is loaded by the worker through ``include``) and so never loads casadi.
"""

from __future__ import annotations

import os
from typing import Any

from celery import Celery

from worker.jobs import TASK_SOLVE
from worker.settings import CommonSettings, common_settings

# Numeric libraries read these when they load: set them before any task imports numpy or
# casadi, so that worker concurrency means processes, not threads fighting for cores.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
for _var in THREAD_VARS:
    os.environ.setdefault(_var, "1")


def celery_config(settings: CommonSettings) -> dict[str, Any]:
    return {
        "broker_url": settings.celery_broker_url,
        # no result backend: a job's state, events and result live in its own records
        # (worker.jobs), which the API reads; a backend on the broker's URL had made a
        # submission with the broker down wait ~19 s for its reconnects before the 503
        "task_ignore_result": True,
        "task_serializer": "json",
        "accept_content": ["json"],
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "task_time_limit": settings.time_limit_max_s + settings.time_limit_margin_s,
        "task_soft_time_limit": settings.time_limit_max_s,
        "worker_prefetch_multiplier": 1,
        "worker_concurrency": 1,
        "worker_max_tasks_per_child": settings.worker_max_tasks_per_child,
        "worker_hijack_root_logger": False,
        "broker_connection_retry_on_startup": True,
        "broker_connection_timeout": 3,
        "broker_transport_options": {
            "visibility_timeout": settings.visibility_timeout,
            "socket_timeout": 5,
            "socket_connect_timeout": 3,
        },
        "redis_socket_connect_timeout": 3,
        "redis_socket_timeout": 5,
        "task_routes": {TASK_SOLVE: {"queue": "ecplan"}},
        "task_default_queue": "ecplan",
    }


def make_celery(settings: CommonSettings | None = None) -> Celery:
    app = Celery("ecplan", include=["worker.tasks"])
    app.conf.update(celery_config(settings or common_settings()))
    return app


app = make_celery()


def task_limits(time_limit_s: float, settings: CommonSettings) -> tuple[float, float]:
    """(soft, hard) Celery limits for a job whose solve is allowed ``time_limit_s``.

    The solve itself stops at ``time_limit_s`` through its iteration callback (CasADi swallows
    Celery's soft-limit exception); the Celery limits are the backstops behind it."""
    margin = settings.time_limit_margin_s
    return time_limit_s + margin / 2, time_limit_s + margin


def send_solve(
    celery: Celery, job_id: str, time_limit_s: float, settings: CommonSettings, **kw: Any
) -> None:
    """Queue the solve of a job, by task name (the sender needs no task code)."""
    soft, hard = task_limits(time_limit_s, settings)
    celery.send_task(
        TASK_SOLVE,
        args=[job_id],
        soft_time_limit=soft,
        time_limit=hard,
        queue="ecplan",
        ignore_result=True,
        **kw,
    )
