"""Recursive two-stage identification: one sample in, updated Stage I and Stage II out.

:class:`OnlineIdentifier` runs the batch method of :mod:`online_wiener.batch` as a
per-sample recursion whose memory and work do not grow with the number of samples.

Stage I
    Least squares (24) on the transformed model (21)-(23) from the first complete
    regressor, then instrumental variables (36) with the instruments (35) built
    from an auxiliary linear model ``s^_i = B/A u_i`` (34) simulated sample by
    sample.  Both are kept in *information form*: the (exponentially weighted)
    sums ``G = G0 + sum w_i z_i x_i^T`` and ``h = sum w_i z_i y_i`` (``z = x`` for
    LS, ``G0 = p0^{-1}``), and ``theta = G^{-1} h``.  With ``lambda = 1`` and the
    instruments fixed this is the batch solution exactly, and unlike the
    covariance-form recursion it does not drift on the badly conditioned
    transformed model (condition numbers of 1e7 are common).
    The IV sums start after ``iv_start`` regression updates (from the prior
    ``G0`` alone: LS rows would bias them) and IV replaces LS in the output after
    ``iv_settle`` IV updates.
Auxiliary model
    Refreshed every ``aux_every`` samples from the Stage I LS estimate, so the
    instruments never depend on the IV estimate they produce (measured to be as
    accurate as iterating, and free of that feedback loop).  It is never
    unstable: an unstable ``A`` is projected inside radius ``rho``
    (:func:`~online_wiener.model.stabilize`) and counted in ``projections``.
Stage II
    Recursive IV of ``theta_2`` (39)-(48).  The regressor (43) is linear in
    ``c = [1, a_1..a_na]`` (``x-bar_i = W_i c``, ``W_i`` made of output powers only)
    and ``y*_i = y_i - x~_i^T theta_1`` (41), (47) is linear in ``theta_1``, so the
    recursion accumulates the instrument-weighted sums of ``W_i``, ``x~_i`` and
    ``y_i`` and solves (48) with the *current* Stage I estimate when an estimate
    is read: what the batch Stage II would give with the current linear part.

Exact-likelihood refinement (``refine="ml"``, the default)
    Once Stage II has settled, the exact log-likelihood (``docs/paper-notes.md``, "The
    likelihood") is maximised on fixed-size sufficient statistics
    (:class:`~online_wiener.online.refiner.LikelihoodRefiner`): the statistics take each
    block at its end, and the scoring steps are spread in phases, one per sample, over the samples
    that follow; the converged maximiser is published at a fixed sample after its block.  The
    output has stage ``"ml"`` from the first published maximiser.  ``refine=None`` is the
    paper's two-stage IV estimator (the refinement's warm start).

Input delay (``delay = nk``, default 1)
    ``B(q) = b_1 q^-nk + .. + b_nb q^-(nk+nb-1)`` (MATLAB convention): the rows take
    ``u_{i-nk}..u_{i-nk-nb+1}``, the lag buffers keep ``nk + nb - 1`` inputs and a row is
    complete after ``max(na, nb + nk - 1)`` samples; with ``nk = 0`` the input ``u_i`` given
    with ``y_i`` enters the row of ``y_i``.

Components (one module each, each owning its state and its ``state_dict``)
    :mod:`~online_wiener.online.lags` (lag buffers, the auxiliary model, the block rows
    and the one row builder), :mod:`~online_wiener.online.sums` (information sums of LS
    and IV, residual variance), :mod:`~online_wiener.online.stage1` (the Stage I protocol:
    RLS or Kalman), :mod:`~online_wiener.online.stage2` (Stage II sums and solve),
    :mod:`~online_wiener.online.refiner` (the likelihood refinement),
    :mod:`~online_wiener.online.estimate` (the snapshot; on the compiled path its Stage I/II
    estimate is read in one compiled call, :mod:`~online_wiener.online.readout`).  :class:`OnlineIdentifier`
    conducts them; :meth:`OnlineIdentifier._end_block` is the block step.

Samples are accumulated in blocks of ``aux_every`` rows.  With the compiled kernels
(:mod:`~online_wiener.online.rowkernels`) each sample's rows are also added to the block's
weighted sums as they are made, so the block step only combines sums; it is split over three
samples so that none carries it whole: the sample that completes a block combines its LS sums,
solves LS (O(p^3) once per block) and refreshes the auxiliary model; the next sample taken
folds the block into the IV sums, solves IV and updates the residual variance; the one after
folds it into the Stage II sums and gives it to the refinement, whose phases follow one per
sample.  The
Stage I/II estimates include every sample up to the current one (until a fold has run a
snapshot adds the completed block's rows to the sums it reads, as it adds the unfinished
block's); the refined estimate includes the samples up to the last published block
(:mod:`~online_wiener.online.refiner`), published ``MAX_STEPS + 2`` samples after it (or, when
its iterations converge later, with the next block's statistics).  Work per
sample is O(p^2) plus, on the three samples of a block step, O(p^3), and on the samples after
it one phase of the refinement (O(D^2 + H r) with ``D = (na+1)(r+1) + nb`` and ``H`` the
histogram points); memory O(p^2 + aux_every p + H).  On most samples no block step is due
and the stage is settled: on such a *plain* sample :meth:`OnlineIdentifier.update` makes one
compiled call with four arrays (:func:`~online_wiener.online.rowkernels._take_plain`, by its entry
point for these argument types, :func:`~online_wiener.online.rowkernels.plain_call`), runs the
block step's last part (the Stage II fold, which the block's snapshots already add, and the
refinement's statistics: no estimate in use changes) or else the refinement's phase if one is
pending, and makes the snapshot from the fields the sample
before left (:class:`_Plain`) unless a new model was published; the same bits as the full path.  Without numba the
numpy reference does the same steps on the same samples, folding each block's rows as matrix
products.

Forgetting (``lambda < 1``) weights sample ``i`` by ``lambda^(n - i)`` in every
sum and forgets *towards the prior*: ``G <- lambda^m G + (1 - lambda^m) G0 + ...``
and ``h <- lambda^m h + (1 - lambda^m) G0 theta + ...`` (anchored at the current
estimate).  So ``G >= G0`` always and the covariance stays bounded by ``p0``
during poor excitation (anti-windup), while the estimate stays where it is.

Bad samples (NaN, infinity, a non-number, ``|u|`` or ``|y|^r`` above 1e150, where
the sums could overflow; ``|y|`` is compared with ``1e150^(1/r)``) are rejected and counted; the estimates are left exactly
as they were and the lag buffers restart: the next ``max(na, nb)`` samples refill them and are used for nothing
else (the auxiliary simulation restarts from rest).  :meth:`OnlineIdentifier.restart_lags`
does the same for a gap in the sample sequence.

Examples
--------
A state saved mid-stream continues exactly where it stopped:

>>> import json
>>> from online_wiener.systems import paper_system, generate
>>> d = generate(paper_system(), 1500, 0.01, seed=0)
>>> a = OnlineIdentifier(2, 2, 5)
>>> _ = a.update_many(d.u[:777], d.y[:777])
>>> b = OnlineIdentifier.from_state_dict(json.loads(json.dumps(a.state_dict())))
>>> a.update_many(d.u[777:], d.y[777:]).to_dict() == b.update_many(d.u[777:], d.y[777:]).to_dict()
True
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Iterable, Literal, Mapping

import numpy as np

from .. import __version__
from ..errors import ConfigError, DataError
from ..regressors import n_params
from .estimate import Estimate
from .lags import AuxiliaryModel, BlockRows, LagBuffers
from .options import Options, matrix_option
from .refiner import LikelihoodRefiner
from . import rowkernels
from .stage1 import KalmanStage1, RLSStage1, Stage1
from .stage2 import Stage2Sums, Stage2View, point_gamma, stage2_row_length
from .state import FORMAT, VERSION, upgrade
from .sums import BlockSums, ResidualVariance, block_weights

__all__ = ["OnlineIdentifier", "Stage"]

Stage = Literal["warming", "ls", "iv", "ml"]

#: Largest accepted magnitude of ``u`` and of ``y^r``: beyond it the sums could overflow.
_MAX_ABS = 1e150

_COUNTERS = {"n": int, "nreg": int, "niv": int, "rejected": int, "projections": int, "resets": int,
             "frozen": bool, "iv_on": bool, "error": float}


class _Deferred:
    """A completed block whose later block steps (:meth:`OnlineIdentifier._run_deferred`) are
    due, one per sample: first (``phase`` 0) the IV fold of ``Z`` (when given) and the residual
    variance, then (``phase`` 1) the Stage II fold of ``Z2``, ``Q2`` (when given) and, when
    ``refine``, the refinement's statistics (the three heaviest samples of a block step cost
    about the same so).  A phase-1 block's ``Z`` is ``None``.  The rows are views of buffers no longer written;
    ``sums``: the block's weighted sums when the compiled path kept them
    (:meth:`BlockRows.sums`).  Never changed once made (snapshots hold it): the next phase is a
    new object (:meth:`next`)."""

    __slots__ = ("X", "Z", "Y", "Z2", "Q2", "refine", "sums", "phase")

    def __init__(self, X: np.ndarray, Z: np.ndarray | None, Y: np.ndarray, refine: bool,
                 sums: BlockSums | None = None, Z2: np.ndarray | None = None, Q2: np.ndarray | None = None,
                 phase: int = 0) -> None:
        self.X, self.Z, self.Y, self.refine, self.sums = X, Z, Y, refine, sums
        self.Z2, self.Q2, self.phase = Z2, Q2, phase

    def next(self) -> "_Deferred | None":
        """The step after phase 0: the Stage II fold and the refinement's statistics, or none."""
        if self.phase == 0 and (self.refine or self.Z2 is not None):
            return _Deferred(self.X, None, self.Y, self.refine, self.sums, self.Z2, self.Q2, phase=1)
        return None

    def state_dict(self) -> dict[str, Any]:
        def rows(a: np.ndarray | None) -> list[list[float]] | None:
            return None if a is None else a.tolist()

        return {"X": self.X.tolist(), "Z": rows(self.Z), "Y": self.Y.tolist(), "refine": self.refine,
                "Z2": rows(self.Z2), "Q2": rows(self.Q2), "phase": self.phase}

    @classmethod
    def from_state_dict(cls, d: Mapping[str, Any], p: int, q2: int, r: int) -> "_Deferred":
        Y = np.array(d["Y"], dtype=float).reshape(-1)
        if not 0 < Y.size:
            raise ValueError("a deferred block has no rows")
        m = Y.size

        def rows(key: str, n: int) -> np.ndarray | None:
            v = d.get(key)  # states written before the Stage II fold moved here have no Z2, Q2
            return None if v is None else np.array(v, dtype=float).reshape(m, n)

        phase = int(d.get("phase", 0))
        if phase not in (0, 1):
            raise ValueError(f"unknown deferred block phase {phase}")
        return cls(np.array(d["X"], dtype=float).reshape(m, p), rows("Z", p), Y, bool(d["refine"]),
                   Z2=rows("Z2", r), Q2=rows("Q2", q2), phase=phase)


