"""The key space: builders and parsers round-trip, bad chunks are refused, shards are stable."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.runtime.bus.base import check_key, check_key_expr, intersects, parse_selector
from shared import keys
from shared.keys import KeySpaceError, SiteKeys, shard_of

ids = st.from_regex(r"[A-Za-z0-9_.:-]{1,24}", fullmatch=True)
shards = st.integers(min_value=0, max_value=10_000)
SITE = SiteKeys("uab-campus")
REPO = Path(__file__).resolve().parents[2]


def test_layout_is_the_documented_one() -> None:
    k = SITE
    assert k.rssi_report("obu-17") == "parkwise/uab-campus/field/rssi/obu-17"
    assert k.occupancy_report("S01") == "parkwise/uab-campus/field/occupancy/S01"
    assert k.rssi_frame("obu-17") == "parkwise/uab-campus/field/rssi-frame/obu-17"
    assert k.rssi_frames() == "parkwise/uab-campus/field/rssi-frame/*"
    assert k.measurement_frame(3) == "parkwise/uab-campus/meas/3"
    assert k.measurement("car-17", 4) == "parkwise/uab-campus/meas/3"
    assert k.shard_measurements(3) == "parkwise/uab-campus/meas/3"
    assert k.measurements() == "parkwise/uab-campus/meas/*"
    assert k.occupancy_change("S01") == "parkwise/uab-campus/occupancy/S01"
    assert k.reject("rssi", "unknown_sensor") == "parkwise/uab-campus/reject/rssi/unknown_sensor"
    assert k.track("car-17") == "parkwise/uab-campus/track/car-17"
    assert k.track_frame(3) == "parkwise/uab-campus/tracks/shard-3"
    assert k.track_frames() == "parkwise/uab-campus/tracks/*"
    assert k.spot("P-001") == "parkwise/uab-campus/spot/P-001"
    assert k.zone("Z1") == "parkwise/uab-campus/zone/Z1"
    assert k.panel("PAN-1") == "parkwise/uab-campus/panel/PAN-1"
    assert k.alive("tracking", "shard-0") == "parkwise/uab-campus/alive/tracking/shard-0"
    assert k.alive_watch() == "parkwise/uab-campus/alive/*/*"
    assert k.state("zone", "Z1") == "parkwise/uab-campus/query/state/zone/Z1"
    assert k.state_queryable() == "parkwise/uab-campus/query/state/**"
    assert k.guidance() == "parkwise/uab-campus/query/guidance"
    assert k.operator() == "parkwise/uab-campus/query/operator"


def _all_keys(k: SiteKeys, a: str, b: str, shard: int) -> list[str]:
    return [
        k.rssi_report(a),
        k.rssi_frame(a),
        k.occupancy_report(a),
        k.measurement_frame(shard),
        k.occupancy_change(a),
        k.reject(a, b),
        k.track(a),
        k.spot(a),
        k.zone(a),
        k.panel(a),
        k.alive(a, b),
        k.state(a),
        k.state(a, b),
        k.guidance(),
        k.operator(),
    ]


def _all_subscriptions(k: SiteKeys, a: str, shard: int) -> list[str]:
    return [
        k.everything(),
        k.rssi_reports(),
        k.rssi_frames(),
        k.occupancy_reports(),
        k.field_reports(),
        k.shard_measurements(shard),
        k.measurements(),
        k.occupancy_changes(),
        k.rejects(),
        k.rejects(a),
        k.tracks(),
        k.track_frames(),
        k.spots(),
        k.zones(),
        k.panels(),
        k.alive_watch(),
        k.alive_watch(a),
        k.state_queryable(),
        k.state_queryable(a),
    ]


@given(site=ids, a=ids, b=ids, shard=shards)
def test_every_key_is_concrete_and_every_subscription_is_a_valid_expression(
    site: str, a: str, b: str, shard: int
) -> None:
    k = SiteKeys(site)
    for key in _all_keys(k, a, b, shard):
        assert check_key(key) == key
        assert key.startswith(f"parkwise/{site}/")
    for expr in _all_subscriptions(k, a, shard):
        assert check_key_expr(expr) == expr


@given(site=ids, a=ids, b=ids, shard=shards)
def test_subscriptions_match_their_keys(site: str, a: str, b: str, shard: int) -> None:
    k = SiteKeys(site)
    assert intersects(k.rssi_reports(), k.rssi_report(a))
    assert intersects(k.field_reports(), k.occupancy_report(a))
    assert intersects(k.field_reports(), k.rssi_frame(a))
    assert intersects(k.rssi_frames(), k.rssi_frame(a))
    assert not intersects(k.rssi_reports(), k.rssi_frame(a))
    assert not intersects(k.rssi_frames(), k.rssi_report(a))
    assert intersects(k.shard_measurements(shard), k.measurement_frame(shard))
    assert not intersects(k.shard_measurements(shard + 1), k.measurement_frame(shard))
    assert intersects(k.measurements(), k.measurement_frame(shard))
    assert intersects(k.rejects(), k.reject(a, b))
    assert intersects(k.rejects(a), k.reject(a, b))
    assert intersects(k.alive_watch(a), k.alive(a, b))
    assert intersects(k.state_queryable(), k.state(a))
    assert intersects(k.state_queryable(a), k.state(a, b))
    assert not intersects(k.rssi_reports(), k.occupancy_report(a))
    for key in _all_keys(k, a, b, shard):
        assert intersects(k.everything(), key)


@given(site=ids, a=ids, b=ids, shard=shards)
def test_parsers_take_keys_back_to_their_parts(site: str, a: str, b: str, shard: int) -> None:
    k = SiteKeys(site)
    assert keys.parse_rssi_report(k.rssi_report(a)) == (site, a)
    assert keys.parse_occupancy_report(k.occupancy_report(a)) == (site, a)
    assert keys.parse_rssi_frame(k.rssi_frame(a)) == (site, a)
    assert keys.parse_meas(k.measurement_frame(shard)) == (site, shard)
    assert keys.parse_occupancy_change(k.occupancy_change(a)) == (site, a)
    assert keys.parse_reject(k.reject(a, b)) == (site, a, b)
    assert keys.parse_track(k.track(a)) == (site, a)
    assert keys.parse_spot(k.spot(a)) == (site, a)
    assert keys.parse_zone(k.zone(a)) == (site, a)
    assert keys.parse_panel(k.panel(a)) == (site, a)
    assert keys.parse_alive(k.alive(a, b)) == (site, a, b)
    assert keys.parse_state_query(k.state(a)) == (site, a, None)
    assert keys.parse_state_query(k.state(a, b)) == (site, a, b)
    parsed = keys.parse_meas(k.measurement(a, 7))
    assert parsed.shard == shard_of(a, 7) and parsed.site == site


@pytest.mark.parametrize(
    "bad",
    ["", "a/b", "*", "**", "car*", "$*", "a$b", "a#b", "a?b", "a b", "é", "a\n", "a\x00", "a;b"],
)
def test_bad_chunks_are_refused_everywhere(bad: str) -> None:
    with pytest.raises(KeySpaceError):
        keys.check_chunk(bad)
    with pytest.raises(KeySpaceError):
        SiteKeys(bad)
    with pytest.raises(KeySpaceError):
        SITE.track(bad)
    with pytest.raises(KeySpaceError):
        SITE.measurement(bad, 4)
    with pytest.raises(KeySpaceError):
        SITE.alive("tracking", bad)
    with pytest.raises(KeySpaceError):
        SITE.reject(bad, "schema")
    with pytest.raises(KeySpaceError):
        SITE.state("zone", bad)


def test_refusal_names_the_chunk_and_the_characters() -> None:
    with pytest.raises(KeySpaceError, match=r"vehicle 'car/1\*' has characters .*'\*/'"):
        SITE.track("car/1*")
    with pytest.raises(KeySpaceError, match="station is empty"):
        SITE.rssi_report("")
    with pytest.raises(KeySpaceError, match="must be a str"):
        SITE.track(17)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("parser", "key"),
    [
        (keys.parse_meas, "parkwise/s/meas/03"),
        (keys.parse_meas, "parkwise/s/meas/-1"),
        (keys.parse_meas, "parkwise/s/meas/x"),
        (keys.parse_meas, "parkwise/s/meas"),
        (keys.parse_meas, "parkwise/s/meas/1/car-1"),
        (keys.parse_meas, "other/s/meas/1"),
        (keys.parse_rssi_frame, "parkwise/s/field/rssi/obu-1"),
        (keys.parse_rssi_frame, "parkwise/s/field/rssi-frame/*"),
        (keys.parse_rssi_frame, "parkwise/s/field/rssi-frame/obu-1/x"),
        (keys.parse_rssi_report, "parkwise/s/field/rssi-frame/obu-1"),
        (keys.parse_meas, "parkwise/s/track/car-1"),
        (keys.parse_track, "parkwise/s/track/*"),
        (keys.parse_track, "parkwise/s/track/"),
        (keys.parse_track, "parkwise/*/track/car-1"),
        (keys.parse_rssi_report, "parkwise/s/field/occupancy/S1"),
        (keys.parse_alive, "parkwise/s/alive/tracking"),
        (keys.parse_state_query, "parkwise/s/query/state"),
        (keys.parse_state_query, "parkwise/s/query/state/a/b/c"),
    ],
)
def test_parsers_refuse_other_keys(parser: object, key: str) -> None:
    assert callable(parser)
    with pytest.raises(KeySpaceError):
        parser(key)


def test_shard_of_known_values() -> None:
    # crc32 of the UTF-8 id: these must never change (tracking instances rely on them).
    assert [shard_of("car-17", n) for n in (1, 2, 4, 7, 16)] == [0, 1, 3, 2, 3]
    assert [shard_of("car-1", n) for n in (1, 2, 4, 7, 16)] == [0, 1, 1, 5, 13]
    assert [shard_of("V0001", n) for n in (1, 2, 4, 7, 16)] == [0, 0, 2, 1, 14]


def test_shard_of_is_the_same_in_another_process() -> None:
    ids_ = [f"car-{i}" for i in range(200)]
    here = [shard_of(v, 7) for v in ids_]
    code = (
        "import sys; from shared.keys import shard_of;"
        f"print(','.join(str(shard_of(f'car-{{i}}', 7)) for i in range({len(ids_)})))"
    )
    # A fresh interpreter has a different str-hash salt: only a stable hash agrees.
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        timeout=30,
        env={"PYTHONHASHSEED": "12345", "PATH": ""},
        cwd=str(REPO),
    )
    assert [int(x) for x in out.stdout.strip().split(",")] == here


@pytest.mark.parametrize("n_shards", [2, 3, 8])
def test_shards_are_roughly_balanced(n_shards: int) -> None:
    counts = Counter(shard_of(f"car-{i:05d}", n_shards) for i in range(10_000))
    assert set(counts) == set(range(n_shards))
    expected = 10_000 / n_shards
    for count in counts.values():
        assert abs(count - expected) < 0.1 * expected, counts


@pytest.mark.parametrize("n_shards", [0, -1, 1.5, True, "2"])
def test_shard_count_must_be_a_positive_int(n_shards: object) -> None:
    with pytest.raises(KeySpaceError):
        shard_of("car-1", n_shards)  # type: ignore[arg-type]


def test_selector_builds_and_parses_parameters() -> None:
    sel = keys.selector(SITE.guidance(), {"vehicle": "car-17", "x_m": 12.5, "k": 3})
    assert sel == "parkwise/uab-campus/query/guidance?vehicle=car-17;x_m=12.5;k=3"
    assert parse_selector(sel) == (
        SITE.guidance(),
        {"vehicle": "car-17", "x_m": "12.5", "k": "3"},
    )
    assert keys.selector(SITE.guidance(), {}) == SITE.guidance()
    assert parse_selector("a/b") == ("a/b", {})
    assert parse_selector("a/b?flag;x=1;x=2") == ("a/b", {"flag": "", "x": "1"})


@pytest.mark.parametrize(
    "params",
    [{"a;b": "1"}, {"": "1"}, {"a": "1;b=2"}, {"a": "x#y"}, {"a": float("nan")}, {"a": True}],
)
def test_selector_refuses_bad_parameters(params: dict[str, object]) -> None:
    with pytest.raises(KeySpaceError):
        keys.selector(SITE.guidance(), params)  # type: ignore[arg-type]


@given(
    params=st.dictionaries(
        ids, st.text(st.characters(blacklist_characters=";#", codec="utf-8"), max_size=20)
    )
)
def test_selector_round_trip(params: dict[str, str]) -> None:
    key, parsed = parse_selector(keys.selector(SITE.guidance(), params))
    assert key == SITE.guidance()
    assert parsed == params


def test_candidate_and_snapshot_keys_stay_apart_from_the_owner_tokens() -> None:
    cand = SITE.candidate("tracking", "shard-0", "1765533600000-ab12cd34-tracking-0")
    assert cand == (
        "parkwise/uab-campus/alive/tracking-candidate/shard-0/1765533600000-ab12cd34-tracking-0"
    )
    assert intersects(SITE.candidates("tracking", "shard-0"), cand)
    assert not intersects(SITE.candidates("tracking", "shard-1"), cand)
    assert not intersects(SITE.alive_watch("tracking"), cand)  # a standby is not an owner
    assert not intersects(SITE.alive_watch(), cand)
    assert keys.parse_candidate(cand) == keys.CandidateKey(
        "uab-campus", "tracking", "shard-0", "1765533600000-ab12cd34-tracking-0"
    )
    for bad in [SITE.alive("tracking", "shard-0"), SITE.track("car-1"), cand + "/x"]:
        with pytest.raises(KeySpaceError):
            keys.parse_candidate(bad)
    assert SITE.snapshot("tracking", "shard-0") == "parkwise/uab-campus/snapshot/tracking/shard-0"
    check_key(SITE.snapshot("tracking", "shard-0"))
    check_key_expr(SITE.candidates("tracking", "shard-0"))
    with pytest.raises(KeySpaceError):
        SITE.candidate("tracking", "shard-0", "a/b")
