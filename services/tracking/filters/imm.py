"""The batched IMM engine: one IMM (or one plain KF-CV / EKF-CT) per track slot, all at once.

Layout (structure of arrays)
----------------------------
Slots are columns: every quantity is stored component-major with the slot axis last and
contiguous, so that each step is a few dozen numpy operations on rows of length ``k``
(the number of selected slots) and never a Python loop over vehicles:

- ``x``: ``(m, 5, capacity)``, model ``j``'s state ``[x, vx, y, vy, omega]``;
- ``P``: ``(m, 15, capacity)``, the upper triangle of model ``j``'s covariance packed by
  columns: entry ``(r, q)``, ``r <= q``, at ``q (q + 1) / 2 + r``. Column ``q``'s upper part
  is the contiguous block ``[q(q+1)/2, q(q+1)/2 + q]``; storing one triangle keeps every
  covariance exactly symmetric;
- ``mu``, ``cbar``: ``(m, capacity)``, the mode probabilities and the predicted ones.

When the selected slots ``idx`` are a contiguous ascending range the engine works on views
of the storage in place; otherwise it gathers, works, and scatters back. ``idx`` must not
repeat a slot.

One step (the IMM of Bar-Shalom, Li and Kirubarajan), ``M`` row-stochastic
--------------------------------------------------------------------------
Mixing (``predict``)::

    cbar_j = sum_i M_ij mu_i                   omega_ij = M_ij mu_i / cbar_j
    x0_j = sum_i omega_ij x_i                  P0_j = sum_i omega_ij (P_i + (x_i - x0_j)(.)')

For two models, with ``d = x_1 - x_0`` and ``w = omega_1j``:
``x0_j = x_0 + w d`` and ``P0_j = (1 - w) P_0 + w P_1 + w (1 - w) d d'``.

Each model then predicts over its own step ``T`` (``services.tracking.filters.models``), the
CT model with its Jacobian at the mixed prior ``x0_j`` (a fixed-rate CT model, ``"ct@<deg/s>"``,
first sets its turn rate and zeroes its variance). The sparse CV ``F`` is applied entry
by entry; for CT, ``F P F'`` is formed as ``M = F P`` (rows are combinations of the rows of
``P``) and then only the upper triangle of ``M F'``.

Update: ``H`` selects ``x`` and ``y``, so with ``A = P[:, 0]`` and ``B = P[:, 2]`` (the columns
``P H'``), ``S = H P H' + R`` is ``2 x 2`` and inverted in closed form::

    S = [[P00 + R00, P02 + R01], [P02 + R01, P22 + R11]]     y = z - [x0, x2]
    K = [A B] S^-1 = [K0 K1]       x += K y       P -= K0 A' + K1 B'   (= P - K S K')

the last over the upper triangle only (symmetric by construction; PSD to round-off).
``R`` must be positive definite.
Likelihoods in the log domain, ``log L_j = -(y' S^-1 y + log det S)/2 - log(2 pi)``, and
``mu_j = cbar_j L_j / sum_i cbar_i L_i`` evaluated relative to the largest ``log L``.

A missed update (``skip``) keeps the predicted mode probabilities: ``mu <- cbar``.

Parameters per slot (``assign``)
--------------------------------
Every slot runs the bank's ``IMMParams`` unless it is given its own with ``assign``: the
same models, with other noises, transition matrix and prior. The noise variances, ``M`` and
``mu0`` are then read per slot (``(3, k)``, ``(m, m, k)`` and ``(m, k)``) in the same
kernels, so one bank runs many parameter sets side by side, as a grid search over the
parameters does, at the cost of one. A slot allocated or released gets the bank's
parameters back.

Combined quantities: ``estimate`` is the ``mu``-weighted moment match
``x = sum_j mu_j x_j``, ``P = sum_j mu_j (P_j + (x_j - x)(x_j - x)')``. After ``predict`` the
mode probabilities of the prior are ``cbar``, so ``predicted_measurement`` (and the NIS that
``update`` returns) match the predicted measurement density ``sum_j cbar_j N(H x_j, H P_j
H' + R)``: ``zhat = sum_j cbar_j H x_j`` and ``HPH = sum_j cbar_j (H P_j H' + (H x_j - zhat)(.)')``.
Consequence: ``predict`` over ``dt = 0`` leaves the ``cbar``-weighted combination equal to
the previous ``mu``-weighted one (mixing redistributes, it does not move), so
``predict(dt=0)`` then ``skip`` leaves ``estimate``'s ``x`` and ``P`` unchanged while ``mu``
becomes ``mu M``; with a single model it changes nothing at all.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
import numpy.typing as npt

from services.tracking.filters.models import (
    STATE_DIM,
    IMMParams,
    ct_coefficients,
    fixed_turn_rate,
    model_family,
)
from services.tracking.filters.slots import SlotBank, SlotPool
from services.tracking.snapshot import PartState
from shared.arrays import FloatArray, IntArray

__all__ = ["BatchedIMM", "IMMBank", "pack_covariance", "unpack_covariance"]

Selector = slice | IntArray

_LOG_2PI = math.log(2.0 * math.pi)
_NP = STATE_DIM * (STATE_DIM + 1) // 2  # 15 packed entries


def _tri(r: int, q: int) -> int:
    """Packed index of entry ``(r, q)`` of a symmetric ``5 x 5`` matrix."""
    if r > q:
        r, q = q, r
    return q * (q + 1) // 2 + r


# packed position of every (r, q) pair, and the offsets of each column's upper block
_FULL: IntArray = np.array([[_tri(r, q) for q in range(STATE_DIM)] for r in range(STATE_DIM)])
_PAIR_R: IntArray = np.array([r for q in range(STATE_DIM) for r in range(q + 1)])
_PAIR_Q: IntArray = np.array([q for q in range(STATE_DIM) for r in range(q + 1)])
_OFF = [q * (q + 1) // 2 for q in range(STATE_DIM)]
_COL0: IntArray = _FULL[:, 0].copy()  # P[:, 0]: 0, 1, 3, 6, 10
_COL2: IntArray = _FULL[:, 2].copy()  # P[:, 2]: 3, 4, 5, 8, 12
P00, P01, P11, P02, P12, P22, P03, P13, P23, P33, P04, P14, P24, P34, P44 = range(_NP)


def pack_covariance(P: FloatArray) -> FloatArray:
    """Pack covariances ``(k, 5, 5)`` into ``(15, k)`` (upper triangle, symmetrized)."""
    P = np.asarray(P, dtype=float)
    out: FloatArray = 0.5 * (P[:, _PAIR_R, _PAIR_Q] + P[:, _PAIR_Q, _PAIR_R]).T
    return np.ascontiguousarray(out)


def unpack_covariance(Pp: FloatArray) -> FloatArray:
    """Unpack ``(15, k)`` packed covariances into ``(k, 5, 5)``."""
    out: FloatArray = np.ascontiguousarray(Pp[_FULL].transpose(2, 0, 1))
    return out


class IMMBank(Protocol):
    """A bank of 2-D track filters addressed by slot (the batched engine or the reference)."""

    @property
    def params(self) -> IMMParams: ...

    def allocate(self, n: int) -> IntArray: ...

    def release(self, idx: npt.ArrayLike) -> None: ...

    def initiate(self, idx: npt.ArrayLike, x0: FloatArray, P0: FloatArray) -> None: ...

    def predict(self, idx: npt.ArrayLike, dt: npt.ArrayLike) -> None: ...

    def predicted_measurement(self, idx: npt.ArrayLike) -> tuple[FloatArray, FloatArray]: ...

    def update(self, idx: npt.ArrayLike, z: FloatArray, R: FloatArray) -> FloatArray: ...

    def skip(self, idx: npt.ArrayLike) -> None: ...

    def estimate(self, idx: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]: ...

    def model_estimates(self, idx: npt.ArrayLike) -> tuple[FloatArray, FloatArray]: ...


# -- per-model kernels on component-major arrays: x (5, k), P (15, k), dt (k,) -------------


def _add_position_noise(P: FloatArray, t: FloatArray, T: FloatArray) -> None:
    """``P += G q G'`` for the position-velocity blocks of both axes, given ``t = T^2 q``
    (G = [T^2/2, T]' per axis): ``t`` is scaled in place."""
    P[P11] += t
    P[P33] += t
    t *= T
    t *= 0.5
    P[P01] += t
    P[P23] += t
    t *= T
    t *= 0.5
    P[P00] += t
    P[P22] += t


Noise = float | FloatArray  # one variance, or one per selected slot


def _predict_cv(x: FloatArray, P: FloatArray, T: FloatArray, q: Noise) -> None:
    """CV prediction in place (omega and its covariance zeroed where ``T > 0``)."""
    zero = T == 0.0
    any_zero = bool(zero.any())
    x[0:3:2] += T * x[1:4:2]
    T2 = T * T
    # position-velocity blocks (x, vx) and (y, vy), and their cross terms
    t = T * P[P11]
    t += 2.0 * P[P01]
    t *= T
    P[P00] += t
    np.multiply(T, P[P33], out=t)
    t += 2.0 * P[P23]
    t *= T
    P[P22] += t
    np.multiply(T, P[P13], out=t)
    t += P[P03]
    t += P[P12]
    t *= T
    P[P02] += t
    np.multiply(T, P[P13], out=t)
    P[P03] += t
    P[P12] += t
    np.multiply(T, P[P11], out=t)
    P[P01] += t
    np.multiply(T, P[P33], out=t)
    P[P23] += t
    if any_zero:
        keep = zero.astype(float)
        P[P04] += T * P[P14]
        P[P24] += T * P[P34]
        P[P04:] *= keep
        x[4] *= keep
    else:
        P[P04:] = 0.0
        x[4] = 0.0
    # Q = G q G'
    np.multiply(T2, q, out=t)
    _add_position_noise(P, t, T)


def _hold_rate(x: FloatArray, P: FloatArray, T: FloatArray, rate: float) -> None:
    """A fixed-rate CT model's turn rate set, with no variance, where ``T > 0`` (a step of
    zero length stays the identity, as for CV)."""
    if bool((T > 0.0).all()):
        x[4] = rate
        P[P04:] = 0.0
    else:
        live = T > 0.0
        x[4] = np.where(live, rate, x[4])
        P[P04:] *= ~live


def _predict_ct(x: FloatArray, P: FloatArray, T: FloatArray, qa: Noise, qw: Noise) -> None:
    """CT (EKF) prediction in place, Jacobian at the current (mixed) state."""
    vx = x[1]
    vy = x[3]
    s, c, a, b, da, db = ct_coefficients(x[4], T)
    nvx = c * vx
    nvx -= s * vy
    nvy = s * vx
    nvy += c * vy
    f0 = da * vx
    f0 -= db * vy
    f2 = db * vx
    f2 += da * vy
    f1 = -T * nvy
    f3 = T * nvx
    t = a * vx
    t -= b * vy
    x[0] += t
    np.multiply(b, vx, out=t)
    t += a * vy
    x[2] += t
    x[1] = nvx
    x[3] = nvy
    # M = F P (rows), from the full rows of P
    R = P[_FULL]  # (5, 5, k): R[c] is row c of P
    R1 = R[1]
    R3 = R[3]
    R4 = R[4]
    M = np.empty_like(R)
    m0 = M[0]
    np.multiply(a, R1, out=m0)
    m0 += R[0]
    tmp = b * R3
    m0 -= tmp
    np.multiply(f0, R4, out=tmp)
    m0 += tmp
    m1 = M[1]
    np.multiply(c, R1, out=m1)
    np.multiply(s, R3, out=tmp)
    m1 -= tmp
    np.multiply(f1, R4, out=tmp)
    m1 += tmp
    m2 = M[2]
    np.multiply(b, R1, out=m2)
    m2 += R[2]
    np.multiply(a, R3, out=tmp)
    m2 += tmp
    np.multiply(f2, R4, out=tmp)
    m2 += tmp
    m3 = M[3]
    np.multiply(s, R1, out=m3)
    np.multiply(c, R3, out=tmp)
    m3 += tmp
    np.multiply(f3, R4, out=tmp)
    m3 += tmp
    M[4] = R4
    # upper triangle of M F', column by column: P'[r, q] = M[r] . F[q]
    P[P00] = M[0, 0] + a * M[0, 1] - b * M[0, 3] + f0 * M[0, 4]
    o = _OFF[1]
    col = P[o : o + 2]
    np.multiply(c, M[:2, 1], out=col)
    col -= s * M[:2, 3]
    col += f1 * M[:2, 4]
    o = _OFF[2]
    col = P[o : o + 3]
    np.multiply(b, M[:3, 1], out=col)
    col += M[:3, 2]
    col += a * M[:3, 3]
    col += f2 * M[:3, 4]
    o = _OFF[3]
    col = P[o : o + 4]
    np.multiply(s, M[:4, 1], out=col)
    col += c * M[:4, 3]
    col += f3 * M[:4, 4]
    P[_OFF[4] :] = M[:, 4]
    # Q = G diag(qa, qa, qw) G'
    T2 = T * T
    P[P44] += T2 * qw
    _add_position_noise(P, T2 * qa, T)


def _update_model(
    x: FloatArray,
    P: FloatArray,
    z0: FloatArray,
    z1: FloatArray,
    r00: FloatArray,
    r01: FloatArray,
    r11: FloatArray,
) -> FloatArray:
    """KF/EKF update of one model in place; returns its log-likelihood ``(k,)``."""
    A = P[_COL0]
    B = P[_COL2]
    s00 = A[0] + r00
    s01 = A[2] + r01
    s11 = B[2] + r11
    det = s00 * s11
    det -= s01 * s01
    inv = 1.0 / det
    i00 = s11 * inv
    i01 = s01 * inv
    i01 *= -1.0
    i11 = s00 * inv
    y0 = z0 - x[0]
    y1 = z1 - x[2]
    u0 = i00 * y0
    u0 += i01 * y1
    u1 = i01 * y0
    u1 += i11 * y1
    loglik: FloatArray = y0 * u0
    loglik += y1 * u1
    loglik += np.log(det)
    loglik *= -0.5
    loglik -= _LOG_2PI
    x += A * u0
    x += B * u1
    K0 = A * i00
    K0 += B * i01
    K1 = A * i01
    K1 += B * i11
    for q in range(STATE_DIM):
        o = _OFF[q]
        blk = P[o : o + q + 1]
        blk -= K0[: q + 1] * A[q]
        blk -= K1[: q + 1] * B[q]
    return loglik


def _combine_measurement(
    x: FloatArray, P: FloatArray, w: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Weighted moment match in measurement space: ``zx, zy, Sxx, Sxy, Syy`` (each ``(k,)``)."""
    m = x.shape[0]
    if m == 1:
        return x[0, 0], x[0, 2], P[0, P00], P[0, P02], P[0, P22]
    if m == 2:
        w1 = w[1]
        w01 = w[0] * w1
        dx = x[1, 0] - x[0, 0]
        dy = x[1, 2] - x[0, 2]
        zx = x[0, 0] + w1 * dx
        zy = x[0, 2] + w1 * dy
        sxx = P[0, P00] + w1 * (P[1, P00] - P[0, P00]) + w01 * dx * dx
        sxy = P[0, P02] + w1 * (P[1, P02] - P[0, P02]) + w01 * dx * dy
        syy = P[0, P22] + w1 * (P[1, P22] - P[0, P22]) + w01 * dy * dy
        return zx, zy, sxx, sxy, syy
    zx = np.einsum("jk,jk->k", w, x[:, 0])
    zy = np.einsum("jk,jk->k", w, x[:, 2])
    ex = x[:, 0] - zx
    ey = x[:, 2] - zy
    sxx = np.einsum("jk,jk->k", w, P[:, P00] + ex * ex)
    sxy = np.einsum("jk,jk->k", w, P[:, P02] + ex * ey)
    syy = np.einsum("jk,jk->k", w, P[:, P22] + ey * ey)
    return zx, zy, sxx, sxy, syy


def _outer_packed(d: FloatArray, out: FloatArray) -> FloatArray:
    """Packed ``d d'`` of vectors ``d`` ``(5, k)`` into ``out`` ``(15, k)``."""
    for q in range(STATE_DIM):
        o = _OFF[q]
        np.multiply(d[: q + 1], d[q], out=out[o : o + q + 1])
    return out


def _moment_match(x: FloatArray, P: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Weighted moment match of the models: ``x (5, k)``, packed ``P (15, k)``."""
    m = x.shape[0]
    if m == 1:
        return x[0].copy(), P[0].copy()
    if m == 2:
        w1 = w[1]
        d = x[1] - x[0]
        xc = x[0] + w1 * d
        dd = _outer_packed(d, np.empty((_NP, d.shape[1])))
        dd *= w[0] * w1
        dd += P[0]
        dd += w1 * (P[1] - P[0])
        return xc, dd
    xc = np.einsum("jk,jik->ik", w, x)
    Pc = np.zeros((_NP, x.shape[2]))
    tmp = np.empty_like(Pc)
    for j in range(m):
        e = x[j] - xc
        _outer_packed(e, tmp)
        tmp += P[j]
        tmp *= w[j]
        Pc += tmp
    return xc, Pc


class BatchedIMM(SlotBank):
    """IMM CV/CT (or a plain KF-CV / EKF-CT) over many track slots, vectorized."""

    _banked: tuple[str, ...] = ("_x", "_P", "_mu", "_cbar")

    def __init__(self, params: IMMParams, capacity: int = 1024) -> None:
        self._params = params
        self._m = len(params.models)
        self._kinds = [(model_family(k), fixed_turn_rate(k)) for k in params.models]
        self._M: FloatArray = np.array(params.transition, dtype=float)
        self._mu0: FloatArray = np.array(params.mu0, dtype=float)
        self._cbar0: FloatArray = self._mu0 @ self._M
        self._q: FloatArray = _variances(params)
        cap = max(int(capacity), 1)
        m = self._m
        self._x: FloatArray = np.zeros((m, STATE_DIM, cap))
        self._P: FloatArray = np.zeros((m, _NP, cap))
        self._mu: FloatArray = np.zeros((m, cap))
        self._cbar: FloatArray = np.zeros((m, cap))
        self._slots = SlotPool(cap)
        # per-slot parameters, once ``assign`` is used: variances (3, cap), M (m, m, cap)
        # and mu0 (m, cap)
        self._per_slot = False
        self._slot_q: FloatArray = np.zeros((3, 0))
        self._slot_M: FloatArray = np.zeros((m, m, 0))
        self._slot_mu0: FloatArray = np.zeros((m, 0))

    # -- slots ---------------------------------------------------------------------------

    @property
    def params(self) -> IMMParams:
        """The parameters of the filters."""
        return self._params

    def allocate(self, n: int) -> IntArray:
        """Reserve ``n`` free slots (lowest first), with the bank's parameters."""
        idx = super().allocate(n)
        if self._per_slot:
            self._reset_params(idx)
        return idx

    def release(self, idx: npt.ArrayLike) -> None:
        """Free slots for reuse."""
        sel = self._selector(idx)
        self._slots.used[sel] = False
        self._x[:, :, sel] = 0.0
        self._P[:, :, sel] = 0.0
        self._mu[:, sel] = 0.0
        self._cbar[:, sel] = 0.0
        if self._per_slot:
            self._reset_params(sel)

    def assign(self, idx: npt.ArrayLike, params: IMMParams) -> None:
        """Run the slots ``idx`` with ``params`` (the bank's models, other noises, transition
        and prior) from their next ``initiate`` on."""
        if params.models != self._params.models:
            raise ValueError(
                f"assigned parameters must have the bank's models {self._params.models}, "
                f"got {params.models}"
            )
        sel = self._selector(idx)
        if not self._per_slot:
            self._start_per_slot()
        self._slot_q[:, sel] = _variances(params)[:, None]
        self._slot_M[:, :, sel] = np.asarray(params.transition, dtype=float)[:, :, None]
        self._slot_mu0[:, sel] = np.asarray(params.mu0, dtype=float)[:, None]

    def _start_per_slot(self) -> None:
        """Per-slot parameter storage, every slot with the bank's parameters."""
        self._per_slot = True
        self._banked = (*type(self)._banked, "_slot_q", "_slot_M", "_slot_mu0")
        m, cap = self._m, self.capacity
        self._slot_q = np.zeros((3, cap))
        self._slot_M = np.zeros((m, m, cap))
        self._slot_mu0 = np.zeros((m, cap))
        self._reset_params(slice(0, cap))

    def _reset_params(self, sel: Selector | IntArray) -> None:
        self._slot_q[:, sel] = self._q[:, None]
        self._slot_M[:, :, sel] = self._M[:, :, None]
        self._slot_mu0[:, sel] = self._mu0[:, None]

    def _selector(self, idx: npt.ArrayLike) -> Selector:
        """A slice for a contiguous ascending range of slots, else the index array."""
        ix = np.asarray(idx, dtype=np.intp).reshape(-1)
        k = ix.shape[0]
        if k == 0:
            return slice(0, 0)
        lo = int(ix[0])
        hi = int(ix[-1]) + 1
        if hi - lo == k and (k == 1 or bool((np.diff(ix) == 1).all())):
            if lo < 0 or hi > self.capacity:
                raise IndexError("slot index out of range")
            return slice(lo, hi)
        if int(ix.min()) < 0 or int(ix.max()) >= self.capacity:
            raise IndexError("slot index out of range")
        return ix

    @staticmethod
    def _take(a: FloatArray, sel: Selector) -> FloatArray:
        """The selected slots of ``a`` (slot axis last): a view for a slice, else a C copy."""
        if isinstance(sel, slice):
            return a[..., sel]
        out: FloatArray = np.take(a, sel, axis=-1)
        return out

    @staticmethod
    def _count(sel: Selector) -> int:
        if isinstance(sel, slice):
            return int(sel.stop - sel.start)
        return int(sel.shape[0])

    # -- filtering -----------------------------------------------------------------------

    def initiate(self, idx: npt.ArrayLike, x0: FloatArray, P0: FloatArray) -> None:
        """Start tracks: every model gets ``x0 (k, 5)`` and ``P0 (k, 5, 5)``, ``mu = mu0``."""
        sel = self._selector(idx)
        k = self._count(sel)
        x0 = np.asarray(x0, dtype=float)
        P0 = np.asarray(P0, dtype=float)
        if x0.shape != (k, STATE_DIM) or P0.shape != (k, STATE_DIM, STATE_DIM):
            raise ValueError(f"x0 must be ({k}, 5) and P0 ({k}, 5, 5)")
        self._x[:, :, sel] = x0.T[None]
        self._P[:, :, sel] = pack_covariance(P0)[None]
        if self._per_slot:
            mu0 = self._take(self._slot_mu0, sel)
            self._mu[:, sel] = mu0
            self._cbar[:, sel] = np.einsum("ijk,ik->jk", self._take(self._slot_M, sel), mu0)
        else:
            self._mu[:, sel] = self._mu0[:, None]
            self._cbar[:, sel] = self._cbar0[:, None]

    def predict(self, idx: npt.ArrayLike, dt: npt.ArrayLike) -> None:
        """IMM mixing, then each model's prediction over its slot's own step ``dt (k,)``."""
        sel = self._selector(idx)
        k = self._count(sel)
        T = np.ascontiguousarray(dt, dtype=float).reshape(-1)
        if T.shape[0] != k:
            raise ValueError(f"dt must have {k} entries")
        if k == 0:
            return
        if bool((T < 0.0).any()):
            raise ValueError("dt must be >= 0")
        view = isinstance(sel, slice)
        x = self._take(self._x, sel)
        P = self._take(self._P, sel)
        q: FloatArray | list[float] = self._q.tolist()
        M = self._M
        if self._per_slot:
            q = self._take(self._slot_q, sel)
            M = self._take(self._slot_M, sel)
        if self._m > 1:
            mu = self._take(self._mu, sel)
            cbar = np.einsum("ijk,ik->jk", M, mu) if M.ndim == 3 else M.T @ mu
            self._cbar[:, sel] = cbar
            self._mix(x, P, mu, cbar, M)
        q_cv, q_ct, q_w = q[0], q[1], q[2]
        for j, (kind, rate) in enumerate(self._kinds):
            if kind == "cv":
                _predict_cv(x[j], P[j], T, q_cv)
            elif rate is None:
                _predict_ct(x[j], P[j], T, q_ct, q_w)
            else:  # the turn rate held: set, certain, and never moved by an update
                _hold_rate(x[j], P[j], T, rate)
                _predict_ct(x[j], P[j], T, q_ct, 0.0)
        if not view:
            self._x[:, :, sel] = x
            self._P[:, :, sel] = P

    def _mix(
        self, x: FloatArray, P: FloatArray, mu: FloatArray, cbar: FloatArray, M: FloatArray
    ) -> None:
        """Replace each model's state by its mixed initial condition, in place (``M`` is
        ``(m, m)``, or ``(m, m, k)`` per slot)."""
        if self._m == 2:
            # weight of the other model in each model's mixed state
            w10 = np.divide(M[1, 0] * mu[1], cbar[0], out=np.zeros_like(cbar[0]), where=cbar[0] > 0)
            w01 = np.divide(M[0, 1] * mu[0], cbar[1], out=np.zeros_like(cbar[1]), where=cbar[1] > 0)
            d = x[1] - x[0]
            x[0] += w10 * d
            x[1] -= w01 * d
            DP = P[1] - P[0]
            dd = _outer_packed(d, np.empty_like(DP))
            tmp = np.multiply(DP, w10, out=np.empty_like(DP))
            P[0] += tmp
            np.multiply(DP, w01, out=tmp)
            P[1] -= tmp
            g = w10 - w10 * w10
            np.multiply(dd, g, out=tmp)
            P[0] += tmp
            np.subtract(w01, w01 * w01, out=g)
            dd *= g
            P[1] += dd
            return
        m = self._m
        with np.errstate(divide="ignore", invalid="ignore"):
            Mk = M if M.ndim == 3 else M[:, :, None]
            omega = Mk * mu[:, None, :] / cbar[None, :, :]
        bad = ~np.isfinite(omega)
        if bad.any():
            omega = np.where(bad, np.eye(m)[:, :, None], omega)
        xs = np.einsum("ijk,isk->jsk", omega, x)
        Ps = np.zeros_like(P)
        tmp = np.empty_like(P[0])
        for j in range(m):
            for i in range(m):
                _outer_packed(x[i] - xs[j], tmp)
                tmp += P[i]
                tmp *= omega[i, j]
                Ps[j] += tmp
        x[...] = xs
        P[...] = Ps

    def predicted_measurement(self, idx: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Combined (``cbar``-weighted) predicted position ``(k, 2)`` and ``HPH'`` ``(k, 2, 2)``."""
        sel = self._selector(idx)
        zx, zy, sxx, sxy, syy = _combine_measurement(
            self._take(self._x, sel), self._take(self._P, sel), self._take(self._cbar, sel)
        )
        k = self._count(sel)
        zhat = np.empty((k, 2))
        zhat[:, 0] = zx
        zhat[:, 1] = zy
        S = np.empty((k, 2, 2))
        S[:, 0, 0] = sxx
        S[:, 0, 1] = S[:, 1, 0] = sxy
        S[:, 1, 1] = syy
        return zhat, S

    def update(self, idx: npt.ArrayLike, z: FloatArray, R: FloatArray) -> FloatArray:
        """Update with positions ``z (k, 2)``, covariances ``R (k, 2, 2)``; NIS ``(k,)``."""
        sel = self._selector(idx)
        k = self._count(sel)
        z = np.asarray(z, dtype=float)
        R = np.asarray(R, dtype=float)
        if z.shape != (k, 2) or R.shape != (k, 2, 2):
            raise ValueError(f"z must be ({k}, 2) and R ({k}, 2, 2)")
        if k == 0:
            return np.zeros(0)
        view = isinstance(sel, slice)
        x = self._take(self._x, sel)
        P = self._take(self._P, sel)
        cbar = self._take(self._cbar, sel)
        z0 = np.ascontiguousarray(z[:, 0])
        z1 = np.ascontiguousarray(z[:, 1])
        r00 = np.ascontiguousarray(R[:, 0, 0])
        r01 = 0.5 * (R[:, 0, 1] + R[:, 1, 0])
        r11 = np.ascontiguousarray(R[:, 1, 1])
        # NIS of the combined prediction
        zx, zy, sxx, sxy, syy = _combine_measurement(x, P, cbar)
        ex = z0 - zx
        ey = z1 - zy
        sxx = sxx + r00
        sxy = sxy + r01
        syy = syy + r11
        nis = syy * ex * ex
        nis -= 2.0 * sxy * ex * ey
        nis += sxx * ey * ey
        nis /= sxx * syy - sxy * sxy
        m = self._m
        logl = np.empty((m, k))
        for j in range(m):
            logl[j] = _update_model(x[j], P[j], z0, z1, r00, r01, r11)
        if m > 1:
            self._mu[:, sel] = _mode_probabilities(cbar, logl)
        if not view:
            self._x[:, :, sel] = x
            self._P[:, :, sel] = P
        return nis

    def skip(self, idx: npt.ArrayLike) -> None:
        """A missed update: the mode probabilities become the predicted ones (``mu <- cbar``)."""
        sel = self._selector(idx)
        self._mu[:, sel] = self._cbar[:, sel]

    def estimate(self, idx: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Combined estimate: ``x (k, 5)``, ``P (k, 5, 5)`` and ``mu (k, m)``."""
        sel = self._selector(idx)
        mu = self._take(self._mu, sel)
        xc, Pc = _moment_match(self._take(self._x, sel), self._take(self._P, sel), mu)
        return np.ascontiguousarray(xc.T), unpack_covariance(Pc), np.ascontiguousarray(mu.T)

    def model_estimates(self, idx: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Each model's state ``(k, m, 5)`` and covariance ``(k, m, 5, 5)``."""
        sel = self._selector(idx)
        x = np.ascontiguousarray(self._x[:, :, sel].transpose(2, 0, 1))
        P = np.ascontiguousarray(self._P[:, :, sel][:, _FULL].transpose(3, 0, 1, 2))
        return x, P

    def mode_probabilities(self, idx: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``mu (k, m)`` and the predicted ``cbar (k, m)`` of the last prediction."""
        sel = self._selector(idx)
        return (
            np.ascontiguousarray(self._mu[:, sel].T),
            np.ascontiguousarray(self._cbar[:, sel].T),
        )

    def export_state(self) -> PartState:
        """The used slots and their states and mode probabilities, for a snapshot."""
        slots = np.flatnonzero(self._slots.used)
        arrays = {
            "slots": slots,
            "x": self._x[..., slots],
            "P": self._P[..., slots],
            "mu": self._mu[:, slots],
            "cbar": self._cbar[:, slots],
        }
        if self._per_slot:
            arrays |= {
                "slot_q": self._slot_q[:, slots],
                "slot_M": self._slot_M[..., slots],
                "slot_mu0": self._slot_mu0[:, slots],
            }
        return PartState(meta={"capacity": self.capacity}, arrays=arrays)

    def import_state(self, state: PartState) -> None:
        """Replace every slot by those of ``export_state`` (the storage resized to match)."""
        pool = SlotPool(int(state.meta["capacity"]))
        cap, m = pool.capacity, self._m
        slots = np.asarray(state.arrays["slots"], dtype=np.intp)
        x, P = np.zeros((m, STATE_DIM, cap)), np.zeros((m, _NP, cap))
        mu, cbar = np.zeros((m, cap)), np.zeros((m, cap))
        pool.used[slots] = True
        x[..., slots] = state.arrays["x"]
        P[..., slots] = state.arrays["P"]
        mu[:, slots] = state.arrays["mu"]
        cbar[:, slots] = state.arrays["cbar"]
        self._slots, self._x, self._P, self._mu, self._cbar = pool, x, P, mu, cbar
        self._per_slot = False
        self._banked = type(self)._banked
        if "slot_q" in state.arrays:
            self._start_per_slot()
            self._slot_q[:, slots] = state.arrays["slot_q"]
            self._slot_M[..., slots] = state.arrays["slot_M"]
            self._slot_mu0[:, slots] = state.arrays["slot_mu0"]


def _variances(params: IMMParams) -> FloatArray:
    """The process noise variances ``[CV acceleration, CT acceleration, turn rate]``."""
    return np.array([params.sigma_cv_mps2, params.sigma_ct_mps2, params.sigma_omega_radps2]) ** 2


def _mode_probabilities(cbar: FloatArray, logl: FloatArray) -> FloatArray:
    """``mu_j = cbar_j L_j / sum_i cbar_i L_i`` from log-likelihoods ``(m, k)``, safely."""
    if logl.shape[0] == 2:
        lam = logl[0] - logl[1]
        e = np.exp(-np.abs(lam))
        pos = lam >= 0.0
        n0 = np.where(pos, cbar[0], cbar[0] * e)
        n1 = np.where(pos, cbar[1] * e, cbar[1])
        tot = n0 + n1
        mu = np.empty_like(cbar)
        np.divide(n0, tot, out=mu[0])
        np.divide(n1, tot, out=mu[1])
    else:
        with np.errstate(divide="ignore"):
            lw = np.log(cbar) + logl
        lw -= lw.max(axis=0)
        mu = np.exp(lw)
        tot = mu.sum(axis=0)
        mu /= tot
    bad = ~(tot > 0.0)
    if bad.any():
        mu[:, bad] = cbar[:, bad]
    return mu