class _Plain:
    """The snapshot fields and compiled-call arguments that stay the same from one plain sample to
    the next: a sample with no block step due but the refinement's statistics, in a settled
    stage, whose refinement work (if any) publishes nothing (made by :meth:`OnlineIdentifier._plain_after`, dropped by every
    other call that changes the identifier).
    A plain sample's snapshot is these fields with its count, prediction error and row count
    (:meth:`Estimate._of`)."""

    #: the snapshot fields kept (all but ``n``, ``error`` and ``_m``)
    KEPT = tuple(f.name for f in dataclasses.fields(Estimate) if f.name not in ("n", "error", "_m"))
    __slots__ = ("fields", "args", "reported")

    def __init__(self, fields: dict[str, Any], args: tuple[Any, ...], reported: Any) -> None:
        self.fields = fields
        #: the arguments of the compiled call after the counters (rowkernels._take_plain)
        self.args = args
        #: the refinement's published estimate the fields hold (a new one ends them)
        self.reported = reported


class _Later:
    """A :class:`_Plain` to be made by the next :meth:`OnlineIdentifier.update` from the snapshot
    ``est`` (after the sample of the IV fold, so that its work stays on the next one, whose
    block step, the Stage II fold and the refinement's statistics, costs less); dropped like a
    :class:`_Plain` by every other call that changes the identifier."""

    __slots__ = ("est", "refined")

    def __init__(self, est: Estimate, refined: bool) -> None:
        self.est, self.refined = est, refined


