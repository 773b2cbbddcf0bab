"""The compiled per-sample path of the online identifier: validity, the auxiliary model, the
lag buffers and the rows of the block, for a run of samples in one call.

:func:`take` does, sample after sample, what the identifier's reference loop
(:meth:`~online_wiener.online.identifier.OnlineIdentifier._take` with
:meth:`~online_wiener.online.lags.BlockRows.build`) does: it rejects a bad sample (restarting
the lags), simulates the auxiliary output ``s^_i`` (34), writes the Stage I regressor ``x_i``
(18)-(23), and once the IV phase runs the instruments ``z_i`` (35), the Stage II row ``q_i``
(43) and its instruments ``z-bar_i`` (44), then shifts the lags.  It stops where the
identifier has work to do: before a sample that carries a block step or a refinement step
(:data:`DUE`) and after the sample that completes a block (:data:`BLOCK`).

Each row is also added to the block's weighted sums (:func:`_accumulate`), so that the block
step only combines them with the information sums: the work of folding a block is spread over
its samples; every :data:`CHECKPOINT` rows the sums are copied, so that a snapshot makes those
of its rows again from the last copy (:func:`_sums_at`).  :func:`_take_plain` is :func:`_take`
of one sample with nothing due, its other arguments in two arrays (the identifier's plain
samples: a call with four arrays).  The rows are the reference builder's to the bit: powers by repeated multiplication, rows by
copies and sign changes, ``z-bar`` summed in the reference's order.  The prediction error of
the last row is a fixed-order dot product (the reference's goes through BLAS).  Compiled by
numba (:func:`online_wiener.kernels.compile_functions`, no FMA contraction, no BLAS); the
identifier uses it only with numba (the kernel in use, :func:`online_wiener.kernels.name`),
for the recursive LS/IV Stage I with the simulated Stage II instruments.
"""

from __future__ import annotations

import functools
from typing import Callable

import numpy as np

from .. import kernels

__all__ = ["compiled", "END", "DUE", "BLOCK", "available", "sum_offsets", "block_offsets", "block_views", "block_length",
           "plain_arrays", "plain_return", "plain_call"]

#: :func:`take` consumed every sample
END = 0
#: the sample at the returned index has a block or refinement step due (not consumed)
DUE = 1
#: the sample before the returned index completed a block
BLOCK = 2


#: rows between two copies of the block's weighted sums (:func:`block_views`' ``ck``): a snapshot
#: makes the sums of its rows again from the last copy, at most ``CHECKPOINT - 1`` rows
CHECKPOINT = 8


def sum_offsets(p: int, q2: int, r: int) -> tuple[int, int, int, int, int, int, int, int, int]:
    """Where each of a block's weighted sums starts in its array (:func:`_accumulate`), and the
    array's length (the layout's one home): ``X^T X`` (``p x p``, row-major), ``X^T Y``,
    ``Y^T Y`` (one entry), ``Z^T X``, ``Z^T Y``, ``Z^T Z``, ``Z2^T Q2`` (``r x q2``),
    ``Z2^T Z2``."""
    oxy = p * p
    oyy = oxy + p
    ozx = oyy + 1
    ozy = ozx + p * p
    ozz = ozy + p
    oq2 = ozz + p * p
    oz2 = oq2 + r * q2
    return 0, oxy, oyy, ozx, ozy, ozz, oq2, oz2, oz2 + r * r


def block_offsets(K: int, p: int, q2: int, r: int) -> tuple[int, int, int, int, int, int, int]:
    """Where the parts of a block's one buffer start (:func:`block_views`): ``Z``, ``Y``, ``Q2``,
    ``Z2``, the sums, their copies (``X`` at 0), and the length of the sums."""
    nacc = sum_offsets(p, q2, r)[8]
    o1 = K * p
    o2 = o1 + K * p
    o3 = o2 + K
    o4 = o3 + K * q2
    o5 = o4 + K * r
    return o1, o2, o3, o4, o5, o5 + nacc, nacc


