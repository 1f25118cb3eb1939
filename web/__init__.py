"""ecplan's browser viewer (viser): live streaming of plans and playback of finished ones.

Nothing in this package imports casadi: it reads the pydantic contracts
(``worker.planning.scenario`` and ``worker.planning.result``) and talks to the API over HTTP.

- ``web.scene``: pure scene builder (what to draw at time t), testable without a browser;
- ``web.plots``: the data of the paper-style plots (Figs. 4, 6, 8);
- ``web.draw``: applies a scene to a viser scene (server or per-client);
- ``web.app``: the viser application (job picker, live panel, playback, report, plots);
- ``web.client``: the HTTP/SSE client of the planning API;
- ``web.export``: self-contained HTML / ``.viser`` recordings;
- ``web.figure``: the static matplotlib figure.
"""
