"""Generated inputs against every operation in the OpenAPI schema: never a 5xx.

Schemathesis is not a dependency of the project; this seeded generator walks the schema's
operations and sends random JSON, random strings and mutations of valid requests."""

from __future__ import annotations

import copy
import random
import string

from worker.planning.library import scenario_dict

WEIRD = [
    None,
    True,
    False,
    0,
    -1,
    1e308,
    -1e-308,
    2**63,
    "",
    "x" * 300,
    "\u0000",
    "🙂",
    [],
    {},
    [1, "a", None],
    {"a": {"b": []}},
    "NaN",
    "../etc/passwd",
    "0-0",
    "1-1",
]


def rand_value(rng: random.Random, depth: int = 0):
    roll = rng.random()
    if depth > 3 or roll < 0.5:
        return rng.choice(
            WEIRD
            + [
                rng.uniform(-1e6, 1e6),
                rng.randint(-(10**9), 10**9),
                "".join(rng.choices(string.printable, k=rng.randint(0, 20))),
            ]
        )
    if roll < 0.75:
        return [rand_value(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    keys = ["scenario", "overrides", "time_limit_s", "horizon.N", "name", "objects", "x"]
    return {rng.choice(keys): rand_value(rng, depth + 1) for _ in range(rng.randint(0, 4))}


def mutate(rng: random.Random, doc):
    """Replace one random leaf or subtree of a valid scenario."""
    doc = copy.deepcopy(doc)
    node = doc
    for _ in range(rng.randint(1, 5)):
        if isinstance(node, dict) and node:
            key = rng.choice(list(node))
        elif isinstance(node, list) and node:
            key = rng.randrange(len(node))
        else:
            break
        if rng.random() < 0.35 or not isinstance(node[key], dict | list):
            node[key] = rand_value(rng)
            return doc
        node = node[key]
    return doc


def test_generated_requests_never_5xx(client):
    rng = random.Random(20240605)
    schema = client.get("/openapi.json").json()
    ops = [(p, m) for p, item in schema["paths"].items() for m in item if m != "parameters"]
    assert len(ops) >= 9
    ops.remove(("/readyz", "get"))  # 503 by design here: no worker runs in these tests
    base = scenario_dict("disk_push_small")
    job_id = client.post("/v1/plans", json={"scenario": "disk_push_small"}).json()["id"]
    statuses: dict[int, int] = {}
    for i in range(400):
        path, method = ops[i % len(ops)]
        url = path.replace("{job_id}", rng.choice([job_id, "nope", "%00", "a" * 80]))
        url = url.replace("{name}", rng.choice(["disk_push_small", "..", "x y"]))
        if path.endswith("/events") and url.count(job_id) and rng.random() < 0.7:
            continue  # a live stream of a queued job would block; covered elsewhere
        kw: dict = {"params": {}, "headers": {}}
        if rng.random() < 0.5:
            kw["params"] = {
                rng.choice(["limit", "offset", "format", "after"]): str(rand_value(rng))
            }
        if rng.random() < 0.3:
            kw["headers"] = {
                rng.choice(["Idempotency-Key", "Last-Event-ID", "Authorization"]): rng.choice(
                    ["", "x", "0-0", "Bearer ", "1-", "9" * 30]
                )
                .encode("utf-8")
                .decode("latin-1")
            }
        if method == "post":
            choice = rng.random()
            if choice < 0.4:
                kw["json"] = {"scenario": mutate(rng, base)}
            elif choice < 0.6:
                kw["json"] = {
                    "scenario": "disk_push_small",
                    "overrides": {
                        rng.choice(
                            ["horizon.N", "solver.tol", "objects.0.radius", "cost", "x.y"]
                        ): rand_value(rng)
                    },
                }
            else:
                kw["json"] = rand_value(rng)
        resp = client.request(method.upper(), url, **kw)
        statuses[resp.status_code] = statuses.get(resp.status_code, 0) + 1
        assert resp.status_code < 500, (method, url, kw, resp.text)
    assert statuses.get(422, 0) > 20 and statuses.get(202, 0) + statuses.get(200, 0) > 10
