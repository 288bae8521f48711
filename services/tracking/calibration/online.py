"""The online calibrator: refit the channel from live (estimated position, report) pairs.

The positions come from a channel-insensitive pipeline (``scheduler``). Each ``refit``
fits ``fit.fit_channel`` at the stored positions, then ``rounds`` times re-localizes the
stored reports by maximum likelihood under the fit (``road_ml_fix`` on the estimate's road
with a network, else ``ml_fix``) and refits: coordinate descent on the joint likelihood
of channel and positions. Unheard sensors of a stored report are censored readings (with
``threshold_dbm``), censored at the threshold or, for a report truncated to its ``K``
strongest readings, at its weakest reading (every unheard sensor was below it).

Reach: a fit uses, per report, only the (report, sensor) pairs where the sensor could have
been heard, its mean RSSI under the fit at most ``censor_sigmas`` sigma below the report's
censoring level, i.e. slant distance

    d <= 10 ** ((P0_s - level + censor_sigmas sigma) / (10 max(gamma, 1.5))),

within ``max_censor_radius_m`` (or within a fixed ``censor_radius_m``), found with a k-d
tree over the anchors: a function of position and level only, never of the pair's own
reading, and O(readings within reach) whatever the number of sensors. Before the first
successful refit the reach comes from a quick fit of the heard readings.

A fit is converged when it rests on ``min_readings`` readings, its standard errors are
below ``tol_p0_db`` / ``tol_gamma`` and two successive refits agree within those.

``refit`` is ``adopt(solve())``: ``solve`` computes the fit and changes nothing, so it can
run on a copy (``refit_job``) in another thread or process while reports keep coming;
``adopt`` takes its result over with the same convergence checks.
"""

from __future__ import annotations

import copy
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from services.tracking.calibration.fit import (
    RELOCALIZE_TOL_DB,
    TOBIT_TOL_DB,
    ChannelFit,
    fit_channel,
)
from services.tracking.localization.multilateration import ml_fix, road_ml_fix
from services.tracking.localization.sparse import Readings
from services.tracking.snapshot import PartState
from shared.arrays import FloatArray, IntArray
from shared.roads import RoadNetwork

__all__ = ["OnlineChannelCalibrator"]

CENSOR_SIGMAS = 2.5
MAX_CENSOR_RADIUS_M = 400.0
MIN_RADIUS_GAMMA = 1.5  # the radius of a (wrongly) flat channel stays bounded
AUTO_TRUNCATION_SHARE = 0.1
PAIR_SLACK_M = 10.0  # unheard pairs are searched this much beyond reach, for re-use

_Pairs = tuple[IntArray, IntArray]  # (report, sensor) index pairs


