"""The NGSI-LD query language (``q``) over keyValues entities."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.api.ngsi_query import QueryError, compile_query
from services.api.routes import Q_PATTERN

SPOTS = [
    {"id": "a", "status": "free", "category": ["onStreet", "forDisabled"], "n": 3},
    {"id": "b", "status": "occupied", "category": ["onStreet"], "n": 10},
    {"id": "c", "status": "closed", "n": 20.5, "location": {"type": "Point"}},
    {"id": "d", "status": "free", "flag": True},
]


def ids(q: str) -> list[str]:
    match = compile_query(q)
    return [e["id"] for e in SPOTS if match(e)]


@pytest.mark.parametrize(
    ("q", "expected"),
    [
        ('status=="free"', ["a", "d"]),
        ("status==free", ["a", "d"]),
        ('status!="free"', ["b", "c"]),
        ('status=="free","closed"', ["a", "c", "d"]),
        ("n>3", ["b", "c"]),
        ("n>=3", ["a", "b", "c"]),
        ("n<10", ["a"]),
        ("n==3..10", ["a", "b"]),
        ("n!=3..10", ["c"]),
        ('category=="forDisabled"', ["a"]),
        ("flag==true", ["d"]),
        ("location", ["c"]),
        ('location.type=="Point"', ["c"]),
        ('status=="free";n>1', ["a"]),
        ('status=="closed"|n<5', ["a", "c"]),
        ('status=="occupied"|status=="free";flag==true', ["b", "d"]),  # ; binds tighter
        ('(status=="occupied"|status=="free");flag==true', ["d"]),
        ('n>"3"', []),  # a number is never compared with a string
        (' status == "free" ', ["a", "d"]),
    ],
)
def test_queries_select_what_the_language_says(q: str, expected: list[str]) -> None:
    assert ids(q) == expected


@pytest.mark.parametrize(
    "q",
    ["", "status==", '=="free"', 'status~="fr.*"', "(status==free", "status==free)", "a[b]==1"],
)
def test_what_it_cannot_read_is_refused(q: str) -> None:
    with pytest.raises(QueryError):
        compile_query(q)


def test_deep_nesting_is_refused_not_a_crash() -> None:
    with pytest.raises(QueryError):
        compile_query("(" * 5000 + "status" + ")" * 5000)
    assert ids("(" * 16 + 'status=="free"' + ")" * 16) == ["a", "d"]


@given(st.text(alphabet='status=!<>;|()",.0123456789 freetrueabc~[]', max_size=60))
def test_any_text_is_a_query_or_a_refusal_never_a_crash(q: str) -> None:
    try:
        match = compile_query(q)
    except QueryError:
        return
    for e in SPOTS:
        assert isinstance(match(e), bool)


@settings(max_examples=25)  # each generated query costs about 70 ms
@given(st.from_regex(Q_PATTERN, fullmatch=True))
def test_every_query_of_the_documented_pattern_parses(q: str) -> None:
    """The API checks ``q`` against the pattern its OpenAPI states, then parses it: no
    query the schema allows may fail to parse."""
    match = compile_query(q)
    for e in SPOTS:
        assert isinstance(match(e), bool)
