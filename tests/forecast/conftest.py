"""Fixtures of the forecast tests: the Dresden archive of the repository and small series."""

from __future__ import annotations

import numpy as np
import pytest

from services.forecast.data import DRESDEN, CarparkData, load_carparks
from services.forecast.faults import FaultReport, detect_faults

# car parks with a clear daily cycle and few faults, for the slices of real data
STEADY = (
    "dresden-parken-Altmarkt-Galerie",
    "dresden-parken-Centrum-Galerie",
    "dresden-parken-Frauenkirche-Neumarkt",
    "dresden-parken-Semperoper",
    "dresden-parken-Schiessgasse",
    "dresden-parken-Wohrl-Florentinum",
)


@pytest.fixture(scope="session")
def dresden() -> CarparkData:
    """All of ``data/dresden-carparks`` (33 places, 2025-03-01 .. 2026-05-31)."""
    return load_carparks(DRESDEN / "meta.csv", DRESDEN / "free_15min.csv.gz")


@pytest.fixture(scope="session")
def dresden_faults(dresden: CarparkData) -> FaultReport:
    return detect_faults(dresden)


def carparks(
    free: np.ndarray, capacity: list[float], start: str = "2026-01-05T00:00"
) -> CarparkData:
    """A small data set: ``free`` is ``(T, P)``, 15-minute slots from ``start`` (UTC)."""
    free = np.asarray(free, dtype=float).reshape(len(free), -1)
    n_places = free.shape[1]
    slots = np.datetime64(start, "s") + np.arange(len(free)) * np.timedelta64(900, "s")
    return CarparkData(
        place_ids=tuple(f"p{i}" for i in range(n_places)),
        names=tuple(f"place {i}" for i in range(n_places)),
        capacity=np.array(capacity, dtype=float),
        slots=slots,
        free=free,
        step_s=900,
    )


def window(data: CarparkData, first: str, last: str) -> CarparkData:
    """The slots from ``first`` (included) to ``last`` (excluded), UTC."""
    a = data.index_of(np.datetime64(first))
    b = data.index_of(np.datetime64(last))
    return data.window(a, b)
