"""Lag buffers and the one row builder of the online identifier.

:class:`LagBuffers` hold the past samples a row needs: ``y_{i-1}..y_{i-1-na}``,
``u_{i-1}..u_{i-L}`` (``L = nk + nb - 1`` for the input delay ``nk``: the row of ``y_i``
takes ``u_{i-nk}..u_{i-nk-nb+1}``, ``u_i`` itself when ``nk = 0``), the auxiliary output ``s^_{i-1}..`` (34) and, for the paper's Stage
II instruments, ``s~_{i-1}..`` (41).  :class:`AuxiliaryModel` is the linear model ``B/A``
simulated sample by sample for the instruments.  :class:`BlockRows` is the block of rows
not yet folded into the sums, and :meth:`BlockRows.build` the only place rows are made:
the Stage I regressors ``x_i`` (18)-(23), instruments ``z_i`` (35), Stage II rows
``q_i = [W_i, x~_i, y_i]`` (43) and instruments ``z-bar_i`` (44).  It writes ``k``
consecutive rows at once with one gather from the powers of the lagged and new values;
the powers are made by repeated multiplication, the rows by copies and sign changes only,
so a row is the same to the bit however the samples were split into calls.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..errors import ConfigError
from ..model import is_stable, stabilize
from . import rowkernels
from .stage2 import stage2_row_length
from .sums import BlockSums, array_from, compiled_folds

__all__ = ["pows", "LagBuffers", "AuxiliaryModel", "BlockRows"]


def pows(v: float, r: int) -> list[float]:
    """``[v, v^2, .., v^r]`` by repeated multiplication, as :func:`~online_wiener.regressors.powers`."""
    out = [v] * r
    for j in range(1, r):
        out[j] = out[j - 1] * v
    return out


def _floats(value: Any, n: int, what: str) -> list[float]:
    out = [float(x) for x in value]
    if len(out) != n:
        raise ValueError(f"{what} has {len(out)} entries, expected {n}")
    return out


class LagBuffers:
    """Past values, newest first; ``fill`` counts the samples since the last restart.

    One array ``v = [y, u, s, st]`` (``y``, ``u``, ``s``, ``st`` are views of it), shifted in
    place: the compiled per-sample path (:mod:`~online_wiener.online.rowkernels`) works on the
    same array.
    """

    def __init__(self, na: int, nb: int, delay: int = 1) -> None:
        self.na, self.nb, self.delay = na, nb, delay
        self.nu = delay + nb - 1  # past inputs kept
        n1, nu = na + 1, self.nu
        self.v = np.zeros(3 * n1 + nu)
        self.y = self.v[:n1]                          # y_{i-1}..y_{i-1-na}
        self.u = self.v[n1 : n1 + nu]                 # u_{i-1}..u_{i-nk-nb+1}
        self.s = self.v[n1 + nu : 2 * n1 + nu]        # s^_{i-1}..s^_{i-1-na}
        self.st = self.v[2 * n1 + nu :]               # s~_{i-1}..s~_{i-1-na} (Stage II "paper" instruments)
        self.fill = 0

    def restart(self) -> None:
        """Forget the past (a gap or a rejected sample): the next ``max(na, nb)`` samples refill
        the buffers; the auxiliary simulation restarts from rest."""
        self.fill = 0
        self.v[:] = 0.0

    def push(self, y: float, u: float, s: float) -> None:
        """Sample ``i`` (and its ``s^_i``) becomes the newest lag."""
        self.y[1:] = self.y[:-1].copy()
        self.y[0] = y
        self.s[1:] = self.s[:-1].copy()
        self.s[0] = s
        if self.nu:
            self.u[1:] = self.u[:-1].copy()
            self.u[0] = u
        self.fill += 1

    def push_st(self, st: float) -> None:
        """``s~_i`` (41) becomes the newest lag of the paper's Stage II instruments."""
        self.st[1:] = self.st[:-1].copy()
        self.st[0] = st

    def oldest_first(self) -> tuple[list[float], list[float], list[float]]:
        """``(y_{i-na}..y_{i-1}, u_{i-L}..u_{i-1}, s^_{i-na}..s^_{i-1})`` before sample ``i``."""
        na = self.na
        return self.y[na - 1 :: -1].tolist(), self.u[::-1].tolist(), self.s[na - 1 :: -1].tolist()

    def state_dict(self) -> dict[str, Any]:
        return {"fill": self.fill, "y": self.y.tolist(), "u": self.u.tolist(), "s": self.s.tolist(),
                "st": self.st.tolist()}

    def load(self, d: Mapping[str, Any]) -> None:
        na = self.na
        self.fill = int(d["fill"])
        for k in ("y", "s", "st"):
            getattr(self, k)[:] = _floats(d[k], na + 1, k)
        self.u[:] = _floats(d["u"], self.nu, "u")


