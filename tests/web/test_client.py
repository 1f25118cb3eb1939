"""The viewer's API client (web/client.py): what a user types never leaves its path segment."""

from __future__ import annotations

import pytest

from web.client import ApiClient, ApiError


@pytest.mark.parametrize("typed", ["x/result", "nope/../x", "..", "a?b=1", "a#b", "", "a" * 65])
def test_a_typed_job_id_that_is_not_one_is_refused_before_any_request(typed):
    api = ApiClient("http://127.0.0.1:9")  # nothing listens there: a request would say so
    for call in (
        api.get_plan,
        api.get_result,
        api.get_plan_scenario,
        api.get_scenario,
        api.cancel_plan,
    ):
        with pytest.raises(ApiError, match="is not a job id or scenario name"):
            call(typed)
    with pytest.raises(ApiError, match="is not a job id or scenario name"):
        next(api.events(typed))


def test_a_well_formed_id_is_requested():
    api = ApiClient("http://127.0.0.1:9")
    with pytest.raises(ApiError) as exc:
        api.get_plan("0123456789abcdef0123456789abcdef")
    assert "is not a job id" not in str(exc.value)  # it got as far as the (absent) server
