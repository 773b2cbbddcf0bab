"""The Stage I/II estimate of a snapshot on the compiled path, read in one compiled call.

An estimate without the refinement (stages ``"ls"`` and ``"iv"``, and every estimate with
``refine=None``) is solved when it is read: the weighted sums of the unfinished block's rows
(:func:`~online_wiener.online.rowkernels._sums_at`, from the block's copies of its sums), the
Stage I sums with them and with those of a block whose folds are still due, their solve
(24)/(36), and the Stage II solve (48) with that ``theta``.  :func:`read` makes them in one
compiled call from what the snapshot captured, by the block steps' own compiled kernels
(:mod:`~online_wiener.online.sums`: the combination of a block's sums with the information sums,
the LU solve, the Gauss-Jordan covariance; :func:`~online_wiener.online.stage2._point`) in the
order the block steps fold: a snapshot whose rows a block step folds next reads the estimate that
step solves, to the bit.  Through one compiled call each and Python between them (the views of
the reference path, :class:`~online_wiener.online.stage1.InformationView` and
:class:`~online_wiener.online.stage2.Stage2View`), reading ``est.model`` cost 17-22 us, six to ten
times an update; in one call 9-11 us.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable

import numpy as np

from .. import kernels
from ..linalg import STAGE2_MAX_COND
from .rowkernels import _accumulate, _mirror, _sums_at, block_offsets, block_views, sum_offsets
from .stage2 import _point, _theta2
from .sums import _combine, _decayed, _equilibrated, _gauss_jordan, _inverse_diag, _sandwich_diag, _solve

__all__ = ["Read", "read"]

_EMPTY2 = np.empty((0, 0))
_EMPTY1 = np.empty(0)


class Read:
    """What :func:`read` gives, each part taken from the kernel's one array when asked for:
    :attr:`theta`, :attr:`d`, :attr:`gamma`, :attr:`d2`, :attr:`vec`."""

    __slots__ = ("_out", "_solved", "_fallback", "_p", "_r")

    def __init__(self, out: np.ndarray, solved: int, fallback: np.ndarray, p: int, r: int) -> None:
        self._out, self._solved, self._fallback, self._p, self._r = out, solved, fallback, p, r

    @property
    def theta(self) -> np.ndarray:
        """The Stage I ``theta`` (the estimate of the last block when the sums are not solvable)."""
        return self._out[: self._p] if self._solved & 1 else self._fallback

    @property
    def d(self) -> np.ndarray:
        """``diag(cov) / sigma2`` of :attr:`theta` (inf when not solvable, or not asked for)."""
        return self._out[self._p : 2 * self._p]

    @property
    def gamma(self) -> list[float] | None:
        """Stage II's ``gamma`` of (48), ``gamma_1 = 1`` in place (``None``: no Stage II, or not
        solvable: then ``gamma`` is read off :attr:`theta`, (20)/(38))."""
        if not self._solved & 2:
            return None
        o = 2 * self._p
        t = self._out[o : o + self._r].tolist()
        return [t[0], 1.0] + t[1:]

    @property
    def d2(self) -> np.ndarray | None:
        """``diag(cov) / sigma2`` of Stage II's ``(gamma_0, gamma_2..gamma_r)`` (``None`` as :attr:`gamma`)."""
        o = 2 * self._p + self._r
        return self._out[o : o + self._r] if self._solved & 2 else None

    @property
    def vec(self) -> np.ndarray | None:
        """``[a, b, gamma]`` with Stage II's ``gamma``, all finite (``None``: not so)."""
        return self._out[2 * self._p + 2 * self._r :] if self._solved & 4 else None