class AuxiliaryModel:
    """The auxiliary linear model ``s^_i = B/A u_i`` (34) that generates the instruments.

    Refreshed from the Stage I LS-type estimate after every block unless ``hold`` (a model
    seeded by :meth:`seed`); never unstable: an unstable ``A`` is projected inside radius
    ``rho`` (:func:`~online_wiener.model.stabilize`).  ``a`` and ``b`` are replaced by new
    lists, never changed in place (the row builder caches coefficients by the list).
    """

    def __init__(self, na: int, nb: int, rho: float, delay: int = 1) -> None:
        self.na, self.nb, self.rho, self.delay = na, nb, rho, delay
        self.hold = False
        self._set([0.0] * na, [0.0] * nb)

    def _set(self, a: list[float], b: list[float]) -> None:
        """New coefficient lists, and ``ab = [a, b]`` for the compiled path."""
        self.a, self.b = a, b
        self.ab = np.array(a + b, dtype=float)

    def output(self, lags: LagBuffers, u: float) -> float:
        """``s^_i`` from ``u_{i-nk}..`` (``u = u_i``, used when ``nk = 0``) and ``s^_{i-1}..``."""
        s = 0.0
        ins = lags.u.tolist() if self.delay else [u] + lags.u.tolist()
        for bm, um in zip(self.b, ins[max(self.delay - 1, 0) :]):
            s += bm * um
        for am, sm in zip(self.a, lags.s.tolist()):
            s -= am * sm
        return s

    def seed(self, a: np.ndarray, b: np.ndarray, hold: bool) -> None:
        if a.size != self.na or b.size != self.nb or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise ConfigError(f"auxiliary model needs {self.na} + {self.nb} finite coefficients")
        if not is_stable(a, self.rho):
            raise ConfigError(f"auxiliary A must be stable within radius {self.rho}")
        self._set(a.tolist(), b.tolist())
        self.hold = bool(hold)

    def refresh(self, theta: np.ndarray) -> int:
        """Take the linear part of ``theta`` (22); 1 when ``A`` had to be projected, else 0.

        The instruments always come from the LS linear part, as in the first IV iteration of
        the paper's scheme: ``benchmarks/paper_tables.py`` measures one such pass to be as
        accurate as iterating at the paper's noise levels, and it leaves no loop from the IV
        estimate back into its own instruments.
        """
        na, nb = self.na, self.nb
        k = compiled_folds()
        if is_stable(theta[:na], self.rho) if k is None else k["stable"](theta, na, self.rho):
            ab = theta[: na + nb].copy()
            coef = ab.tolist()
            self.a, self.b, self.ab = coef[:na], coef[na:], ab
            return 0
        a, _ = stabilize(theta[:na].copy(), self.rho)
        self._set(a.tolist(), theta[na : na + nb].tolist())
        return 1

    def state_dict(self) -> dict[str, Any]:
        return {"a": list(self.a), "b": list(self.b), "hold": self.hold}

    def load(self, d: Mapping[str, Any]) -> None:
        self._set(_floats(d["a"], self.na, "a"), _floats(d["b"], self.nb, "b"))
        self.hold = bool(d["hold"])


_NO_COPIES = np.empty((0, 0))  # sums made from zero (BlockRows.sums_of)


