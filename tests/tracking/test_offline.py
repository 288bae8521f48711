"""`parkwise simulate` and `parkwise track`: files in, files out, bad lines never fatal."""

from __future__ import annotations

from pathlib import Path

import orjson
import pytest
from typer.testing import CliRunner

from services.cli import app
from services.tracking.offline import score_tracks

runner = CliRunner()


@pytest.fixture(scope="module")
def trace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "trace.jsonl"
    res = runner.invoke(
        app,
        [
            "simulate",
            "uab-campus",
            "--vehicles",
            "3",
            "--duration",
            "90",
            "--seed",
            "4",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    return out


def _rssi_lines(trace: Path) -> list[bytes]:
    lines = []
    for line in trace.read_bytes().splitlines():
        raw = orjson.loads(line)
        if raw.get("kind") == "rssi":
            lines.append(orjson.dumps(raw["payload"]))
    return lines


def test_track_a_trace_and_score_it(trace: Path, tmp_path: Path) -> None:
    out = tmp_path / "tracks.jsonl"
    res = runner.invoke(app, ["track", "uab-campus", str(trace), "--out", str(out)])
    assert res.exit_code == 0, res.output
    n_reports = len(_rssi_lines(trace))
    estimates = out.read_bytes().splitlines()
    assert 0.9 * n_reports <= len(estimates) <= n_reports
    score = score_tracks(trace, out)
    assert score["estimates_scored"] == len(estimates)
    assert score["mean_error_m"] < 2.5


def test_malformed_lines_are_reported_and_skipped(trace: Path, tmp_path: Path) -> None:
    good = _rssi_lines(trace)
    clean = tmp_path / "clean.jsonl"
    clean.write_bytes(b"\n".join(good) + b"\n")
    bad_lines = [
        b'{"v": 1, "station": "obu-0"',  # truncated
        b"[1, 2, 3]",
        b'{"v": 1, "station": "obu-0", "vehicle": "car-0", "seq": 1, "ts_ms": "soon",'
        b' "readings": []}',
        b'{"v": 1, "station": "obu-0", "vehicle": "car-0", "seq": 1, "ts_ms": 1,'
        b' "readings": [{"sensor": "S01", "rssi_dbm": NaN}]}',
        b"\xff\xfe\x00",
    ]
    mixed = []
    for i, line in enumerate(good):
        mixed.append(line)
        if i % 7 == 3:
            mixed.append(bad_lines[(i // 7) % len(bad_lines)])
    dirty = tmp_path / "dirty.jsonl"
    dirty.write_bytes(b"\n".join(mixed) + b"\n")
    out_clean = tmp_path / "out-clean.jsonl"
    out_dirty = tmp_path / "out-dirty.jsonl"
    r1 = runner.invoke(app, ["track", "uab-campus", str(clean), "--out", str(out_clean)])
    r2 = runner.invoke(app, ["track", "uab-campus", str(dirty), "--out", str(out_dirty)])
    assert r1.exit_code == 0 and r2.exit_code == 0, r2.output
    n_bad = len(mixed) - len(good)
    assert n_bad >= 5
    # the valid lines around the bad ones are untouched
    assert out_clean.read_bytes() == out_dirty.read_bytes()
    # each bad line is named with its line number and a reason
    reported = [ln for ln in r2.output.splitlines() if ln.startswith(f"{dirty}:")]
    assert len(reported) == n_bad
    for ln in reported:
        lineno = int(ln[len(f"{dirty}:") :].split(":")[0])
        assert mixed[lineno - 1] in bad_lines
    assert "malformed_json" in r2.output and "schema" in r2.output


def test_unknown_options_and_missing_files_are_clear_errors(tmp_path: Path) -> None:
    res = runner.invoke(
        app,
        ["track", "uab-campus", str(tmp_path / "none.jsonl"), "--out", str(tmp_path / "o.jsonl")],
    )
    assert res.exit_code == 2 and "cannot read" in res.output
    f = tmp_path / "r.jsonl"
    f.write_text("")
    res = runner.invoke(
        app, ["track", "uab-campus", str(f), "--out", str(tmp_path / "o.jsonl"), "--motion", "warp"]
    )
    assert res.exit_code == 2 and "unknown motion model 'warp'" in res.output
    res = runner.invoke(app, ["track", "nowhere-site", str(f), "--out", str(tmp_path / "o")])
    assert res.exit_code != 0


def test_the_imm_takes_fixed_rate_turn_pairs_from_the_command_line(
    trace: Path, tmp_path: Path
) -> None:
    out = tmp_path / "imm.jsonl"
    args = ["track", "uab-campus", str(trace), "--out", str(out), "--motion", "imm"]
    res = runner.invoke(app, [*args, "--turn-rate", "6", "--turn-rate", "12"])
    assert res.exit_code == 0, res.output
    estimates = [orjson.loads(line) for line in out.read_bytes().splitlines()]
    # six models, reported by family: CV, and CT (the EKF and the four fixed-rate ones)
    assert estimates and all(set(e["model_probs"]) == {"cv", "ct"} for e in estimates)
    assert all(abs(sum(e["model_probs"].values()) - 1.0) < 1e-9 for e in estimates)
    assert estimates[0]["model_probs"]["ct"] == pytest.approx(5 / 6)  # uniform over six
    assert score_tracks(trace, out)["mean_error_m"] < 3.0
    bad = runner.invoke(app, [*args, "--turn-rate", "-3"])
    assert bad.exit_code == 2 and "turn rates must be in (0, 180]" in bad.output
    without_imm = runner.invoke(app, [*args[:5], "--turn-rate", "6"])
    assert without_imm.exit_code == 2 and "--turn-rate needs --motion imm" in without_imm.output