def _read(G: np.ndarray, h: np.ndarray, Szz: np.ndarray, G0: np.ndarray, fallback: np.ndarray, sym: bool,
          due1: bool, due2: bool, due: np.ndarray, due_decay: float, buf: np.ndarray, K: int, m: int, lam: float,
          iv_rows: bool, decay: float, has2: bool, G2: np.ndarray, S2: np.ndarray, na: int, nb: int, r: int,
          max_cond: float, se: bool) -> tuple[np.ndarray, int]:
    """``(out, solved)`` of a snapshot (:func:`read`): ``out = [theta, d, theta_2, d_2, a, b, gamma]``;
    bit 0 of ``solved`` set when Stage I is solved (else ``theta`` is ``fallback``'s), bit 1 when
    Stage II is, bit 2 when then ``a, b, gamma`` (``gamma_1 = 1``) are all finite.

    The sums of the first ``m`` rows of the block's buffer ``buf`` (``K`` rows,
    :func:`~online_wiener.online.rowkernels.block_views`) from their copies, as
    :meth:`~online_wiener.online.lags.BlockRows.sums_of` makes them; Stage I: ``G, h`` (``Szz``;
    ``sym``: LS, ``Szz`` empty) with the due block's sums ``due`` (when ``due1``) and then those
    rows', solved (with ``se``: and the covariance of :func:`_inverse_diag`); Stage II
    (``has2``): ``G2, S2`` with the due block's (``due2``) and the rows', then :func:`_theta2`
    (with ``se``, :func:`_point`)."""
    p = G.shape[0]
    q2 = G2.shape[1] if has2 else r * (na + 1) + na + nb + 1
    X, Z, Y, Q2, Z2, _, ck = block_views(buf, K, p, q2, r)
    offs = sum_offsets(p, q2, r)
    oT, ot = (offs[0], offs[1]) if sym else (offs[3], offs[4])
    cur = np.empty(offs[8])
    if m:
        _sums_at(cur, ck, X, Z, Y, Q2, Z2, m, lam, iv_rows)
        _mirror(cur, p, q2, r)
    Gn, hn, Sn = G, h, Szz
    for k in range(2):
        if due1 if k == 0 else m > 0:
            acc = due if k == 0 else cur
            dec = due_decay if k == 0 else decay
            Gn, hn = _combine(Gn, hn, G0, fallback, acc, oT, ot, dec, sym)
            if se and not sym:
                Sn = _decayed(Sn, acc, offs[5], dec)
    nab = na + nb
    out = np.zeros(2 * p + 2 * r + nab + r + 1)
    x, solved = _solve(Gn, hn)
    for i in range(p):
        out[i] = x[i] if solved else fallback[i]
        out[p + i] = np.inf
    if se and solved:
        dd, ok = _inverse_diag(Gn, Sn)
        if ok:
            for i in range(p):
                out[p + i] = dd[i]
    solved2 = False
    if has2:
        G2n, S2n = G2, S2
        for k in range(2):
            if due2 if k == 0 else m > 0:
                acc = due if k == 0 else cur
                dec = due_decay if k == 0 else decay
                G2n = _decayed(G2n, acc, offs[6], dec)
                if se:
                    S2n = _decayed(S2n, acc, offs[7], dec)
        theta = out[:p]
        if se:
            theta2, solved2, d2 = _point(G2n, S2n, theta, na, nb, r, max_cond)
            for i in range(r):
                out[2 * p + r + i] = d2[i]
        else:
            theta2, solved2, _ = _theta2(G2n, theta, na, nb, r, max_cond)
        for i in range(r):
            out[2 * p + i] = theta2[i]
    fin = False
    if solved2:
        o = 2 * p + 2 * r
        for i in range(nab):
            out[o + i] = out[i]
        out[o + nab] = theta2[0]
        out[o + nab + 1] = 1.0
        for i in range(1, r):
            out[o + nab + 1 + i] = theta2[i]
        fin = True
        for i in range(o, out.shape[0]):
            fin = fin and math.isfinite(out[i])
    return out, (1 if solved else 0) + (2 if solved2 else 0) + (4 if fin else 0)


@functools.lru_cache(maxsize=1)
def _compiled() -> Callable[..., Any]:
    k = kernels.compile_functions((sum_offsets, block_offsets, block_views, _accumulate, _mirror, _sums_at, _combine,
                                   _decayed, _equilibrated, _gauss_jordan, _sandwich_diag, _solve, _inverse_diag,
                                   _theta2, _point, _read),
                                  inline=frozenset({"sum_offsets", "block_offsets", "_accumulate"}))
    return k["_read"]


def read(se: bool, orders: tuple[int, int, int], m: int,
         cap: tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray], G0: np.ndarray, iv: bool, dfr: Any,
         buf: np.ndarray, K: int, lam: float, iv_rows: bool,
         stage2: tuple[np.ndarray, np.ndarray] | None) -> Read:
    """A snapshot's Stage I/II estimate in one compiled call (``se``: with the covariances).

    ``cap``: ``(G, h, Szz, theta)`` of :meth:`~online_wiener.online.stage1.RLSStage1.capture`
    (IV when ``iv``); ``dfr``: the block whose folds are due (``None``: none); ``buf``: the one
    buffer of the block's rows (:attr:`~online_wiener.online.lags.BlockRows.buf`, ``K`` rows,
    the first ``m`` filled; ``iv_rows``: whether they have instruments); ``lam``: the forgetting
    factor; ``stage2``: ``(G2, S2)`` or ``None``.

    Examples
    --------
    >>> from online_wiener.recursive import OnlineIdentifier
    >>> from online_wiener.systems import generate, paper_system
    >>> d = generate(paper_system(), 1000, sigma=0.01, seed=0)
    >>> est = OnlineIdentifier(2, 2, 5, refine=None).update_many(d.u, d.y)
    >>> est.stage, float(est.model.gamma[1])   # by this call on the compiled path
    ('iv', 1.0)
    """
    na, nb, r = orders
    G, h, Szz, fallback = cap
    sums = None if dfr is None else dfr.sums
    due1 = due2 = False
    due_decay = 1.0
    if sums is not None:
        due1, due2, due_decay = iv and dfr.Z is not None, dfr.Z2 is not None, lam ** dfr.Y.size
    out, solved = _compiled()(
        G, h, _EMPTY2 if Szz is None else Szz, G0, fallback, Szz is None, due1, due2,
        _EMPTY1 if sums is None else sums.acc, due_decay, buf, K, m, lam, iv_rows, lam**m, stage2 is not None,
        _EMPTY2 if stage2 is None else stage2[0], _EMPTY2 if stage2 is None else stage2[1], na, nb, r,
        STAGE2_MAX_COND, se)
    return Read(out, solved, fallback, G.shape[0], r)
