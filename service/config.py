"""API settings (``ECPLAN_*`` environment variables), on top of those shared with workers."""

from __future__ import annotations

from functools import lru_cache

from pydantic import Field, field_validator

from worker.planning.scenario import N_MAX
from worker.settings import CommonSettings

#: the largest ``limit`` a listing's query takes (a larger one is a 422); ECPLAN_PAGE_SIZE_MAX
#: above it had been accepted and meant nothing
PAGE_LIMIT_MAX = 1000


class ApiSettings(CommonSettings):
    api_keys: str = Field(
        "",
        description="Comma-separated API keys; when set, /v1 requires 'Authorization: Bearer'.",
    )
    max_body_bytes: int = Field(2_000_000, ge=1024, description="Larger request bodies: 413.")
    max_horizon_n: int = Field(1000, ge=2, le=N_MAX, description="Largest horizon.N accepted.")
    max_variables: int = Field(
        200_000, ge=100, description="Largest estimated number of NLP variables accepted."
    )
    idempotency_ttl_s: int = Field(24 * 3600, gt=0)
    page_size_max: int = Field(
        100, ge=1, le=PAGE_LIMIT_MAX, description="The largest limit of a listing's page."
    )
    sse_block_ms: int = Field(5000, ge=100, description="Redis XREAD block per SSE poll.")
    sse_send_timeout_s: float = Field(
        120.0,
        gt=0,
        description="An event stream whose socket stays full this long (its reader stopped, "
        "or reads very slowly: the kernel frees room in large steps) is closed, its slot "
        "freed; the client resumes with Last-Event-ID.",
    )
    max_event_streams: int = Field(
        500,
        ge=1,
        description="Event streams open at once in one API process; more: 503. Each holds a "
        "Redis connection of its own pool while it waits for events.",
    )
    redis_max_connections: int = Field(
        100, ge=2, description="Redis connections of one API process for everything else."
    )
    worker_ping_timeout_s: float = Field(1.0, gt=0)
    cors_origins: str = Field("*", description="Comma-separated origins allowed by CORS.")
    allow_ipopt_files: bool = Field(
        False,
        description="Accept IPOPT options in a scenario that name a file or library on the "
        "worker (output_file, option_file_name, hsllib, pardisolib); off: 422, since a caller "
        "could have a worker write or load any path.",
    )

    @field_validator("api_keys")
    @classmethod
    def _some_key_or_none(cls, v: str) -> str:
        # "${K1},${K2}" with both unset: authentication off, silently (it fails open)
        if v.strip() and not any(k.strip() for k in v.split(",")):
            raise ValueError("holds separators and blanks but no key: unset it to run without keys")
        return v

    @property
    def keys(self) -> list[str]:
        return [k.strip() for k in self.api_keys.split(",") if k.strip()]

    @property
    def origins(self) -> list[str]:
        return [o.strip() for o in self.cors_origins.split(",") if o.strip()]


@lru_cache
def api_settings() -> ApiSettings:
    return ApiSettings()
