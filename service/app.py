"""``service.app:app`` — the ASGI application (an alias of ``service.main:app``)."""

from service.main import app, create_app

__all__ = ["app", "create_app"]