def block_length(K: int, p: int, q2: int, r: int) -> int:
    """Length of the one buffer that holds a block's rows, their weighted sums and the copies
    of the sums (:func:`block_views`)."""
    o6, nacc = block_offsets(K, p, q2, r)[5:]
    return o6 + nacc * (K // CHECKPOINT)


def block_views(buf: np.ndarray, K: int, p: int, q2: int,
                r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(X, Z, Y, Q2, Z2, acc, ck)``: the block's rows ``x_i`` (22), ``z_i`` (35), ``y_i``,
    ``q_i`` (43), ``z-bar_i`` (44), their weighted sums (:func:`_accumulate`) and ``ck[c]``, the
    sums after the first ``(c + 1) CHECKPOINT`` rows, as views of one buffer ``buf`` of
    :func:`block_length` (at :func:`block_offsets`, the layout's one home: the identifier's rows
    are these views; the compiled path indexes the one buffer, which costs no views)."""
    o1, o2, o3, o4, o5, o6, nacc = block_offsets(K, p, q2, r)
    return (buf[:o1].reshape((K, p)), buf[o1:o2].reshape((K, p)), buf[o2:o3], buf[o3:o4].reshape((K, q2)),
            buf[o4:o5].reshape((K, r)), buf[o5:o6], buf[o6:].reshape((K // CHECKPOINT, nacc)))


def _accumulate(acc: np.ndarray, x: np.ndarray, z: np.ndarray, y: float, q: np.ndarray, z2: np.ndarray,
                lam: float, iv_on: bool) -> None:
    """A row into the block's weighted sums ``acc`` (:meth:`~online_wiener.online.lags.BlockRows.sums`,
    :func:`sum_offsets`): ``T <- lambda T + z_m v_m^T`` for ``X^T X``, ``X^T Y``, ``Y^T Y`` and,
    in the IV phase, ``Z^T X``, ``Z^T Y``, ``Z^T Z``, ``Z2^T Q2``, ``Z2^T Z2``, from its
    ``x_m``, ``z_m``, ``y_m``, ``q_m``, ``z-bar_m``; after the block's ``m`` rows each sum is
    ``sum_k lambda^(m-1-k) z_k v_k^T``, the block's part of (24), (36), (48) and of the
    refinement's statistics.  The symmetric ``X^T X`` and ``Z^T Z`` are kept on and above the
    diagonal (half the work); :meth:`~online_wiener.online.lags.BlockRows.sums` makes them whole
    (:func:`_mirror`)."""
    p = x.shape[0]
    q2 = q.shape[0]
    r = z2.shape[0]
    _, oxy, oyy, ozx, ozy, ozz, oq2, oz2, n = sum_offsets(p, q2, r)
    if lam != 1.0:
        used = n if iv_on else ozx
        for k in range(used):
            acc[k] = lam * acc[k]
    # each sum's rows as views and the inner loops over a range index: loops LLVM vectorises
    # (element by element the same products and additions, so the same bits)
    for a in range(p):
        xa = x[a]
        row = acc[a * p + a : a * p + p]
        for b in range(p - a):
            row[b] += xa * x[a + b]
        acc[oxy + a] += xa * y
    acc[oyy] += y * y
    if iv_on:
        for a in range(p):
            za = z[a]
            zx = acc[ozx + a * p : ozx + a * p + p]
            for b in range(p):
                zx[b] += za * x[b]
            zz = acc[ozz + a * p + a : ozz + a * p + p]
            for b in range(p - a):
                zz[b] += za * z[a + b]
            acc[ozy + a] += za * y
        for a in range(r):
            za = z2[a]
            zq = acc[oq2 + a * q2 : oq2 + a * q2 + q2]
            for b in range(q2):
                zq[b] += za * q[b]
            z22 = acc[oz2 + a * r : oz2 + a * r + r]
            for b in range(r):
                z22[b] += za * z2[b]


def _mirror(acc: np.ndarray, p: int, q2: int, r: int) -> None:
    """``X^T X`` and ``Z^T Z`` of sums :func:`_accumulate` kept (on and above the diagonal)
    made whole: each entry below the diagonal is its mirror's, the same bits as the products'
    own sums (``x_a x_b = x_b x_a`` in floating point, summed in the same row order)."""
    ozz = sum_offsets(p, q2, r)[5]
    for a in range(1, p):
        for b in range(a):
            acc[a * p + b] = acc[b * p + a]
            acc[ozz + a * p + b] = acc[ozz + b * p + a]


def _reaccumulate(acc: np.ndarray, ck: np.ndarray, X: np.ndarray, Z: np.ndarray, Y: np.ndarray, Q2: np.ndarray,
                  Z2: np.ndarray, m: int, lam: float, iv_on: bool) -> None:
    """``acc`` of the first ``m`` rows anew, and their copies ``ck`` (:func:`block_views`; none when
    empty) as :func:`_take` makes them (a restored state, a changed ``lambda``)."""
    for k in range(acc.shape[0]):
        acc[k] = 0.0
    for k in range(m):
        _accumulate(acc, X[k], Z[k], Y[k], Q2[k], Z2[k], lam, iv_on)
        if (k + 1) % CHECKPOINT == 0 and (k + 1) // CHECKPOINT <= ck.shape[0]:
            ck[(k + 1) // CHECKPOINT - 1, :] = acc


def _sums_at(acc: np.ndarray, ck: np.ndarray, X: np.ndarray, Z: np.ndarray, Y: np.ndarray, Q2: np.ndarray,
             Z2: np.ndarray, m: int, lam: float, iv_on: bool) -> None:
    """``acc`` of the first ``m`` rows from the last copy ``ck`` holds at or before row ``m``
    (``ck`` empty: from zero): the bits of :func:`_reaccumulate`, at most ``CHECKPOINT - 1``
    rows of work."""
    c = min(m // CHECKPOINT, ck.shape[0])
    if c:
        acc[:] = ck[c - 1]
    else:
        for k in range(acc.shape[0]):
            acc[k] = 0.0
    for k in range(c * CHECKPOINT, m):
        _accumulate(acc, X[k], Z[k], Y[k], Q2[k], Z2[k], lam, iv_on)


def _take(us: np.ndarray, ys: np.ndarray, i0: int, skip_first: bool, due: bool, counting: bool, fill: int, m: int,
          niv: int, iv_on: bool, iv_stable: bool, buf: np.ndarray, lagv: np.ndarray, ab: np.ndarray,
          th_ls: np.ndarray, th_iv: np.ndarray, dims: np.ndarray,
          lims: np.ndarray) -> tuple[int, int, int, int, int, int, int, int, float, int]:
    """Samples ``us[i0:], ys[i0:]`` until the end, a due step or a completed block.

    ``dims = [na, nb, r, nk, n0, K, q2, iv_settle]`` (``K`` rows a block, ``q2`` the length of
    ``q_i``), ``lims = [lambda, umax, ylim]``; ``buf``: the block's rows and sums
    (:func:`block_views`); ``lagv = [y_{i-1}..y_{i-1-na}, u_{i-1}..u_{i-nk-nb+1},
    s^_{i-1}..s^_{i-1-na}, s~..]`` (:class:`~online_wiener.online.lags.LagBuffers`);
    ``ab = [a, b]`` of the auxiliary model; each row is added to the block's sums (``acc`` of
    :func:`block_views`, :func:`_accumulate`, forgetting ``lambda``), copied to ``ck`` every
    :data:`CHECKPOINT` rows; a sample with ``|u| > umax`` or ``|y| > ylim``
    (or NaN) is rejected.  ``skip_first``: the first valid sample's due step
    was just done; ``due``: the next valid sample has a block step due (the call returns before
    it, :data:`DUE`); ``counting``: each valid sample taken (but a ``skip_first`` one) has a
    refinement phase due, which the identifier runs when the call returns (the refinement and
    the rows do not depend on each other).  Returns ``(i, event, fill, m, n added, rows added,
    IV rows added, rejected added, error, samples counted)``; ``error`` is the prediction error
    of the last row written (NaN if none), against the LS or IV estimate as the identifier's
    stage rule picks it.
    """
    na, nb, r, nk, n0, K, q2, iv_settle = dims[0], dims[1], dims[2], dims[3], dims[4], dims[5], dims[6], dims[7]
    lam, umax, ylim = lims[0], lims[1], lims[2]
    nu = nk + nb - 1
    p = na + nb + 1 + (r - 1) * (na + 1)
    o1, o2, o3, o4, o5, o6, nacc = block_offsets(K, p, q2, r)  # the rows indexed in buf: no views to make
    sums = buf[o5:o6]
    oy, ou, os_ = 0, na + 1, na + 1 + nu
    n_add = 0
    nreg_add = 0
    niv_add = 0
    rej_add = 0
    error = np.nan
    py = np.empty((na + 1, r))  # y_{i-mm}^j (j = 1..r)
    ps = np.empty((na + 1, r))  # s^_{i-mm}^j
    i = i0
    first = skip_first
    taken = 0
    while i < us.shape[0]:
        u = us[i]
        y = ys[i]
        if not (abs(u) <= umax and abs(y) <= ylim):  # also false for NaN
            rej_add += 1
            fill = 0
            for k in range(lagv.shape[0]):
                lagv[k] = 0.0
            i += 1
            continue
        if not first:
            if due:
                return i, DUE, fill, m, n_add, nreg_add, niv_add, rej_add, error, taken
            if counting:
                taken += 1
        first = False
        # auxiliary output s^_i (34), in the order of AuxiliaryModel.output
        s = 0.0
        if nk == 0:
            if nb > 0:
                s += ab[na] * u
            for mm in range(1, nb):
                s += ab[na + mm] * lagv[ou + mm - 1]
        else:
            for mm in range(nb):
                s += ab[na + mm] * lagv[ou + nk - 1 + mm]
        for mm in range(na):
            s -= ab[mm] * lagv[os_ + mm]
        block = False
        if fill >= n0:
            for mm in range(na + 1):
                v = y if mm == 0 else lagv[oy + mm - 1]
                w = s if mm == 0 else lagv[os_ + mm - 1]
                py[mm, 0] = v
                ps[mm, 0] = w
                for j in range(1, r):
                    py[mm, j] = py[mm, j - 1] * v
                    ps[mm, j] = ps[mm, j - 1] * w
            x = buf[m * p : m * p + p]
            z = buf[o1 + m * p : o1 + m * p + p]
            q = buf[o3 + m * q2 : o3 + m * q2 + q2]
            zb = buf[o4 + m * r : o4 + m * r + r]
            # x_i (22): -y_{i-mm}, u_{i-nk-mm+1}, -1, -y_{i-mm}^j
            for mm in range(1, na + 1):
                x[mm - 1] = -py[mm, 0]
            for mm in range(1, nb + 1):
                lag = nk + mm - 1  # u_{i-lag}
                x[na + mm - 1] = u if lag == 0 else lagv[ou + lag - 1]
            x[na + nb] = -1.0
            col = na + nb + 1
            for j in range(1, r):
                for mm in range(na + 1):
                    x[col] = -py[mm, j]
                    col += 1
            buf[o2 + m] = y
            if iv_on:
                # z_i (35): the same with s^ for y and +1
                for mm in range(1, na + 1):
                    z[mm - 1] = -ps[mm, 0]
                for mm in range(nb):
                    z[na + mm] = x[na + mm]
                z[na + nb] = 1.0
                col = na + nb + 1
                for j in range(1, r):
                    for mm in range(na + 1):
                        z[col] = -ps[mm, j]
                        col += 1
                # q_i (43): 1 (na + 1 times), y_{i-mm}^j, x~_i, y_i
                col = 0
                for _ in range(na + 1):
                    q[col] = 1.0
                    col += 1
                for j in range(1, r):
                    for mm in range(na + 1):
                        q[col] = py[mm, j]
                        col += 1
                for k in range(na + nb):
                    q[col] = x[k]
                    col += 1
                q[col] = y
                # z-bar_i (44): sum c, then sum_mm c_mm s^_{i-mm}^j, c = [1, a]
                acc = 0.0
                acc += 1.0
                for mm in range(na):
                    acc += ab[mm]
                zb[0] = acc
                for j in range(1, r):
                    acc = ps[0, j] * 1.0
                    for mm in range(1, na + 1):
                        acc += ps[mm, j] * ab[mm - 1]
                    zb[j] = acc
            _accumulate(sums, x, z, y, q, zb, lam, iv_on)
            nreg_add += 1
            if iv_on:
                niv_add += 1
            use_iv = iv_on and niv + niv_add >= iv_settle and iv_stable
            th = th_iv if use_iv else th_ls
            acc = 0.0
            for k in range(p):
                acc += x[k] * th[k]
            error = y - acc
            m += 1
            if m % CHECKPOINT == 0 and m // CHECKPOINT <= K // CHECKPOINT:
                c = o6 + (m // CHECKPOINT - 1) * nacc
                for k in range(nacc):
                    buf[c + k] = sums[k]
            block = m == K
        n_add += 1
        # the sample becomes the newest lag
        for k in range(na, 0, -1):
            lagv[oy + k] = lagv[oy + k - 1]
            lagv[os_ + k] = lagv[os_ + k - 1]
        lagv[oy] = y
        lagv[os_] = s
        if nu > 0:
            for k in range(nu - 1, 0, -1):
                lagv[ou + k] = lagv[ou + k - 1]
            lagv[ou] = u
        fill += 1
        i += 1
        if block:
            return i, BLOCK, fill, m, n_add, nreg_add, niv_add, rej_add, error, taken
    return i, END, fill, m, n_add, nreg_add, niv_add, rej_add, error, taken


def plain_arrays(na: int, nb: int, r: int) -> tuple[np.ndarray, np.ndarray]:
    """``(cf, ci)``: the two arrays :func:`_take_plain` takes, to be filled by
    :func:`_fill_plain` (``cf = [ab, th_ls, th_iv, lims, u, y]``, the last two its scratch;
    ``ci = [dims, iv_on, iv_stable, the whole return of the last call of _take but its error]``)."""
    p = na + nb + 1 + (r - 1) * (na + 1)
    return np.zeros(na + nb + 2 * p + 5), np.zeros(8 + 2 + 9, dtype=np.int64)


def _fill_plain(cf: np.ndarray, ci: np.ndarray, ab: np.ndarray, th_ls: np.ndarray, th_iv: np.ndarray,
                lims: np.ndarray, dims: np.ndarray, iv_on: bool, iv_stable: bool) -> None:
    """The arguments of :func:`_take` that stay the same from one plain sample to the next,
    copied into the arrays of :func:`plain_arrays`."""
    k = ab.size
    p = th_ls.size
    for j in range(k):
        cf[j] = ab[j]
    for j in range(p):
        cf[k + j] = th_ls[j]
        cf[k + p + j] = th_iv[j]
    for j in range(3):
        cf[k + 2 * p + j] = lims[j]
    for j in range(8):
        ci[j] = dims[j]
    ci[8] = 1 if iv_on else 0
    ci[9] = 1 if iv_stable else 0


def _take_plain(u: float, y: float, fill: int, m: int, niv: int, buf: np.ndarray, lagv: np.ndarray, cf: np.ndarray,
                ci: np.ndarray) -> tuple[bool, int, int, int, float]:
    """:func:`_take` of the one sample ``u, y`` with no step due, not counting, the other arguments
    in the arrays of :func:`_fill_plain` (a call with four arrays: the identifier's plain
    samples).  Returns ``(plain, fill, m, IV rows added, error)``: ``plain`` when the sample made
    one row and completed no block; else :func:`plain_return` gives the whole return of
    :func:`_take` (kept in ``ci``)."""
    na, nb, r = ci[0], ci[1], ci[2]
    p = na + nb + 1 + (r - 1) * (na + 1)
    k = na + nb
    n = cf.shape[0]
    cf[n - 2] = u
    cf[n - 1] = y
    i, ev, fill, m, dn, dreg, div, drej, err, counted = _take(
        cf[n - 2 : n - 1], cf[n - 1 : n], 0, False, False, False, fill, m, niv, ci[8] != 0, ci[9] != 0, buf, lagv,
        cf[:k], cf[k : k + p], cf[k + p : k + 2 * p], ci[:8], cf[k + 2 * p : k + 2 * p + 3])
    if ev == END and dreg == 1 and dn == 1:
        return True, fill, m, div, err
    o = ci.shape[0] - 9
    ci[o], ci[o + 1], ci[o + 2], ci[o + 3], ci[o + 4] = i, ev, fill, m, dn
    ci[o + 5], ci[o + 6], ci[o + 7], ci[o + 8] = dreg, div, drej, counted
    return False, fill, m, div, err


def plain_return(ci: np.ndarray, err: float) -> tuple[int, int, int, int, int, int, int, int, float, int]:
    """What :func:`_take` returned in a call of :func:`_take_plain` that was not plain."""
    i, ev, fill, m, dn, dreg, div, drej, counted = ci[ci.shape[0] - 9 :].tolist()
    return i, ev, fill, m, dn, dreg, div, drej, err, counted


def _row_error(X: np.ndarray, Y: np.ndarray, m: int, th: np.ndarray) -> float:
    """``Y[m] - X[m] . th`` in the order of :func:`_take`."""
    acc = 0.0
    for k in range(X.shape[1]):
        acc += X[m, k] * th[k]
    return Y[m] - acc


@kernels.once_per_process
def warm_up() -> None:
    """Bring every compiled kernel into the process before the first sample (compiled, or read
    from numba's cache): a short identification on simulated data through the per-sample path,
    the block steps and the refinement's phases, then the entry points that only rare samples
    reach (a stale prediction error, a restored state's block sums, the refinement's bisection
    towards ``g(y) = y``, its Newton quantities and its fold of a block's rows).  Otherwise the first sample to reach a kernel
    would wait for it (up to a second for a compilation, milliseconds for the cache).  Once per
    process; the identifier calls it when it uses the compiled path."""
    from ..likelihood import point_powers  # noqa: PLC0415 - the online layer's own imports, at first use
    from ..systems import generate, paper_system  # noqa: PLC0415
    from .identifier import OnlineIdentifier  # noqa: PLC0415 - a cycle at module level

    d = generate(paper_system(), 900, 0.025, seed=0)
    ident = OnlineIdentifier(2, 2, 5, iv_start=50, iv_settle=50)
    ident.update_many(d.u[:600], d.y[:600])
    for i in range(600, 900):
        ident.update(d.u[i], d.y[i])
    rows, ref = ident._rows, ident._refiner
    # the refinement's Stage II starting point, and a Stage I/II read with pending sums
    ident._snapshot(refined=False)._point()
    ident._snapshot(refined=False).to_dict()
    _, row_error, reaccumulate, _, _, _, _ = compiled()
    row_error(rows.X, rows.Y, 0, ident._stage1.theta(False))
    reaccumulate(rows.acc, rows.ck, rows.X, rows.Z, rows.Y, rows.Q2, rows.Z2, rows.m, 1.0, True)
    rows.sums_of(rows.X, rows.Z, rows.Y, rows.Q2, rows.Z2, rows.m, 1.0, True, rows.ck)
    if ref is not None and ref.on:
        k = kernels.compiled()
        ybar, n = ref.hist.means(ref.hist.n, ref.hist.s)
        Yp = point_powers(ybar, 5)
        k.bisect_identity(ref.phi, 0.0, 1.0, 1, ref.S, Yp, 2, 2, 5)
        k.newton(ref.phi, ref.S, ref.Nw, Yp, n, 2, 2, 5)
        k.loglik(ref.phi, ref.S, ref.Nw, Yp, n, 2, 2, 5)
        h = ref.hist  # the statistics' fold from a block's rows (an identifier off the compiled per-sample path)
        k.fold(rows.X, rows.Y, np.ones(rows.Y.size), 1.0, ref.S, ref.Nw, h.n, h.s, h.origin, h.delta, 2, 2, 5)


def available() -> bool:
    """Whether the compiled path is in use (numba installed and not disabled)."""
    return kernels.name() != "numpy"


@functools.lru_cache(maxsize=1)
def compiled() -> tuple[Callable[..., tuple[int, int, int, int, int, int, int, int, float, int]], Callable[..., float],
                        Callable[..., None], Callable[..., tuple[bool, int, int, int, float]],
                        Callable[..., None], Callable[..., None], Callable[..., None]]:
    """The compiled ``(take, row_error, reaccumulate, take_plain, sums_at, fill_plain, mirror)``
    (:func:`_take`, :func:`_row_error`, :func:`_reaccumulate`, :func:`_take_plain`,
    :func:`_sums_at`, :func:`_fill_plain`, :func:`_mirror`); numba required (:func:`available`)."""
    k = kernels.compile_functions((sum_offsets, block_offsets, _accumulate, _reaccumulate, _sums_at, _take, _take_plain,
                                   _row_error, _fill_plain, _mirror),
                                  inline=frozenset({"sum_offsets", "block_offsets", "_accumulate", "_take"}))
    return (k["_take"], k["_row_error"], k["_reaccumulate"], k["_take_plain"], k["_sums_at"], k["_fill_plain"],
            k["_mirror"])


@functools.lru_cache(maxsize=1)
def plain_call() -> Callable[..., tuple[bool, int, int, int, float]]:
    """The compiled :func:`_take_plain` as its entry point for the plain samples' argument types,
    which never change (floats, integers, 1-D float arrays and the ``int64`` one of
    :func:`plain_arrays`): no resolution of the types per call (:func:`online_wiener.kernels.direct`);
    one per process."""
    vec = np.zeros(1)
    return kernels.direct(compiled()[3], 0.0, 0.0, 0, 0, 0, vec, vec, *plain_arrays(1, 1, 1))
