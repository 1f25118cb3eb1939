"""Configuration shared by the API and the workers, read from ``ECPLAN_*`` environment variables.

Imports only pydantic-settings: the API process loads it without celery tasks or casadi.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

REDIS_SCHEMES = ("redis://", "rediss://", "unix://")
# kombu's names of a Redis broker (a socket is redis+socket://), and RabbitMQ's
BROKER_SCHEMES = (
    "redis://",
    "rediss://",
    "redis+socket://",
    "sentinel://",
    "amqp://",
    "amqps://",
    "pyamqp://",
)


class CommonSettings(BaseSettings):
    """Settings both sides of the queue must agree on."""

    model_config = SettingsConfigDict(env_prefix="ECPLAN_", extra="ignore")

    redis_url: str = Field(
        "redis://127.0.0.1:6379/0",
        description="Redis for job records, event streams and results (redis:// or unix://).",
    )
    broker_url: str | None = Field(
        None, description="Celery broker URL; default: derived from redis_url."
    )
    data_dir: Path = Field(Path("data"), description="Results (when result_store=disk), redis.")
    result_store: Literal["redis", "disk"] = "redis"
    result_ttl_s: int = Field(7 * 24 * 3600, gt=0, description="Job records, events, results.")
    stream_maxlen: int = Field(5000, ge=100, description="Events kept per job (approximate).")
    time_limit_default_s: float = Field(900.0, gt=0, description="Per-job limit when not given.")
    time_limit_max_s: float = Field(3600.0, gt=0, description="Cap on any job's time limit.")
    time_limit_margin_s: float = Field(
        30.0, gt=0, description="Hard (kill) limit = soft limit + margin."
    )
    visibility_timeout_s: float | None = Field(
        None, description="Broker redelivery timeout; default: above the largest hard limit."
    )
    max_deliveries: int = Field(3, ge=1, description="Give up on a job that killed N workers.")
    stale_after_s: float = Field(
        30.0, gt=0, description="A running job without heartbeat this long is re-queued."
    )
    reaper_interval_s: float = Field(5.0, gt=0)
    outage_wait_s: float = Field(
        600.0, gt=0, description="How long a finished solve waits for Redis to store its outcome."
    )
    heartbeat_s: float = Field(2.0, gt=0)
    event_min_interval_s: float = Field(
        0.05, ge=0, description="Throttle for iteration events and progress updates."
    )
    cancel_poll_s: float = Field(0.2, gt=0, description="How often a solve checks its flag.")
    worker_max_tasks_per_child: int = Field(
        200,
        ge=1,
        description="A worker's pool process is replaced after this many jobs: each distinct "
        "scenario leaves its compiled libraries loaded in the process that solved it.",
    )

    @model_validator(mode="after")
    def _consistent(self) -> CommonSettings:
        """Settings that are valid one by one but not together, named by their variables."""
        problems = []
        if not self.redis_url.startswith(REDIS_SCHEMES):
            problems.append(
                f"ECPLAN_REDIS_URL {self.redis_url!r} must start with {', '.join(REDIS_SCHEMES)}"
            )
        if self.broker_url and not self.broker_url.startswith(BROKER_SCHEMES):
            hint = (
                " (kombu names a Redis socket redis+socket:///path)"
                if self.broker_url.startswith("unix://")
                else ""
            )
            problems.append(
                f"ECPLAN_BROKER_URL {self.broker_url!r} must start with "
                f"{', '.join(BROKER_SCHEMES)}{hint}"
            )
        if self.reaper_interval_s >= self.stale_after_s:
            problems.append(
                f"ECPLAN_REAPER_INTERVAL_S {self.reaper_interval_s:g} must be below "
                f"ECPLAN_STALE_AFTER_S {self.stale_after_s:g}: an outage of Redis between two "
                "of its passes would go unseen, and live workers' jobs be re-queued after it"
            )
        if self.heartbeat_s >= self.stale_after_s:
            problems.append(
                f"ECPLAN_HEARTBEAT_S {self.heartbeat_s:g} must be below ECPLAN_STALE_AFTER_S "
                f"{self.stale_after_s:g}: the reaper would take running jobs for dead ones"
            )
        # (left unset, the default is capped at the maximum: a lower maximum alone is fine)
        explicit = "time_limit_default_s" in self.model_fields_set
        if explicit and self.time_limit_default_s > self.time_limit_max_s:
            problems.append(
                f"ECPLAN_TIME_LIMIT_DEFAULT_S {self.time_limit_default_s:g} must not exceed "
                f"ECPLAN_TIME_LIMIT_MAX_S {self.time_limit_max_s:g}: lower it, or leave it unset "
                "(it is then capped at the maximum)"
            )
        hard = self.time_limit_max_s + self.time_limit_margin_s  # celery_app.task_limits
        if self.visibility_timeout_s is not None and self.visibility_timeout_s <= hard:
            problems.append(
                f"ECPLAN_VISIBILITY_TIMEOUT_S {self.visibility_timeout_s:g} must be above the "
                f"largest hard limit, {hard:g} s (ECPLAN_TIME_LIMIT_MAX_S + "
                "ECPLAN_TIME_LIMIT_MARGIN_S): the broker would give a running job's task to "
                "another worker"
            )
        if problems:
            raise ValueError("\n".join(problems))  # one problem a line (one may hold "; ")
        return self

    @property
    def celery_broker_url(self) -> str:
        if self.broker_url:
            return self.broker_url
        return redis_to_celery_url(self.redis_url)

    @property
    def visibility_timeout(self) -> float:
        if self.visibility_timeout_s is not None:
            return self.visibility_timeout_s
        return self.time_limit_max_s + 2 * self.time_limit_margin_s + 60.0


def settings_problems(*models: type[BaseSettings]) -> list[str]:
    """What is wrong with the ``ECPLAN_*`` environment for each settings class, one line per
    problem, each naming its variable (empty: they all load)."""
    out: list[str] = []
    for model in models:
        try:
            model()
        except ValidationError as exc:
            for err in exc.errors():
                if err["loc"]:
                    var = f"ECPLAN_{str(err['loc'][0]).upper()}"
                    out.append(f"{var}: {err['msg']} (got {err.get('input')!r})")
                else:  # _consistent: the message names its variables
                    out += str(err["msg"]).removeprefix("Value error, ").splitlines()
    return sorted(set(out), key=out.index)


def _socket_url(url: str, scheme: str, db_key: str, to_scheme: str, to_db_key: str) -> str:
    """A Redis socket URL ``scheme path?db_key=N`` as ``to_scheme path?to_db_key=N`` (the
    database 0 if none is given; other URLs as they are)."""
    if not url.startswith(scheme):
        return url
    path, _, query = url[len(scheme) :].partition("?")
    db = "0"
    for part in query.split("&"):
        k, _, v = part.partition("=")
        if k == db_key and v:
            db = v
    return f"{to_scheme}{path}?{to_db_key}={db}"


def celery_to_redis_url(url: str) -> str:
    """kombu's ``redis+socket:///path?virtual_host=N`` -> redis-py's ``unix:///path?db=N``
    (other URLs as they are)."""
    return _socket_url(url, "redis+socket://", "virtual_host", "unix://", "db")


def redis_to_celery_url(url: str) -> str:
    """redis-py's ``unix:///path?db=N`` -> kombu's ``redis+socket:///path?virtual_host=N``."""
    return _socket_url(url, "unix://", "db", "redis+socket://", "virtual_host")


@lru_cache
def common_settings() -> CommonSettings:
    return CommonSettings()
