"""A job's own scenario on the real stack (redis-server, Celery worker, uvicorn): an inline
scenario whose geometry differs from every bundled one is served by the API, and the viewer's
scene builder draws the job's live snapshots with it (not with a bundled scenario's edges)."""

from __future__ import annotations

import numpy as np
import pytest

from web.client import ApiClient, trajectory_of
from web.scene import SceneModel
from worker.planning.library import scenario_dict

pytestmark = pytest.mark.timeout(120)

# A longer, slightly tilted floor and an extra edge: nothing bundled looks like this.
SEGMENTS = [
    {"name": "floor", "a": [-0.5, 0.01], "b": [0.5, -0.01]},
    {"name": "step", "a": [0.25, -0.01], "b": [0.25, 0.03]},
]


def test_viewer_draws_live_snapshots_with_the_jobs_own_geometry(api, stack):
    inline = scenario_dict("disk_push_small")
    inline["name"] = "push_custom_floor"
    body = {"scenario": inline, "overrides": {"environment.segments": SEGMENTS}}
    r = api.post("/v1/plans", json=body)
    assert r.status_code == 202, r.text
    job = r.json()
    try:
        served = api.get(job["links"]["scenario"]).json()
        assert served["name"] == "push_custom_floor"
        assert served["environment"]["segments"] == SEGMENTS

        # What the viewer's live panel does: the job's scenario, then each iterate snapshot.
        client = ApiClient(stack.url)
        try:
            scenario = client.scenario_of(client.get_plan(job["id"]))
            assert scenario is not None and scenario.name == "push_custom_floor"
            snapshot = None
            for ev in client.events(job["id"]):
                if ev.event == "iterate":
                    snapshot = trajectory_of(ev.data)
                    break
        finally:
            client.close()
        assert snapshot is not None, "no iterate snapshot before the end of the job"
        nodes = {n.name: n for n in SceneModel(scenario, snapshot).static_nodes()}
        assert {"/edges/floor", "/edges/step", "/labels/step"} <= set(nodes)
        for seg in SEGMENTS:
            pts = nodes[f"/edges/{seg['name']}"].geometry["points"][0, :, :2]
            np.testing.assert_allclose(pts, [seg["a"], seg["b"]], atol=1e-6)
    finally:
        api.delete(f"/v1/plans/{job['id']}")  # free the worker for the next test