class BlockRows:
    """The rows of the unfinished block: ``X`` (x_i), ``Z`` (z_i), ``Y`` (y_i), ``Q2`` (q_i),
    ``Z2`` (z-bar_i); ``m`` rows are filled.  A completed block is replaced by fresh buffers
    (:meth:`renew`), so a snapshot may keep views of the old ones."""

    def __init__(self, na: int, nb: int, r: int, size: int, delay: int = 1) -> None:
        self.na, self.nb, self.r, self.delay = na, nb, r, delay
        self.nu = delay + nb - 1  # past inputs in the lags
        self.size = size
        self.p = na + nb + 1 + (r - 1) * (na + 1)
        self.m = 0
        q2 = self._q2 = stage2_row_length(na, nb, r)
        self._offsets = rowkernels.sum_offsets(self.p, q2, r)[:8]
        self._gathers: dict[tuple[int, str], tuple[np.ndarray, np.ndarray]] = {}
        self._coef_key: tuple[Any, ...] | None = None
        self._coef = np.empty(0)
        self._coef_of: list[float] | None = None
        #: the buffers of the next block, made ahead (:meth:`prepare`), or None
        self.spare: tuple[np.ndarray, ...] | None = None
        self.renew()

    def renew(self) -> None:
        """New buffers for the next block: the ones :meth:`prepare` made, else made now."""
        spare = self.spare if self.spare is not None else self._buffers()
        self.spare = None
        # acc: the block's weighted sums, kept row by row by the compiled path (rowkernels._accumulate);
        # buf: the one buffer they all are views of (the compiled path takes it)
        self.buf = spare[0]
        self.X, self.Z, self.Y, self.Q2, self.Z2, self.acc, self.ck = spare[1:]

    def rebuffer(self) -> None:
        """The rows into new buffers (a snapshot may hold the old ones), all of them (a frozen
        identifier's prediction row is past the filled ones); their sums are the caller's to make."""
        old = self.X, self.Z, self.Y, self.Q2, self.Z2
        self.renew()
        for new, rows in zip((self.X, self.Z, self.Y, self.Q2, self.Z2), old):
            new[...] = rows

    def filled(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(X, Z, Y, Q2, Z2)`` of the ``m`` filled rows: the views themselves when the block is
        full (a block step's case; a slice costs 0.2 us)."""
        m = self.m
        if m == self.size:
            return self.X, self.Z, self.Y, self.Q2, self.Z2
        return self.X[:m], self.Z[:m], self.Y[:m], self.Q2[:m], self.Z2[:m]

    def prepare(self) -> None:
        """Make the buffers of the next block ahead (on a sample with no block step)."""
        if self.spare is None:
            self.spare = self._buffers()

    def _buffers(self) -> tuple[np.ndarray, ...]:
        K, p, r = self.size, self.p, self.r
        buf = np.zeros(rowkernels.block_length(K, p, self._q2, r))
        return (buf, *rowkernels.block_views(buf, K, p, self._q2, r))

    def sums(self, acc: np.ndarray | None = None) -> BlockSums:
        """The block's weighted sums in :attr:`acc` (or in ``acc``), kept by the compiled path,
        made whole in place (:func:`~online_wiener.online.rowkernels._mirror`: the path keeps
        the symmetric ones on and above the diagonal)."""
        acc = self.acc if acc is None else acc
        rowkernels.compiled()[6](acc, self.p, self._q2, self.r)
        return tuple.__new__(BlockSums, (acc, *self._offsets))

    def sums_of(self, X: np.ndarray, Z: np.ndarray, Y: np.ndarray, Q2: np.ndarray, Z2: np.ndarray, m: int,
                lam: float, iv_on: bool, ck: np.ndarray | None = None) -> BlockSums:
        """The weighted sums of the first ``m`` of these rows, made anew by the compiled path's
        own accumulation from the last of their copies ``ck`` (:attr:`ck` of the buffers they are
        in; ``None``: from zero) (:func:`~online_wiener.online.rowkernels._sums_at`: the bits of
        :attr:`acc` after those rows); only the sizes of this object are read."""
        acc = np.empty(self.acc.size)
        rowkernels.compiled()[4](acc, _NO_COPIES if ck is None else ck, X, Z, Y, Q2, Z2, m, lam, iv_on)
        return self.sums(acc)

    def _gather(self, k: int, parts: str) -> tuple[np.ndarray, np.ndarray]:
        """Index and sign arrays that build ``k`` rows of the ``parts`` (``x``, ``z``, ``q``, and
        ``w``: the terms of ``z-bar`` (44)) side by side with one gather.

        The source vector of a segment is ``[P (r rows, row-major), u, 1]`` (``u``: the ``L``
        input lags oldest first, then the segment's inputs) where ``P[j - 1]``
        holds the ``j``-th powers of ``[y lags, y of the segment, s^ lags, s^ of the
        segment]`` (see :meth:`build`); the result depends on ``k`` and ``parts`` only, so it
        is cached.
        """
        cached = self._gathers.get((k, parts))
        if cached is not None:
            return cached
        na, nb, r, nu, nk = self.na, self.nb, self.r, self.nu, self.delay
        n2 = 2 * (na + k)  # values per power row
        OU = r * n2  # u: lags oldest first, then the segment
        OC = OU + nu + k  # the constant 1
        ub = OU + nu - nk + 1  # u_{i-nk-mm+1} of row 0 is at ub - mm
        t = np.arange(k)[:, None]

        def rows(v_off: int, const_sign: float, *, q: bool = False) -> tuple[np.ndarray, np.ndarray]:
            # v_off: first y (0) or s^ (na + k) value in a power row; entries (base, stride, sign)
            ent: list[tuple[int, int, float]] = []
            if not q:
                ent += [(v_off + na - mm, 1, -1.0) for mm in range(1, na + 1)]  # -y_{i-mm} (or -s^)
                ent += [(ub - mm, 1, 1.0) for mm in range(1, nb + 1)]          # u_{i-nk-mm+1}
                ent.append((OC, 0, const_sign))
            else:
                ent += [(OC, 0, 1.0)] * (na + 1)
            ent += [((j - 1) * n2 + v_off + na - mm, 1, 1.0 if q else -1.0)
                    for j in range(2, r + 1) for mm in range(na + 1)]
            if q:  # x~_i (the first na + nb regressors), then y_i
                ent += [(na - mm, 1, -1.0) for mm in range(1, na + 1)]
                ent += [(ub - mm, 1, 1.0) for mm in range(1, nb + 1)]
                ent.append((na, 1, 1.0))
            base, stride, sign = (np.asarray(col) for col in zip(*ent))
            return base + t * stride, sign.astype(float)

        def windows() -> tuple[np.ndarray, np.ndarray]:
            # s^_{i-mm}^j (j = 2..r, mm = 0..na) for z-bar (44); the signs are replaced by c_mm
            o = 2 * na + k  # s^_i in a power row
            base = [jj * n2 + o - mm for mm in range(na + 1) for jj in range(1, r)]
            return np.asarray(base, dtype=np.intp) + t, np.ones(len(base))

        made = {"x": lambda: rows(0, -1.0), "z": lambda: rows(na + k, 1.0), "q": lambda: rows(0, 1.0, q=True),
                "w": windows}
        idx, sgn = zip(*(made[c]() for c in parts))
        out = (np.hstack(idx), np.concatenate(sgn))
        self._gathers[(k, parts)] = out
        return out

    def build(self, lag: tuple[list[float], list[float], list[float]], ys: list[float], us: list[float],
              ss: list[float], parts: str, aux_a: list[float] | None, advance: bool = True) -> None:
        """Write rows ``m, m+1, ...`` from consecutive samples (outputs ``ys``, inputs ``us``,
        auxiliary outputs ``ss``) after the lags ``lag`` (:meth:`LagBuffers.oldest_first`).

        ``parts`` names the rows made: ``x`` always, ``z`` for the Stage I instruments, ``q``
        for the Stage II rows; with ``aux_a`` (the auxiliary ``A``) also the simulated Stage
        II instruments ``z-bar``.  Without ``advance`` only ``x`` of one sample is written at
        row ``m`` (a frozen identifier's prediction).
        """
        na, r, p = self.na, self.r, self.p
        k = len(ys)
        m0 = self.m
        n2 = 2 * (na + k)
        src = np.empty(r * n2 + self.nu + k + 1)
        P = src[: r * n2].reshape(r, n2)
        P[:] = lag[0] + ys + lag[2] + ss
        np.multiply.accumulate(P, axis=0, out=P)  # P[j] = P[j - 1] * v: repeated multiplication
        src[r * n2 :] = lag[1] + us + [1.0]
        if aux_a is not None:
            parts += "w"
        idx, coef = self._coefficients(k, parts, aux_a)
        rows = src[idx] * coef
        self.X[m0 : m0 + k] = rows[:, :p]
        if not advance:
            return
        self.Y[m0 : m0 + k] = ys
        col = p
        if "z" in parts:
            self.Z[m0 : m0 + k] = rows[:, col : col + p]
            col += p
        if "q" in parts:
            q2 = self.Q2.shape[1]
            self.Q2[m0 : m0 + k] = rows[:, col : col + q2]
            col += q2
        if aux_a is not None:
            # z-bar_i: (c_0 s^_i^j + c_1 s^_{i-1}^j) + ..., summed in that order
            Z2 = self.Z2[m0 : m0 + k]
            Z2[:, 0] = sum([1.0] + aux_a)
            Z2[:, 1:] = np.add.reduce(rows[:, col:].reshape(k, na + 1, r - 1), axis=1)
        self.m = m0 + k

    def _coefficients(self, k: int, parts: str, aux_a: list[float] | None) -> tuple[np.ndarray, np.ndarray]:
        """The gather of :meth:`_gather` with the signs of the ``w`` terms replaced by
        ``c = [1, a_1..a_na]`` of the auxiliary model (the last one is kept)."""
        idx, sgn = self._gather(k, parts)
        if aux_a is None:
            return idx, sgn
        key = (k, parts, id(aux_a))  # the auxiliary model replaces its lists, never changes them
        if self._coef_key != key or self._coef_of is not aux_a:
            nw = (self.na + 1) * (self.r - 1)
            c = np.repeat([1.0] + aux_a, self.r - 1)
            self._coef_key, self._coef_of = key, aux_a
            self._coef = np.concatenate((sgn[: sgn.size - nw], c))
        return idx, self._coef

    def paper_instrument_row(self, m: int, lags: LagBuffers, theta: np.ndarray, aux_a: list[float]) -> None:
        """``z-bar`` (44) of row ``m`` from ``s~_i = x~_i^T theta_1`` (41) (the paper's Stage II
        instruments): shifts ``s~_i`` into the lags and writes the row."""
        na, nb, r = self.na, self.nb, self.r
        st = 0.0
        for xv, tv in zip(self.X[m, : na + nb].tolist(), theta[: na + nb].tolist()):
            st += xv * tv
        lags.push_st(st)
        wp = [pows(v, r) for v in lags.st.tolist()]
        c = [1.0] + aux_a
        zb = [0.0] * r
        zb[0] = sum(c)
        for j in range(1, r):
            acc = 0.0
            for kk in range(na + 1):
                acc += c[kk] * wp[kk][j]
            zb[j] = acc
        self.Z2[m] = zb

    def views(self) -> tuple[np.ndarray | None, ...]:
        """``(X, Z, Y, Q2, Z2)`` of the filled rows (views; ``None`` when empty)."""
        m = self.m
        if not m:
            return None, None, None, None, None
        return self.X[:m], self.Z[:m], self.Y[:m], self.Q2[:m], self.Z2[:m]

    def state_dict(self) -> dict[str, Any]:
        return {"m": self.m, "X": self.X.tolist(), "Z": self.Z.tolist(), "Y": self.Y.tolist(),
                "Q2": self.Q2.tolist(), "Z2": self.Z2.tolist()}

    def load(self, d: Mapping[str, Any]) -> None:
        self.m = int(d["m"])
        if not 0 <= self.m < self.size:
            raise ValueError(f"block row count {self.m} out of range")
        self.renew()  # new buffers (a snapshot may hold the old), written in place: views of buf
        for name in ("X", "Z", "Y", "Q2", "Z2"):
            a = getattr(self, name)
            a[...] = array_from(d[name], a.shape)