class OnlineChannelCalibrator:
    """Refits the channel from live (estimated position, report) pairs; see the module doc.

    Reports are stored as their heard readings (``Readings``), the last ``capacity`` of
    them. ``censor_radius_m``, ``censor_sigmas`` and ``max_censor_radius_m`` say which
    unheard sensors a fit counts as censored (module doc, "Reach");
    ``max_readings`` is the size at which reports are truncated to their strongest
    readings, ``"auto"`` to detect it, None for reports never truncated.
    """

    def __init__(
        self,
        anchors: npt.ArrayLike,
        h_m: float,
        *,
        p0_dbm: npt.ArrayLike,
        gamma: float,
        sigma_db: float = 5.0,
        network: RoadNetwork | None = None,
        threshold_dbm: float | None = -95.0,
        per_sensor: bool = False,
        offset_prior_db: float | None = None,
        min_distance_m: float = 0.0,
        rounds: int = 1,
        capacity: int = 5000,
        min_readings: int = 2000,
        min_log10_spread: float = 0.1,
        tol_p0_db: float = 0.5,
        tol_gamma: float = 0.05,
        censor_radius_m: float | None = None,
        censor_sigmas: float = CENSOR_SIGMAS,
        max_censor_radius_m: float = MAX_CENSOR_RADIUS_M,
        max_readings: int | Literal["auto"] | None = "auto",
    ) -> None:
        self.anchors = np.asarray(anchors, dtype=float)
        n = self.anchors.shape[0]
        self.h_m = float(h_m)
        self.network = network
        self.threshold_dbm = threshold_dbm
        self.per_sensor = per_sensor
        self.offset_prior_db = offset_prior_db
        self.min_distance_m = float(min_distance_m)
        self.rounds = int(rounds)
        self.capacity = int(capacity)
        self.min_readings = int(min_readings)
        self.min_log10_spread = float(min_log10_spread)
        self.tol_p0_db = float(tol_p0_db)
        self.tol_gamma = float(tol_gamma)
        self.censor_radius_m = censor_radius_m
        self.censor_sigmas = float(censor_sigmas)
        self.max_censor_radius_m = float(max_censor_radius_m)
        self.max_readings = max_readings
        p0 = np.broadcast_to(np.asarray(p0_dbm, dtype=float), (n,))
        base = float(np.mean(p0))
        self._initial = ChannelFit(
            p0_dbm=base,
            gamma=float(gamma),
            sensor_offsets_db=np.asarray(p0 - base, dtype=float) if per_sensor else None,
            sigma_db=float(sigma_db),
            cov=np.diag([np.inf, np.inf]),
            n=0,
        )
        self._fit = self._initial
        self._previous: ChannelFit | None = None
        self._xy = np.empty((0, 2))
        self._stored = Readings.concat([], n)
        self._tree = cKDTree(self.anchors.reshape(-1, 2))
        self._converged = False

    @property
    def fit(self) -> ChannelFit:
        """The current channel: the configured one until the first successful refit."""
        return self._fit

    @property
    def converged(self) -> bool:
        """Whether the current fit is well determined and stable (module doc)."""
        return self._converged

    @property
    def n_reports(self) -> int:
        """Number of stored reports."""
        return int(self._xy.shape[0])

    @property
    def stored(self) -> Readings:
        """The stored reports' readings (oldest first), aligned with ``positions``."""
        return self._stored

    @property
    def positions(self) -> FloatArray:
        """The stored reports' estimated positions (N, 2)."""
        return self._xy.copy()

    def p0_dbm(self) -> FloatArray:
        """Per-sensor P0 (n,) of the current fit."""
        return self._fit.sensor_p0_dbm(self.anchors.shape[0])

    def add(self, xy: npt.ArrayLike, readings: Readings | npt.ArrayLike) -> None:
        """Store reports (``Readings``, or dense ``(N, n)`` RSSI with NaN where unheard) with
        their estimated positions ``xy`` (N, 2); only the last ``capacity`` are kept."""
        n = self.anchors.shape[0]
        p = np.asarray(xy, dtype=float).reshape(-1, 2)
        if isinstance(readings, Readings):
            rd = readings
            if rd.n_sensors != n:
                raise ValueError(f"add: readings of {rd.n_sensors} sensors, the site has {n}")
        else:
            rd = Readings.from_dense(np.asarray(readings, dtype=float).reshape(p.shape[0], n))
        if len(rd) != p.shape[0]:
            raise ValueError(f"add: {p.shape[0]} positions for {len(rd)} reports")
        good = np.flatnonzero(np.all(np.isfinite(p), axis=1))
        xy_all = np.concatenate([self._xy, p[good]])
        stored = Readings.concat([self._stored, rd.take(good)])
        if len(stored) > self.capacity:
            keep = np.arange(len(stored) - self.capacity, len(stored))
            stored, xy_all = stored.take(keep), xy_all[keep]
        self._xy, self._stored = xy_all, stored.trimmed()

    def truncation(self) -> int | None:
        """The report size ``K`` at which reports are truncated to their strongest readings.

        ``max_readings`` if given; with ``"auto"``, the largest number of readings in a
        stored report when at least ``AUTO_TRUNCATION_SHARE`` of the reports (and 20) have
        exactly that many and it is below the sensor count: a natural count distribution
        does not pile up at its maximum, a firmware limit does. None: not truncated.
        """
        if self.max_readings is None:
            return None
        if self.max_readings != "auto":
            return int(self.max_readings)
        counts = np.count_nonzero(self._stored.heard, axis=1)
        if counts.size == 0:
            return None
        k = int(counts.max())
        at = int(np.count_nonzero(counts == k))
        if k >= self.anchors.shape[0] or at < max(20.0, AUTO_TRUNCATION_SHARE * counts.size):
            return None
        return k

    def censor_levels(self) -> FloatArray:
        """Per stored report, the level its unheard sensors are censored at (dBm).

        The detection threshold; for a report truncated to its ``K`` strongest readings
        (``truncation``), its weakest reading if higher: every unheard sensor was below it.
        """
        n_rep = self.n_reports
        if self.threshold_dbm is None:
            return np.full(n_rep, -np.inf)
        level = np.full(n_rep, float(self.threshold_dbm))
        k = self.truncation()
        if k is not None and n_rep:
            heard = self._stored.heard
            full = np.count_nonzero(heard, axis=1) >= k
            weakest = np.min(np.where(heard, self._stored.rssi, np.inf), axis=1)
            level = np.where(full, np.maximum(level, weakest), level)
        return level

    def censor_radii(self, fit: ChannelFit | None = None) -> FloatArray:
        """Per stored report, the horizontal radius (m) beyond which a fit uses no reading.

        ``censor_radius_m`` if set; else the reach (``_inside``) of the strongest sensor
        under ``fit`` (the current one by default). Without a threshold: unbounded.
        """
        n_rep = self.n_reports
        if self.threshold_dbm is None:
            return np.full(n_rep, np.inf)
        if self.censor_radius_m is not None:
            return np.full(n_rep, float(self.censor_radius_m))
        f = self._fit if fit is None else fit
        top = float(np.max(f.sensor_p0_dbm(self.anchors.shape[0]), initial=-np.inf))
        d = self._reach(top - self.censor_levels(), f)
        horiz = np.sqrt(np.maximum(d * d - self.h_m**2, 0.0))
        return np.asarray(np.minimum(horiz, self.max_censor_radius_m), dtype=float)

    def _reach(self, p0_over_level: FloatArray, fit: ChannelFit) -> FloatArray:
        """Slant distance at which the mean falls ``censor_sigmas`` sigma below the level."""
        margin = p0_over_level + self.censor_sigmas * max(fit.sigma_db, 1.0)
        return np.asarray(10.0 ** (margin / (10.0 * max(fit.gamma, MIN_RADIUS_GAMMA))))

    def _inside(
        self, row: IntArray, col: IntArray, horiz: FloatArray, levels: FloatArray, fit: ChannelFit
    ) -> npt.NDArray[np.bool_]:
        """Which (report, sensor) pairs a fit uses: where the sensor could have been heard.

        The mean RSSI of the sensor under ``fit`` at most ``censor_sigmas`` sigma below the
        report's censoring level, within ``max_censor_radius_m`` (or within a fixed
        ``censor_radius_m``): a function of the position and the level, never of the pair's
        own reading, so leaving the rest out biases nothing, or next to nothing where the
        level is a reading (truncated reports; module doc, "Reach").
        """
        if self.censor_radius_m is not None:
            return np.asarray(horiz <= self.censor_radius_m)
        p0 = fit.sensor_p0_dbm(self.anchors.shape[0])
        reach = self._reach(p0[col] - levels[row], fit)
        d2 = horiz * horiz + self.h_m**2
        return np.asarray((d2 <= reach * reach) & (horiz <= self.max_censor_radius_m))

    def _readings(
        self, xy: FloatArray, levels: FloatArray, fit: ChannelFit, unheard: _Pairs | None = None
    ) -> tuple[FloatArray, FloatArray, IntArray, FloatArray]:
        """Distance, RSSI (NaN unheard), sensor and censoring level of each reading used.

        Heard readings and (with a threshold) unheard sensors where they could have been
        heard (``_inside``), none nearer than ``min_distance_m``; without a threshold every
        heard reading. ``unheard``: candidate unheard pairs (``_unheard_within``) if known.
        Work is O(readings within reach), whatever the number of sensors.
        """
        row, col, val = self._stored.flat()
        horiz = np.sqrt(np.sum((xy[row] - self.anchors[col]) ** 2, axis=1))
        keep = horiz >= self.min_distance_m
        if self.threshold_dbm is not None:
            keep &= self._inside(row, col, horiz, levels, fit)
        row, col, val, horiz = row[keep], col[keep], val[keep], horiz[keep]
        if self.threshold_dbm is not None and xy.shape[0]:
            if unheard is None:
                every = np.arange(xy.shape[0], dtype=np.intp)
                unheard = self._unheard_within(every, xy, self.censor_radii(fit))
            c_row, c_col = unheard
            c_horiz = np.sqrt(np.sum((xy[c_row] - self.anchors[c_col]) ** 2, axis=1))
            use = (c_horiz >= self.min_distance_m) & self._inside(
                c_row, c_col, c_horiz, levels, fit
            )
            row = np.concatenate([row, c_row[use]])
            col = np.concatenate([col, c_col[use]])
            val = np.concatenate([val, np.full(int(use.sum()), np.nan)])
            horiz = np.concatenate([horiz, c_horiz[use]])
        d = np.sqrt(horiz**2 + self.h_m**2)
        return d, val, col.astype(np.intp), levels[row]

    def _unheard_within(self, rows: IntArray, xy: FloatArray, radii: FloatArray) -> _Pairs:
        """(report, sensor) pairs, unheard, within ``radii`` of the reports ``rows`` at ``xy``."""
        n = self.anchors.shape[0]
        local, col, _ = self._within(xy, radii)
        row = rows[local]
        h_row, h_col, _ = self._stored.flat()
        heard_key = np.sort(h_row.astype(np.int64) * n + h_col)
        key = row.astype(np.int64) * n + col
        if heard_key.size:
            at = np.minimum(np.searchsorted(heard_key, key), heard_key.size - 1)
            fresh = heard_key[at] != key
        else:
            fresh = np.ones(key.size, dtype=bool)
        return row[fresh], col[fresh]

    def _within(self, xy: FloatArray, radii: FloatArray) -> tuple[IntArray, IntArray, FloatArray]:
        """(report, sensor, horizontal distance) of the pairs within the report's radius."""
        n = self.anchors.shape[0]
        top = float(np.max(radii, initial=0.0))
        lo = np.minimum(self.anchors.min(axis=0), xy.min(axis=0))
        hi = np.maximum(self.anchors.max(axis=0), xy.max(axis=0))
        if top >= float(np.hypot(*(hi - lo))):  # every sensor within reach: all pairs
            row = np.repeat(np.arange(xy.shape[0], dtype=np.intp), n)
            col = np.tile(np.arange(n, dtype=np.intp), xy.shape[0])
        else:  # reports grouped by radius (within 25 %), one k-d tree query per group
            order = np.argsort(radii, kind="stable")
            r_sorted = radii[order]
            rows, cols = [], []
            lo_at = 0
            while lo_at < order.size:
                hi_at = int(np.searchsorted(r_sorted, 1.25 * r_sorted[lo_at], side="right"))
                grp = order[lo_at:hi_at]
                tree = cKDTree(xy[grp])
                pairs = tree.sparse_distance_matrix(
                    self._tree, float(r_sorted[hi_at - 1]), output_type="ndarray"
                )
                rows.append(grp[pairs["i"]])
                cols.append(pairs["j"].astype(np.intp))
                lo_at = hi_at
            row = np.concatenate(rows).astype(np.intp)
            col = np.concatenate(cols)
        horiz = np.sqrt(np.sum((xy[row] - self.anchors[col]) ** 2, axis=1))
        inside = horiz <= radii[row]
        return row[inside], col[inside], horiz[inside]

    def _fit_at(
        self,
        xy: FloatArray,
        levels: FloatArray,
        fit: ChannelFit,
        unheard: _Pairs | None = None,
        tol_db: float = TOBIT_TOL_DB,
    ) -> ChannelFit:
        """Fit from the stored reports with the vehicles at ``xy`` (reach under ``fit``)."""
        d, r, sensor, thr = self._readings(xy, levels, fit, unheard)
        return fit_channel(
            d,
            r,
            sensor if self.per_sensor else None,
            self.anchors.shape[0] if self.per_sensor else None,
            offset_prior_db=self.offset_prior_db,
            threshold_dbm=None if self.threshold_dbm is None else thr,
            min_points=self.min_readings,
            min_log10_spread=self.min_log10_spread,
            tol_db=tol_db,
        )

    def _relocalize(self, fit: ChannelFit) -> FloatArray:
        """Maximum-likelihood positions of the stored reports under ``fit``."""
        p0 = fit.sensor_p0_dbm(self.anchors.shape[0])
        if self.network is not None:
            road = self.network.project(self._xy).road_idx
            rf = road_ml_fix(
                self._stored,
                self.anchors,
                p0,
                fit.gamma,
                fit.sigma_db,
                self.h_m,
                self.network,
                road_idx=road,
                x0=self._xy,
            )
            return np.where(rf.ok[:, None], rf.xy, self._xy)
        f = ml_fix(self._stored, self.anchors, p0, fit.gamma, fit.sigma_db, self.h_m, x0=self._xy)
        return np.where((f.ok & ~f.fallback)[:, None], f.xy, self._xy)

    def _reach_fit(self, levels: FloatArray) -> ChannelFit:
        """The channel a refit's reach is computed with (``censor_radii``).

        The current fit once a refit has succeeded. Before that, not the configured channel
        (3 dB / 0.3 off, it can make the reach several times too wide) but a quick global fit
        of the heard readings alone, restricted by distance to where they are heard with
        probability ~0.99 (``fit_channel`` without unheard readings); the configured
        channel if even that fails.
        """
        if self._fit is not self._initial or self.threshold_dbm is None:
            return self._fit
        row, col, val = self._stored.flat()
        horiz = np.sqrt(np.sum((self._xy[row] - self.anchors[col]) ** 2, axis=1))
        try:
            return fit_channel(
                np.sqrt(horiz**2 + self.h_m**2),
                val,
                threshold_dbm=levels[row],
                min_log10_spread=self.min_log10_spread,
            )
        except ValueError:
            return self._fit

    def refit(self) -> ChannelFit | None:
        """Refit from the stored reports; None (fit unchanged) if the data do not suffice."""
        return self.adopt(self.solve())

    def refit_job(self) -> OnlineChannelCalibrator:
        """This calibrator as it is now, for ``solve`` elsewhere (a thread, a process).

        A shallow copy: it shares the stored reports, which ``add`` replaces and never
        changes in place, so later reports do not reach the copy. Its fit goes back through
        ``adopt`` of this calibrator.
        """
        return copy.copy(self)

    def solve(self) -> ChannelFit | None:
        """The fit ``refit`` would adopt, or None; changes nothing (``refit_job``)."""
        levels = self.censor_levels()
        reach = self._reach_fit(levels)  # the reach of the readings, fixed for the refit
        # the unheard pairs within reach, searched once with some slack (and again only
        # for the reports that re-localization moves further)
        unheard: _Pairs | None = None
        every = np.arange(self.n_reports, dtype=np.intp)
        radii = self.censor_radii(reach) + PAIR_SLACK_M
        if self.threshold_dbm is not None and self.n_reports:
            unheard = self._unheard_within(every, self._xy, radii)
        at = self._xy
        # a fit that only re-localizes the reports need not be as exact (positions move
        # by far less than a millimetre for 0.01 dB)
        tol = [RELOCALIZE_TOL_DB] * self.rounds + [TOBIT_TOL_DB]
        try:
            fit = self._fit_at(self._xy, levels, reach, unheard, tol[0])
            for k in range(self.rounds):
                xy = self._relocalize(fit)
                moved = np.flatnonzero(np.hypot(*(xy - at).T) > PAIR_SLACK_M)
                if unheard is not None and moved.size:
                    still = np.ones(self.n_reports, dtype=bool)
                    still[moved] = False
                    kept = still[unheard[0]]
                    extra = self._unheard_within(moved, xy[moved], radii[moved])
                    unheard = (
                        np.concatenate([unheard[0][kept], extra[0]]),
                        np.concatenate([unheard[1][kept], extra[1]]),
                    )
                    at = at.copy()
                    at[moved] = xy[moved]
                fit = self._fit_at(xy, levels, reach, unheard, tol[k + 1])
        except ValueError:
            return None
        return fit

    def adopt(self, fit: ChannelFit | None) -> ChannelFit | None:
        """Take a fit of ``solve`` as the current one and judge convergence (module doc);
        None (no fit) leaves the fit as it is, not converged. Returns ``fit``."""
        if fit is None:
            self._converged = False
            return None
        self._previous, self._fit = self._fit, fit
        prev = self._previous
        self._converged = bool(
            fit.n >= self.min_readings
            and fit.p0_sd_db < self.tol_p0_db
            and fit.gamma_sd < self.tol_gamma
            and prev is not None
            and prev.n > 0
            and abs(fit.p0_dbm - prev.p0_dbm) < self.tol_p0_db
            and abs(fit.gamma - prev.gamma) < self.tol_gamma
        )
        return fit

    def export_state(self) -> PartState:
        """The current fit and whether it converged, for a snapshot (not the stored reports)."""
        fit = self._fit
        arrays: dict[str, FloatArray] = {"cov": fit.cov}
        if fit.sensor_offsets_db is not None:
            arrays["offsets"] = fit.sensor_offsets_db
        meta: dict[str, Any] = {
            "refitted": fit is not self._initial,
            "p0_dbm": fit.p0_dbm,
            "gamma": fit.gamma,
            "sigma_db": fit.sigma_db,
            "n": fit.n,
            "converged": self._converged,
        }
        return PartState(meta=meta, arrays=arrays)

    def import_state(self, state: PartState) -> None:
        """Go on from ``export_state``'s fit, with no stored reports."""
        meta = state.meta
        if meta["refitted"]:
            offsets = state.arrays.get("offsets")
            self._fit = ChannelFit(
                p0_dbm=float(meta["p0_dbm"]),
                gamma=float(meta["gamma"]),
                sensor_offsets_db=None if offsets is None else np.array(offsets, dtype=float),
                sigma_db=float(meta["sigma_db"]),
                cov=np.array(state.arrays["cov"], dtype=float),
                n=int(meta["n"]),
            )
        else:
            self._fit = self._initial
        self._previous = None
        self._converged = bool(meta["converged"])
