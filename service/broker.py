"""A quick reachability check of a broker apart from the job store (``ECPLAN_BROKER_URL``).

kombu sends through redis-py's default connection retries (three, with backoff): with that
broker down a submission's 503 had taken ~6 s and ``/readyz``'s ~12 s (its ping, tried
twice). A client of its own with no retries and a short connect timeout answers in
milliseconds, before anything is written: a submission refused for the broker leaves no job
record. Where the broker is the job store's Redis, that Redis's own errors say it.
"""

from __future__ import annotations

import logging
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

from redis.asyncio import Redis
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff
from redis.exceptions import RedisError

from service.errors import ServiceUnavailable
from worker.settings import CommonSettings, celery_to_redis_url, redis_to_celery_url

log = logging.getLogger(__name__)
PROBED_SCHEMES = ("redis://", "rediss://", "redis+socket://")  # kombu's Redis brokers
CONNECT_TIMEOUT_S = 1.0


# kombu's spellings of the TLS certificate check in a rediss:// URL, as redis-py's
TLS_KEYS = ("ssl_cert_reqs", "ssl_ca_certs", "ssl_certfile", "ssl_keyfile")  # both read them
CERT_REQS = {"CERT_REQUIRED": "required", "CERT_OPTIONAL": "optional", "CERT_NONE": "none"}


def probe_url(kombu_url: str) -> str:
    """A kombu Redis broker URL as redis-py reads it: a socket as unix://path?db=N, and of
    the query only the TLS settings (kombu's CERT_* names as redis-py's); kombu's own options
    (connect_timeout, heartbeat, ...) had made redis-py refuse the URL, every submission a 500."""
    url = celery_to_redis_url(kombu_url)
    if url.startswith("unix://"):
        return url  # unix:///path?db=N, nothing else
    parts = urlsplit(url)
    tls = parts.scheme == "rediss"
    query = [(k, CERT_REQS.get(v, v)) for k, v in parse_qsl(parts.query) if tls and k in TLS_KEYS]
    return urlunsplit(parts._replace(query=urlencode(query)))


class BrokerProbe:
    def __init__(self, url: str) -> None:
        self.url = url
        self.r = Redis.from_url(
            probe_url(url),
            socket_connect_timeout=CONNECT_TIMEOUT_S,
            socket_timeout=2 * CONNECT_TIMEOUT_S,
            retry=Retry(NoBackoff(), 0),
        )

    @classmethod
    def for_settings(cls, settings: CommonSettings) -> BrokerProbe | None:
        """A probe of the settings' broker if it is a Redis apart from the job store's."""
        url = settings.broker_url
        store = (settings.redis_url, redis_to_celery_url(settings.redis_url))
        if not url or url in store or not url.startswith(PROBED_SCHEMES):
            return None
        try:
            return cls(url)
        except (ValueError, TypeError) as exc:  # a URL kombu reads and redis-py cannot
            log.warning("the broker %s is not probed before submissions: %s", url, exc)
            return None

    async def check(self) -> None:
        """ServiceUnavailable (503) if the broker does not answer a PING."""
        try:
            await self.r.ping()
        except (RedisError, OSError, ValueError, TypeError) as exc:
            raise ServiceUnavailable(
                f"task queue unavailable: cannot reach the broker ({type(exc).__name__}: {exc})"
            ) from exc

    async def aclose(self) -> None:
        await self.r.aclose()