class OnlineIdentifier:
    """Recursive two-stage IV identifier of a polynomial Wiener system.

    Parameters
    ----------
    na, nb, r : int
        Orders of ``A``, ``B`` and of the inverse polynomial ``g`` (all >= 1).
    **options
        See :class:`Options`; unknown names raise :class:`ConfigError`.

    Notes
    -----
    The identifier does no I/O and starts no threads.  The same samples give
    bit-identical estimates whether they arrive through :meth:`update`,
    :meth:`update_many` (in any split) or after a :meth:`state_dict` round trip:
    both go through one loop (:meth:`_take`) and one row builder
    (:meth:`~online_wiener.online.lags.BlockRows.build`).

    Examples
    --------
    >>> ident = OnlineIdentifier(1, 1, 2, forgetting=0.999)
    >>> est = ident.update(0.5, 0.1)
    >>> est.n, est.stage
    (1, 'warming')
    >>> ident.update(float("nan"), 0.2).rejected
    1
    """

    def __init__(self, na: int, nb: int, r: int, **options: Any) -> None:
        for name, v in (("na", na), ("nb", nb), ("r", r)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")
        self.na, self.nb, self.r = int(na), int(nb), int(r)
        self._orders = (self.na, self.nb, self.r)
        self._opts = Options.from_dict(options)
        self.p = n_params(self.na, self.nb, self.r)
        P0 = matrix_option(self._opts.p0, self.p, "p0")
        if not np.allclose(P0, P0.T) or np.any(np.linalg.eigvalsh(0.5 * (P0 + P0.T)) <= 0):
            raise ConfigError("p0 must be symmetric positive definite")
        self._P0 = P0
        self._G0 = np.linalg.inv(P0)
        self._Q = matrix_option(self._opts.drift, self.p, "drift") if self._opts.mode == "kalman" else None
        self.delay = self._opts.delay
        self._n0 = max(self.na, self.nb + self.delay - 1)  # lags a complete row needs
        self._ylim = _MAX_ABS ** (1.0 / self.r)  # |y|^r <= _MAX_ABS
        self._rows = BlockRows(self.na, self.nb, self.r, self._opts.aux_every, self.delay)
        # the compiled per-sample path (rowkernels): recursive LS/IV with the simulated instruments
        self._fast = (rowkernels.available() and self._opts.mode == "rls"
                      and self._opts.instruments == "simulated")
        # the compiled path's sizes and limits (rowkernels._take)
        self._dims = np.array([self.na, self.nb, self.r, self.delay, self._n0, self._opts.aux_every,
                               stage2_row_length(self.na, self.nb, self.r), self._opts.iv_settle], dtype=np.int64)
        self._lims = np.array([self._opts.forgetting, _MAX_ABS, self._ylim])
        self._u1, self._y1 = np.zeros(1), np.zeros(1)
        self._kernel: Any = None
        self._row_error_of: Any = None
        self._plain_call: Any = None
        self._fill_plain: Any = None
        if self._fast:
            self._kernel, self._row_error_of, _, _, _, self._fill_plain, _ = rowkernels.compiled()
            self._plain_call = rowkernels.plain_call()
            rowkernels.warm_up()
        self._plain_cf, self._plain_ci = rowkernels.plain_arrays(self.na, self.nb, self.r)
        self.reset()

    # ---------------------------------------------------------------- options
    @property
    def options(self) -> dict[str, Any]:
        """Every option (JSON-able): the constructor's plus the defaults."""
        return self._opts.to_dict()

    @property
    def orders(self) -> tuple[int, int, int]:
        """``(na, nb, r)`` (the input delay is :attr:`delay`)."""
        return self._orders

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget everything: back to the state of a new identifier (options kept)."""
        na, nb, r, opts = self.na, self.nb, self.r, self._opts
        self._n = 0          # samples included
        self._nreg = 0       # regression rows
        self._niv = 0        # rows since the IV phase started
        self._rejected = 0
        self._projections = 0
        self._resets = 0
        self._frozen = False
        self._iv_on = opts.iv_start == 0  # second phase: Stage I IV (rls) and Stage II
        self._error = 0.0
        # the compiled path's error of the last row (None: to be computed with the estimate in use)
        self._row_error: float | None = None
        self._lags = LagBuffers(na, nb, self.delay)
        self._aux = AuxiliaryModel(na, nb, opts.rho, self.delay)
        self._rows.m = 0
        self._rows.renew()
        self._stage1: Stage1
        if opts.mode == "kalman":
            assert self._Q is not None
            self._stage1 = KalmanStage1(self._P0, self._Q, opts.noise_var)
        else:
            self._stage1 = RLSStage1(self._G0, na)
        self._residual = ResidualVariance()
        self._stage2 = Stage2Sums(na, nb, r)
        self._refiner = LikelihoodRefiner(na, nb, r) if opts.refine == "ml" else None
        self._deferred: _Deferred | None = None
        self._plain: _Plain | _Later | None = None

    def freeze(self) -> None:
        """Stop adapting: :meth:`update` still computes the prediction error and
        shifts the lag buffers, but no sum changes and ``n`` stays."""
        self._plain = None
        self._end_block()
        self._run_deferred()
        self._frozen = True

    def unfreeze(self) -> None:
        """Resume adapting after :meth:`freeze`."""
        self._plain = None
        self._frozen = False

    #: Options that :meth:`set_option` may change while the identifier runs.
    LIVE_OPTIONS = ("forgetting",)

    def set_option(self, name: str, value: Any) -> None:
        """Change an option of :attr:`LIVE_OPTIONS` from the next block on (the block being filled included).

        ``forgetting`` (lambda of the information sums, (24), (36)) weighs the
        blocks from the current one on; the sums gathered so far are kept.

        Raises
        ------
        ConfigError
            For another option or a bad value (nothing changed).
        """
        if name not in self.LIVE_OPTIONS:
            raise ConfigError(f"option {name!r} cannot change while the identifier runs "
                              f"(live: {', '.join(self.LIVE_OPTIONS)})")
        self._opts = Options.from_dict({**self._opts.to_dict(), name: value})
        self._plain = None
        self._lims[0] = self._opts.forgetting
        self._reaccumulate()

    def _reaccumulate(self) -> None:
        """The compiled path's block sums anew from the rows (a restored state, a new ``lambda``),
        those of the unfinished block and of a block whose second step is due."""
        if not self._fast:
            return
        lam, rows, dfr = self._opts.forgetting, self._rows, self._deferred
        rows.rebuffer()  # new buffers: a snapshot keeps the sums' copies of its time
        rowkernels.compiled()[2](rows.acc, rows.ck, rows.X, rows.Z, rows.Y, rows.Q2, rows.Z2, rows.m, lam, self._iv_on)
        if dfr is not None:  # the parts still to be folded (the refinement's: X^T X, X^T Y, Y^T Y)
            m = dfr.Y.size
            Z = np.zeros((m, self.p)) if dfr.Z is None else dfr.Z
            Q2 = np.zeros((m, rows.Q2.shape[1])) if dfr.Q2 is None else dfr.Q2
            Z2 = np.zeros((m, self.r)) if dfr.Z2 is None else dfr.Z2
            sums = rows.sums_of(dfr.X, Z, dfr.Y, Q2, Z2, m, lam, True)
            # a new object: snapshots keep the one they hold
            self._deferred = _Deferred(dfr.X, dfr.Z, dfr.Y, dfr.refine, sums, dfr.Z2, dfr.Q2, dfr.phase)

    @property
    def frozen(self) -> bool:
        """Whether the identifier is frozen."""
        return self._frozen

    def restart_lags(self) -> None:
        """Restart the lag buffers (after a gap or a rejected sample).

        The estimates and sums are kept; the next ``max(na, nb)`` samples refill
        the buffers; the auxiliary simulation restarts from rest.
        """
        self._plain = None
        self._lags.restart()

    def set_auxiliary(self, a: Iterable[float], b: Iterable[float], *, hold: bool = True) -> None:
        """Seed the auxiliary model ``B/A`` (34) that generates the instruments.

        Use a known linear model (e.g. from a batch fit) to get good instruments
        from the first sample.  With ``hold`` the model is never refreshed.

        Raises
        ------
        ConfigError
            Wrong lengths, non-finite values or an ``A`` outside radius ``rho``.
        """
        self._plain = None
        self._aux.seed(np.array(a, dtype=float).reshape(-1), np.array(b, dtype=float).reshape(-1), hold)

    # ----------------------------------------------------------------- update
    @property
    def stage(self) -> Stage:
        """Current stage."""
        return self._stage(self._refined())

    def _refined(self) -> bool:
        return self._refiner is not None and self._refiner.reported is not None

    def _stage(self, refined: bool) -> Stage:
        if self._nreg < self.p:
            return "warming"
        if refined:
            return "ml"
        return "iv" if self._reports_iv() else "ls"

    def _reports_iv(self, niv: int | None = None) -> bool:
        """Whether the IV estimate is the one in use (with ``niv`` IV rows, default the current count)."""
        niv = self._niv if niv is None else niv
        return self._iv_on and niv >= self._opts.iv_settle and self._stage1.can_report_iv()

    def _theta_cur(self) -> np.ndarray:
        """Stage I estimate of the last completed block (per sample for Kalman), for the stage in use."""
        return self._stage1.theta(self._reports_iv())

    def update(self, u: float, y: float) -> Estimate:
        """Take sample ``i`` (input ``u_i``, output ``y_i``); return the new estimate.

        By (1) the update at ``i`` uses ``y_i`` and ``u_{i-nk}, .., u_{i-nk-nb+1}`` (``nk`` the
        input ``delay``, 1 by default: ``u_i`` enters the lag buffers for the next samples;
        with ``nk = 0`` it enters the regressor of ``y_i``).  A non-finite sample is
        rejected (counted in ``rejected``), leaves every estimate untouched and
        restarts the lag buffers.
        """
        plain = self._plain
        if isinstance(plain, _Later):
            plain = self._plain = self._plain_after(plain.est, plain.refined)
        if plain is not None and isinstance(u, float) and isinstance(y, float):
            # no block step that changes the estimates is due (see _plain_after): _take_fast's call,
            # the arguments that stay kept
            lags, rows = self._lags, self._rows
            ok, fill, m, div, err = self._plain_call(u, y, lags.fill, rows.m, self._niv, *plain.args)
            if ok:  # one row, no block completed
                lags.fill = fill
                rows.m = m
                n = self._n = self._n + 1
                self._nreg += 1
                self._niv += div
                self._row_error = err
                ref = self._refiner
                folded = False
                if self._deferred is not None:
                    # the block step's last part (phase 1: the Stage II fold, the refinement's statistics),
                    # due on this sample instead of a refinement phase; the rows do not depend on it
                    folded = self._deferred.Z2 is not None
                    self._run_deferred(once=True)
                else:
                    if rows.spare is None:
                        rows.prepare()  # the next block's buffers, on a sample without a block step
                    if ref is not None and ref.pending:
                        ref.advance(1)  # the sample's phase of the refinement (the rows do not depend on it)
                if (ref is not None and ref.reported is not plain.reported  # a new model, maybe a new stage
                        or folded and plain.reported is None):  # an unrefined estimate's Stage II sums now
                    # hold the block its snapshots added: the next ones read without it (the same values)
                    refined = ref is not None and ref.reported is not None
                    est = self._snapshot(refined)
                    self._plain = self._plain_after(est, refined, plain.args)
                    return est
                return Estimate._of(plain.fields, n, err, m)
            self._plain = None
            got = rowkernels.plain_return(self._plain_ci, err)
            ref = self._refiner
            if got[4] and ref is not None and ref.pending and self._deferred is None:
                got = (*got[:9], 1)  # the sample taken is counted, as _take_fast's call counts it
            self._u1[0] = u
            self._y1[0] = y
            self._take_fast(self._u1, self._y1, got)
        else:
            self._plain = None
            if self._fast and not self._frozen and isinstance(u, float) and isinstance(y, float):
                self._u1[0] = u  # a float (or numpy float64) pair: straight to the compiled path
                self._y1[0] = y
                self._take_fast(self._u1, self._y1)
            else:
                self._take_any(u, y)
        refined = self._refiner is not None and self._refiner.reported is not None
        est = self._snapshot(refined)
        dfr = self._deferred
        self._plain = _Later(est, refined) if dfr is not None and dfr.phase == 1 else self._plain_after(est, refined)
        return est

    def _plain_after(self, est: Estimate, refined: bool, args: tuple[Any, ...] | None = None) -> "_Plain | None":
        """What the next :meth:`update` needs to take its sample the plain way (one compiled call,
        the snapshot from ``est``'s fields, then the block step's last part or else the
        refinement's phase if one is pending), when no block step that changes the estimates is
        due on it (at most phase 1 of :class:`_Deferred`: the Stage II fold, which a snapshot's
        views add as they add it before, and the refinement's statistics, which they do not
        read), the stage is settled (no count threshold ahead)
        and the identifier is not frozen; and the lags hold a complete row (after a rejected
        sample or a restart they refill first), so that a valid sample always makes a row: a
        plain call that falls back has rejected its sample or completed a block, whose step runs
        any part of the last one still due first, as :meth:`_take` does.  ``args``: the compiled
        call's arguments of the plain sample that published (within an epoch the block's buffer
        and the estimates in use stay: only the snapshot's fields are new)."""
        dfr = self._deferred
        if (not self._fast or self._frozen or (dfr is not None and dfr.phase == 0) or self._nreg < self.p
                or (self._iv_on and self._niv < self._opts.iv_settle) or self._lags.fill < self._n0):
            return None
        d = est.__dict__
        fields = {k: d[k] for k in _Plain.KEPT}
        if refined:  # the one model of the published maximiser, read by a controller every sample
            fields["model"] = est.model
        if args is None:
            st1 = self._stage1
            assert isinstance(st1, RLSStage1)
            cf, ci = self._plain_cf, self._plain_ci  # the identifier's (one epoch at a time)
            self._fill_plain(cf, ci, self._aux.ab, st1.ls.theta, st1.iv.theta, self._lims, self._dims, self._iv_on,
                             st1.iv.stable)
            args = (self._rows.buf, self._lags.v, cf, ci)
        return _Plain(fields, args, self._refiner.reported if self._refiner is not None else None)

    def update_many(self, u: Iterable[float], y: Iterable[float]) -> Estimate | None:
        """Take a sequence of samples; return the estimate after the last one.

        Bit-identical to :meth:`update` on each pair; ``None`` for empty input.
        """
        self._plain = None
        ua, ya = np.asarray(u), np.asarray(y)
        if ua.dtype.kind not in "fiu" or ya.dtype.kind not in "fiu":
            ul = ua.reshape(-1).tolist() if isinstance(u, np.ndarray) else list(u)
            yl = ya.reshape(-1).tolist() if isinstance(y, np.ndarray) else list(y)
            if len(ul) != len(yl):
                raise DataError(f"u and y differ in length ({len(ul)} vs {len(yl)})")
            if not ul:
                return None
            for ui, yi in zip(ul, yl):
                self._take_any(ui, yi)
            return self.estimate()
        if ua.dtype != np.float64 or ua.ndim != 1:
            ua = np.asarray(ua, dtype=float).reshape(-1)
        if ya.dtype != np.float64 or ya.ndim != 1:
            ya = np.asarray(ya, dtype=float).reshape(-1)
        if ua.size != ya.size:
            raise DataError(f"u and y differ in length ({ua.size} vs {ya.size})")
        if ua.size == 0:
            return None
        if self._fast and not self._frozen:
            self._take_fast(np.ascontiguousarray(ua), np.ascontiguousarray(ya))
        else:
            self._take(ua.tolist(), ya.tolist())
        return self.estimate()

    def _take_any(self, u: Any, y: Any) -> None:
        """One sample of any type: a string, a boolean or a non-number is rejected."""
        if isinstance(u, (str, bytes, bool, np.bool_)) or isinstance(y, (str, bytes, bool, np.bool_)):
            self._reject()
            return
        try:
            u = float(u)
            y = float(y)
        except (TypeError, ValueError):
            self._reject()
            return
        if self._fast and not self._frozen:
            self._u1[0], self._y1[0] = u, y
            self._take_fast(self._u1, self._y1)
        else:
            self._take([u], [y])

    def _reject(self) -> None:
        self._rejected += 1
        self._lags.restart()

    def _take(self, us: list[float], ys: list[float]) -> None:
        """The sample loop (floats): validity and the auxiliary simulation per sample, rows
        built in runs of consecutive samples (:meth:`_build`), a block step when a block fills.

        Bad samples (NaN, infinity, ``|u|`` or ``|y|^r`` above 1e150) are rejected and
        restart the lag buffers.
        """
        lags, aux, rows, ref = self._lags, self._aux, self._rows, self._refiner
        n0, K, ylim, frozen = self._n0, rows.size, self._ylim, self._frozen
        pend_y: list[float] = []
        pend_u: list[float] = []
        pend_s: list[float] = []
        lag: tuple[list[float], list[float], list[float]] | None = None
        for u, y in zip(us, ys):
            if not (abs(u) <= _MAX_ABS and abs(y) <= ylim):  # also false for NaN
                self._build(lag, pend_y, pend_u, pend_s)
                lag = None
                self._reject()
                continue
            if self._deferred is not None:
                # the next of the last block's steps (see _end_block); rows first, so that
                # the rows of every split see the same estimates
                self._build(lag, pend_y, pend_u, pend_s)
                lag = None
                self._run_deferred(once=True)
            elif ref is not None and ref.pending and not frozen:
                ref.step()  # the refinement's work of the last block, one phase per sample
            s = aux.output(lags, u)
            if lags.fill >= n0:
                if lag is None:
                    lag = lags.oldest_first()
                pend_y.append(y)
                pend_u.append(u)
                pend_s.append(s)
                if frozen:
                    self._build(lag, pend_y, pend_u, pend_s)
                    lag = None
                else:
                    self._nreg += 1
                    if self._iv_on:
                        self._niv += 1
                    if rows.m + len(pend_y) == K:
                        self._build(lag, pend_y, pend_u, pend_s)
                        lag = None
                        self._end_block()
            if not frozen:
                self._n += 1
            lags.push(y, u, s)
        self._build(lag, pend_y, pend_u, pend_s)

    def _take_fast(self, us: np.ndarray, ys: np.ndarray, first: tuple[Any, ...] | None = None) -> None:
        """:meth:`_take` by the compiled per-sample path (:mod:`~online_wiener.online.rowkernels`),
        which stops where a block step is due; the refinement's phases of the samples it took run
        when it returns (:meth:`LikelihoodRefiner.advance`: the rows and the refinement do not
        depend on each other, so the order is that of :meth:`_take` for each of them).  ``first``:
        what the kernel returned for a first call already made (:meth:`update`)."""
        lags, aux, rows, st1 = self._lags, self._aux, self._rows, self._stage1
        assert isinstance(st1, RLSStage1)
        kernel = self._kernel
        i, skip, worked, N = 0, False, False, us.shape[0]
        while True:
            ref = self._refiner
            # a block step due stops the call before its sample; the refinement's phases of the
            # samples taken are counted and run when it returns
            if first is None:
                if not skip and self._deferred is not None and i < N:
                    u, y = us[i], ys[i]
                    if abs(u) <= _MAX_ABS and abs(y) <= self._ylim:  # the call would stop before it (DUE)
                        self._run_deferred(once=True)
                        self._row_error = None
                        skip = worked = True
                        continue
                first = kernel(us, ys, i, skip, self._deferred is not None, ref is not None and ref.pending, lags.fill,
                               rows.m, self._niv, self._iv_on, st1.iv.stable, rows.buf, lags.v, aux.ab, st1.ls.theta,
                               st1.iv.theta, self._dims, self._lims)
            i, ev, lags.fill, rows.m, dn, dreg, div, drej, err, counted = first
            first = None
            if counted:
                assert ref is not None
                ref.advance(counted)
            self._n += dn
            self._nreg += dreg
            self._niv += div
            self._rejected += drej
            if dreg:
                self._row_error = err
            if ev == rowkernels.END:
                if not (worked or counted):
                    rows.prepare()  # the next block's buffers, on a call without other work
                return
            worked = True
            if ev == rowkernels.DUE:
                self._run_deferred(once=True)
                self._row_error = None
                skip = True
            else:
                self._end_block(err)
                skip = False
                if i == N:
                    return

    def _build(self, lag: tuple[list[float], list[float], list[float]] | None, ys: list[float],
               us: list[float], ss: list[float]) -> None:
        """Rows of the pending samples (emptied); the per-row work of Stage I (Kalman) and of
        the paper's Stage II instruments, which use the estimate at each row."""
        if not ys:
            return
        assert lag is not None
        rows, stage1 = self._rows, self._stage1
        if self._frozen:  # the prediction error only
            rows.build(lag, ys, us, ss, "x", None, advance=False)
            self._error = ys[-1] - float(rows.X[rows.m] @ self._theta_cur())
        else:
            iv = self._iv_on
            paper = iv and self._opts.instruments != "simulated"
            parts = "x" + ("z" if iv and stage1.uses_instruments else "") + ("q" if iv else "")
            m0, k = rows.m, len(ys)
            rows.build(lag, ys, us, ss, parts, self._aux.a if iv and not paper else None)
            if paper or stage1.adapts_per_row:
                for t in range(k):
                    if paper:
                        # the estimate in use at row t: niv counted the rows t..k-1 already
                        theta = stage1.theta(self._reports_iv(self._niv - (k - t)))
                        rows.paper_instrument_row(m0 + t, self._lags, theta, self._aux.a)
                    self._resets += stage1.observe(rows.X[m0 + t], ys[t])
        ys.clear()
        us.clear()
        ss.clear()

    # ------------------------------------------------------------------ block
    def _end_block(self, error: float | None = None) -> None:
        """The block step, first part (on the sample that completes the block): fold the block
        into the LS sums, solve LS, refresh the auxiliary model, start the IV phase when due.
        The next parts (:meth:`_run_deferred`) run one per sample on the next samples taken:
        the IV fold, the IV solve and the residual variance, then the Stage II fold and the
        refinement's statistics; so no sample carries the whole block step.  Until they run,
        the snapshots add the block's rows to the Stage II and IV sums as they add the
        unfinished block's.  ``error``: the compiled path's prediction error of the block's
        last row (the reference computes it here)."""
        rows, m = self._rows, self._rows.m
        if m == 0:
            return
        self._run_deferred()  # (a block of one row after a freeze)
        X, Z, Y, Q2, Z2 = rows.filled()
        self._error = float(Y[m - 1]) - float(X[m - 1] @ self._theta_cur()) if error is None else error
        decay, w = block_weights(self._opts.forgetting, m)
        sums = rows.sums() if self._fast else None
        self._resets += self._stage1.add_block(X, None, Y, decay, w, sums)
        iv = self._iv_on
        refine = self._refiner is not None and iv and self._niv >= self._opts.iv_settle
        self._deferred = _Deferred(X, Z if iv and self._stage1.uses_instruments else None, Y, refine, sums,
                                   Z2 if iv else None, Q2 if iv else None)
        rows.m = 0
        if self._nreg >= self.p and not self._aux.hold:
            self._projections += self._aux.refresh(self._stage1.linear_theta())
        if not iv and self._nreg >= self._opts.iv_start:
            # start the IV sums (from the prior alone; see the module notes)
            self._iv_on = True
            self._stage1.start_iv()
        rows.renew()  # snapshots keep views of the old buffers

    def _run_deferred(self, once: bool = False) -> None:
        """The due parts of the last block step (:meth:`_end_block`): every one, or with ``once``
        the next one (phase 0: the IV fold, the IV solve, the residual variance; phase 1: the
        Stage II fold, the refinement's statistics)."""
        while self._deferred is not None:
            dfr = self._deferred
            self._deferred = dfr.next()
            X, Y = dfr.X, dfr.Y
            decay, w = block_weights(self._opts.forgetting, Y.size)
            if dfr.phase == 0:
                if dfr.Z is not None:
                    self._resets += self._stage1.add_iv_block(X, dfr.Z, Y, decay, w, dfr.sums)
                self._residual.add_block(X, Y, self._theta_cur(), decay, w)
            else:
                if dfr.Z2 is not None:
                    assert dfr.Q2 is not None
                    self._resets += self._stage2.add_block(dfr.Z2, dfr.Q2, decay, w, dfr.sums)
                if dfr.refine:
                    assert self._refiner is not None
                    self._refiner.add_block(X, Y, decay, w, self._refiner_starts, dfr.sums)
            if once:
                return

    def _refiner_starts(self) -> list[Callable[[], np.ndarray]]:
        """Starting points the refinement may take, as of this block: the two-stage model of the
        completed blocks (when reported: the IV estimate their block steps solved, and Stage II
        (48) on their sums with it, or (20)/(38); solved when the refinement calls for it) and the
        LS-type linear part with ``g(y) = y``.  Both from the blocks the refinement's statistics
        hold, without a solve of the unfinished block's rows."""
        na, nb, r = self.na, self.nb, self.r
        cands: list[Callable[[], np.ndarray]] = []
        if self._nreg >= self.p and self._reports_iv():
            theta = self._stage1.theta(True)
            view = self._stage2.view(None, None, self._opts.forgetting) if self._niv >= self._opts.iv_settle else None
            cands.append(functools.partial(self._two_stage_point, theta, view, na, nb, r))
        t = self._stage1.linear_theta()
        ls = np.concatenate((t[:na], t[na : na + nb], np.zeros(r)))
        cands.append(lambda: ls)
        return cands

    @staticmethod
    def _two_stage_point(theta: np.ndarray, view: Stage2View | None, na: int, nb: int, r: int) -> np.ndarray:
        """``(a, b, gamma_0, gamma_2..r)`` of the Stage I ``theta`` with Stage II's ``gamma`` (or
        that of (20)/(38) when Stage II has none)."""
        gamma = point_gamma(view, theta, na, nb, r)
        return np.concatenate((theta[: na + nb], [gamma[0]], gamma[2:]))

    # --------------------------------------------------------------- snapshot
    def estimate(self) -> Estimate:
        """The current estimate: an immutable snapshot including every sample so far.

        Cheap to take: it holds references to the sums (replaced, never
        modified in place) and views of the unfinished block's rows (rows
        written once; a block step starts new buffers); solves happen when the
        snapshot is read.
        """
        return self._snapshot(self._refined())

    def _snapshot(self, refined: bool) -> Estimate:
        """:meth:`estimate`, with or without the refinement (the Stage I/II estimate it starts from).

        What the Stage I/II estimate needs is captured as references (the sums are replaced, never
        changed in place; rows below ``m`` are written once and a block step starts new
        buffers) and solved when the snapshot is first read: on the compiled path in one compiled
        call (:func:`~online_wiener.online.readout.read`), else through views
        (:meth:`_make_views`).
        """
        rows, st1 = self._rows, self._stage1
        m = rows.m
        iv = self._reports_iv()
        stage: Stage = "warming" if self._nreg < self.p else "ml" if refined else "iv" if iv else "ls"
        error = self._error
        if m:
            if self._fast:
                if self._row_error is None:  # the estimate in use changed since the row was made
                    self._row_error = self._row_error_of(rows.X, rows.Y, m - 1, st1.theta(iv))
                error = self._row_error
            else:
                error = float(rows.Y[m - 1]) - float(rows.X[m - 1] @ st1.theta(iv))
        stage2 = None
        if self._iv_on and self._niv >= self._opts.iv_settle and stage != "warming":
            stage2 = self._stage2.G2, self._stage2.S2
        dfr = self._deferred  # the views add what of it is still to fold (its Z, Z2); the refinement's statistics are not read
        lam, cap = self._opts.forgetting, st1.capture(iv)
        views: tuple[Any, tuple[Any, ...]] | None = None
        reader: tuple[Any, ...] | None = None
        if self._fast:  # read in one compiled call (readout.read)
            assert isinstance(st1, RLSStage1)
            reader = (cap, st1.G0, iv, dfr, rows.buf, rows.size, lam, self._iv_on, stage2)
        else:
            views = (self._make_views, (st1.view_of, cap, iv, dfr, rows.X, rows.Z, rows.Y, rows.Q2, rows.Z2, stage2, lam))
        return Estimate._of({
            "stage": stage,
            "sigma2": self._residual.sigma2,
            "rejected": self._rejected,
            "projections": self._projections,
            "resets": self._resets,
            "frozen": self._frozen,
            "delay": self.delay,
            "_orders": self._orders,
            "_views": views,
            "_reader": reader,
            "_refined": self._refiner.reported if refined and self._refiner is not None else None,
        }, self._n, error, m)

    @staticmethod
    def _make_views(m: int, view_of: Any, cap: Any, iv: bool, dfr: _Deferred | None, Xb: np.ndarray, Zb: np.ndarray,
                    Yb: np.ndarray, Q2b: np.ndarray, Z2b: np.ndarray, stage2: tuple[np.ndarray, np.ndarray] | None,
                    lam: float) -> tuple[Any, Stage2View | None]:
        """The Stage I view with the unfinished block's rows (the first ``m`` of the buffers), and for IV
        also those of a block whose IV fold is still due (:meth:`_run_deferred`), and the Stage II
        view; from what :meth:`_snapshot` captured only (the reference path and the Kalman
        filter's; the compiled path reads its snapshots by :func:`~online_wiener.online.readout.read`)."""
        X = Z = Y = None
        if m:
            X, Z, Y = Xb[:m], Zb[:m], Yb[:m]
        if iv and dfr is not None and dfr.Z is not None:
            if X is None:
                X, Z, Y = dfr.X, dfr.Z, dfr.Y
            else:
                assert Z is not None and Y is not None
                X, Z, Y = (np.concatenate((a, b)) for a, b in ((dfr.X, X), (dfr.Z, Z), (dfr.Y, Y)))
        view2 = None
        if stage2 is not None:
            Z2: np.ndarray | None = Z2b[:m] if m else None
            Q2: np.ndarray | None = Q2b[:m] if m else None
            if dfr is not None and dfr.Z2 is not None:
                assert dfr.Q2 is not None
                if Z2 is None or Q2 is None:
                    Z2, Q2 = dfr.Z2, dfr.Q2
                else:
                    Z2, Q2 = np.concatenate((dfr.Z2, Z2)), np.concatenate((dfr.Q2, Q2))
            view2 = Stage2View(stage2[0], stage2[1], Z2, Q2, lam)
        return view_of(cap, X, Z, Y, lam), view2

    # ------------------------------------------------------------ persistence
    def __reduce__(self) -> tuple[Any, tuple[dict[str, Any]]]:
        """Copies and pickles go through the state (:meth:`state_dict`, :meth:`from_state_dict`):
        a copy continues bit-identically (a copy of the live object would not: its block rows are
        views of one buffer the compiled path writes, which ``copy.deepcopy`` would part)."""
        return type(self).from_state_dict, (self.state_dict(),)

    def state_dict(self) -> dict[str, Any]:
        """JSON-able state (format version 2, :mod:`online_wiener.online.state`);
        :meth:`from_state_dict` resumes bit-identically.

        Floats survive JSON exactly (``json`` writes the shortest repr that reads
        back to the same double).
        """
        return {
            "format": FORMAT,
            "version": VERSION,
            "package_version": __version__,
            "orders": [self.na, self.nb, self.r],
            "options": self.options,
            "counters": {k: getattr(self, "_" + k) for k in _COUNTERS},
            "lags": self._lags.state_dict(),
            "aux": self._aux.state_dict(),
            "rows": self._rows.state_dict(),
            "stage1": self._stage1.state_dict(),
            "residual": self._residual.state_dict(),
            "stage2": self._stage2.state_dict(),
            "refiner": self._refiner.state_dict() if self._refiner is not None else None,
            "deferred": self._deferred.state_dict() if self._deferred is not None else None,
        }

    @classmethod
    def from_state_dict(cls, d: Mapping[str, Any]) -> "OnlineIdentifier":
        """Rebuild an identifier from :meth:`state_dict` output (this or the first format).

        Raises
        ------
        ConfigError
            If the dict is not a state of this class (missing keys, wrong shapes).
        """
        try:
            d = upgrade(d)
            na, nb, r = (int(v) for v in d["orders"])
            ident = cls(na, nb, r, **d["options"])
            for k, kind in _COUNTERS.items():
                setattr(ident, "_" + k, kind(d["counters"][k]))
            ident._lags.load(d["lags"])
            ident._aux.load(d["aux"])
            ident._rows.load(d["rows"])
            ident._stage1.load(d["stage1"])
            ident._residual = ResidualVariance.from_state_dict(d["residual"])
            ident._stage2.load(d["stage2"])
            if ident._refiner is not None:
                ident._refiner = LikelihoodRefiner.from_state_dict(d["refiner"], na, nb, r)
            # states written before the block step was split have none
            dfr = d.get("deferred")
            ident._deferred = None if dfr is None else _Deferred.from_state_dict(
                dfr, ident.p, ident._rows.Q2.shape[1], r)
            ident._reaccumulate()
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ConfigError(f"not an OnlineIdentifier state: {exc}") from None
        return ident
