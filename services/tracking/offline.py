"""Offline tracking: a file of RSSI reports in, a file of track estimates out.

Input lines are RSSI reports in the wire format, one JSON object a line; trace files
(a header line, then ``{"t_ms", "kind", "payload"}`` records) are read too, taking the
``rssi`` records and skipping the rest. A malformed line is reported with its line number
and reason and skipped; the lines around it are unaffected. Consecutive reports within
``batch_ms`` of each other are stepped as one batch, as the tracking service does.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any, Protocol, cast, get_args

import numpy as np
import orjson

from services.tracking.config import Motion, Positioning, RoadMode, TrackerConfig
from services.tracking.tracker import Tracker
from shared.contracts import ContractError, GroundTruth, RssiReport, encode, validate
from shared.site import Site

__all__ = ["OfflineError", "iter_reports", "score_tracks", "track_file"]

MAX_LINE_BYTES = 1 << 20


class OfflineError(RuntimeError):
    """The input or output file cannot be used at all."""


class ErrorSink(Protocol):
    def print(self, *objects: Any, **options: Any) -> None: ...


def iter_reports(
    path: Path,
    refused: Counter[str],
    errors: ErrorSink | None,
    read_bytes: Callable[[int], None] | None = None,
) -> Iterator[RssiReport]:
    """Yield the valid RSSI reports of a file, reporting each bad line once.

    ``read_bytes`` is told the size of every line read (for a progress display).
    """
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise OfflineError(f"cannot read {path}: {exc}") from exc
    with fh:
        for lineno, line in enumerate(fh, start=1):
            if read_bytes is not None:
                read_bytes(len(line))
            if not line.strip():
                continue
            try:
                if len(line) > MAX_LINE_BYTES:
                    raise ContractError("oversized", f"{len(line)} bytes")
                try:
                    raw = orjson.loads(line)
                except orjson.JSONDecodeError as exc:
                    raise ContractError("malformed_json", str(exc)) from exc
                if isinstance(raw, dict) and raw.get("format") == "parkwise-trace":
                    continue
                if isinstance(raw, dict) and "kind" in raw and "payload" in raw:
                    if raw["kind"] != "rssi":
                        continue
                    raw = raw["payload"]
                yield validate(RssiReport, raw)
            except ContractError as exc:
                refused[exc.reason] += 1
                if errors is not None:
                    errors.print(
                        f"{path}:{lineno}: {exc.reason}: {exc.detail}",
                        markup=False,
                        soft_wrap=True,
                        highlight=False,
                    )


def track_file(
    site: Site,
    reports: Path,
    out: Path,
    *,
    positioning: str = "ml",
    road: str = "road-ml",
    motion: str = "kf1d",
    strongest_k: int | None = None,
    batch_ms: int = 50,
    self_calibrate: bool = True,
    errors: ErrorSink | None = None,
    config: TrackerConfig | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, int]:
    """Track every report of ``reports`` and write one estimate per processed report.

    ``progress`` is told, after each batch, how many bytes of ``reports`` were read.
    """
    base = config or TrackerConfig()
    for value, allowed, what in (
        (positioning, get_args(Positioning), "positioning"),
        (road, get_args(RoadMode), "road mode"),
        (motion, get_args(Motion), "motion model"),
    ):
        if value not in allowed:
            raise OfflineError(f"unknown {what} {value!r}: one of {', '.join(allowed)}")
    try:
        cfg = replace(
            base,
            positioning=cast(Positioning, positioning),
            road=cast(RoadMode, road),
            motion=cast(Motion, motion),
            strongest_k=strongest_k,
            self_calibrate=self_calibrate,
        )
    except ValueError as exc:
        raise OfflineError(str(exc)) from exc
    tracker = Tracker(site, cfg)
    refused: Counter[str] = Counter()
    written = 0
    read = 0
    try:
        fh = out.open("wb")
    except OSError as exc:
        raise OfflineError(f"cannot write {out}: {exc}") from exc
    done = 0

    def count(n: int) -> None:
        nonlocal done
        done += n

    with fh:
        batch: list[RssiReport] = []

        def flush() -> int:
            n = 0
            for est in tracker.step(batch):
                fh.write(encode(est) + b"\n")
                n += 1
            batch.clear()
            if progress is not None:
                progress(done)
            return n

        for rep in iter_reports(reports, refused, errors, count):
            read += 1
            if batch and (abs(rep.ts_ms - batch[0].ts_ms) >= batch_ms or len(batch) >= 4096):
                written += flush()
            batch.append(rep)
        if batch:
            written += flush()
    summary = {"reports": read, "estimates": written, "refused_lines": sum(refused.values())}
    summary.update({f"refused_{k}": v for k, v in sorted(refused.items())})
    summary.update({k: v for k, v in sorted(tracker.counters.items()) if k != "reports"})
    return summary


def score_tracks(trace: Path, tracks: Path) -> dict[str, float]:
    """Position error of track estimates against the ground truth of a trace."""
    truth: dict[tuple[str, int], tuple[float, float]] = {}
    with trace.open("rb") as fh:
        for line in fh:
            raw = orjson.loads(line)
            if raw.get("kind") == "truth":
                g = GroundTruth.model_validate(raw["payload"])
                truth[(g.vehicle, g.ts_ms)] = (g.x_m, g.y_m)
    errs = []
    with tracks.open("rb") as fh:
        for line in fh:
            e = orjson.loads(line)
            t = truth.get((e["vehicle"], e["ts_ms"]))
            if t is not None:
                errs.append(float(np.hypot(e["x_m"] - t[0], e["y_m"] - t[1])))
    if not errs:
        return {"estimates_scored": 0}
    a = np.asarray(errs)
    return {
        "estimates_scored": float(len(a)),
        "mean_error_m": round(float(a.mean()), 3),
        "rmse_m": round(float(np.sqrt(np.mean(a**2))), 3),
        "p95_error_m": round(float(np.percentile(a, 95)), 3),
    }
