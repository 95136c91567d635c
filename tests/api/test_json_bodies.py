"""JSON bodies that Python's parser refuses, through the real app (TestClient, a real SQLite
registry, the real Redis): an integer of more than 4,300 digits or nesting past the recursion limit
is a 422 naming the problem like any invalid JSON, bytes that are not text a 400 saying so; never
FastAPI's bare 400, never a 5xx, never slow (issue 13, D6).
"""

from __future__ import annotations

import time

import pytest

BIG_INT = '{"seed": ' + "7" * 5000 + "}"
DEEP_LISTS = "[" * 10_000 + "]" * 10_000
DEEP_OBJECTS = '{"a": ' * 10_000 + "1" + "}" * 10_000
BODY_PATHS = ["/jobs", "/predict", "/calibrations", "/models/" + "0" * 32 + "/act"]


@pytest.mark.parametrize("path", BODY_PATHS)
@pytest.mark.parametrize(
    ("body", "words"),
    [
        (BIG_INT, ["integer of 5000 digits", "at most 4300 digits"]),
        ('{"seed": -' + "9" * 1_000_000 + "}", ["integer of 1000000 digits", "at most 4300 digits"]),
        (DEEP_LISTS, ["nests arrays or objects too deeply", "1000 levels"]),
        (DEEP_OBJECTS, ["nests arrays or objects too deeply", "1000 levels"]),
        ("[" * 1_000_000, ["nests arrays or objects too deeply"]),
    ],
    ids=["int-5000-digits", "int-1e6-digits", "10000-nested-lists", "10000-nested-objects", "1e6-open-lists"],
)
def test_json_python_will_not_parse_is_a_422_naming_the_problem(client, path, body, words):
    """Was FastAPI's bare ``400 {"detail": "There was an error parsing the body"}``: the docs
    promise a 422 for a body that is not valid JSON text, and a 400 only for one that is not text."""
    started = time.monotonic()
    r = client.post(path, content=body, headers={"content-type": "application/json"})
    assert time.monotonic() - started < 5  # no hang, even on a megabyte of digits or brackets
    assert r.status_code == 422, r.text
    (error,) = r.json()["detail"]
    assert error["type"] == "json_invalid" and error["field"] == "body" and error["loc"] == ["body"]
    for word in words:
        assert word in error["msg"] and word in r.json()["message"], (word, error["msg"])


@pytest.mark.parametrize("path", BODY_PATHS)
def test_nesting_near_the_parsers_limit_is_always_a_422(client, path):
    """Around the depth where the parser gives up (it depends on the stack at the time), every
    answer is the documented 422, whether the parser or the body's model refuses it."""
    for depth in range(900, 1012, 4):
        for body in ('{"seed": ' + "[" * depth + "]" * depth + "}", "[" * depth + "]" * depth):
            r = client.post(path, content=body, headers={"content-type": "application/json"})
            assert r.status_code == 422, (depth, r.status_code, r.text[:200])


@pytest.mark.parametrize("path", BODY_PATHS)
def test_a_body_that_is_not_text_is_a_400_saying_so(client, path):
    r = client.post(path, content=b'{"seed": "\xff\xfe"}', headers={"content-type": "application/json"})
    assert r.status_code == 400, r.text
    detail = r.json()["detail"]
    assert "could not be decoded as text" in detail and "UTF-8" in detail, detail
    assert "400" in client.get("/openapi.json").json()["paths"]["/jobs"]["post"]["responses"]
