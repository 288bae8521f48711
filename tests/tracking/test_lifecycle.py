"""Track lifecycle: M-of-N confirmation, coasting, deletion, ordering, loss."""

from __future__ import annotations

import pytest

from services.tracking.lifecycle import Lifecycle, LifecycleParams


def test_m_of_n_confirmation() -> None:
    lc = Lifecycle(LifecycleParams(confirm_m=3, confirm_n=5))
    rec = lc.start("car-1", 0, 1000)
    assert rec.status == "tentative"
    lc.record(rec, 2000, accepted=False)
    lc.record(rec, 3000, accepted=True)
    assert rec.status == "tentative"
    lc.record(rec, 4000, accepted=True)
    assert rec.status == "confirmed"
    assert lc.counters["confirmed"] == 1 and lc.counters["gated"] == 1


def test_misses_beyond_the_window_do_not_confirm() -> None:
    lc = Lifecycle(LifecycleParams(confirm_m=3, confirm_n=3))
    rec = lc.start("car-1", 0, 0)
    for t in range(1, 10):
        lc.record(rec, t * 1000, accepted=t % 3 == 0)
    assert rec.status == "tentative"


def test_out_of_order_and_duplicates_are_dropped_and_counted() -> None:
    lc = Lifecycle()
    assert lc.admit("car-1", 5000) == "new"
    rec = lc.start("car-1", 0, 5000)
    assert lc.admit("car-1", 5000) == "out_of_order"
    assert lc.admit("car-1", 4000) == "out_of_order"
    assert lc.admit("car-1", 6000) == "continue"
    assert lc.counters["out_of_order"] == 2
    assert rec.last_ms == 5000


def test_coasting_then_deletion_then_resume() -> None:
    p = LifecycleParams(confirm_m=1, confirm_n=1, coast_after_s=2.0, delete_after_s=10.0)
    lc = Lifecycle(p)
    rec = lc.start("car-1", 0, 0)
    assert rec.status == "confirmed"
    coasting, deleted = lc.silent(1500)
    assert not coasting and not deleted
    coasting, deleted = lc.silent(2500)
    assert [r.vehicle for r in coasting] == ["car-1"] and not deleted
    assert rec.status == "coasting"
    lc.record(rec, 3000, accepted=True)
    assert rec.status == "confirmed"
    _, deleted = lc.silent(13_000)
    assert [r.vehicle for r in deleted] == ["car-1"]
    assert "car-1" not in lc.tracks
    assert lc.admit("car-1", 14_000) == "new"


def test_a_long_gap_starts_a_new_track() -> None:
    lc = Lifecycle(LifecycleParams(max_dt_s=30.0, delete_after_s=120.0))
    lc.start("car-1", 0, 0)
    assert lc.admit("car-1", 31_000) == "new"


def test_loss_after_consecutive_gated_fixes() -> None:
    lc = Lifecycle(LifecycleParams(reinit_after_gated=3))
    rec = lc.start("car-1", 0, 0)
    for t in (1, 2):
        lc.record(rec, t * 1000, accepted=False)
    assert not lc.lost(rec)
    lc.record(rec, 3000, accepted=False)
    assert lc.lost(rec)
    lc.record(rec, 4000, accepted=True)
    assert not lc.lost(rec)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"confirm_m": 0},
        {"confirm_m": 4, "confirm_n": 3},
        {"coast_after_s": 10, "delete_after_s": 5},
        {"gate_nis": 0},
    ],
)
def test_bad_parameters_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        LifecycleParams(**kwargs)  # type: ignore[arg-type]
