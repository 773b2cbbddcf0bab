"""The saved-state format of :class:`~online_wiener.online.identifier.OnlineIdentifier`.

Version 2 (written now)::

    {"format": "online-wiener/OnlineIdentifier", "version": 2, "package_version": str,
     "orders": [na, nb, r], "options": {...},          # Options.to_dict()
     "counters": {...}, "lags": {...}, "aux": {...}, "rows": {...},
     "stage1": {...}, "residual": {...}, "stage2": {...}, "refiner": {...} | null}

one entry per component, each written by the component's own ``state_dict``.  Entries added
since without a version change (a state without them reads as before them): the option
``delay`` (absent: 1, the default), and in ``refiner`` the keys ``pending``, ``steps``,
``status`` (the iterations of the last block) and ``reported`` (the published maximiser:
``{"phi", "current": true}`` when it is the maximiser of the current statistics, else also
their ``S``, ``Nw``, ``hn``, ``hs``; absent: the saved iterate was the reported estimate, as
the refinement of that time reported it), and ``deferred`` (``{"X", "Z", "Y", "refine"}``: a
completed block whose IV fold, residual variance and refinement statistics are still due,
saved between the sample that completed it and the next one; ``Z`` null when the IV sums do
not take it; absent or null: none).

Version 1 (read only): ``"format": "online-wiener/OnlineIdentifier/1"`` with
``"version"`` the package version and the identifier's private attributes flattened into
``"scalars"``, ``"arrays"``, ``"lists"`` (and ``"kalman"``); :func:`upgrade` maps it to
version 2 (the lag buffers kept powers, version 2 keeps the values the powers are made
from: the powers are recomputed by the same repeated multiplication, so nothing changes).
"""

from __future__ import annotations

from typing import Any, Mapping

__all__ = ["FORMAT", "VERSION", "upgrade"]

FORMAT = "online-wiener/OnlineIdentifier"
VERSION = 2
_FORMAT_V1 = "online-wiener/OnlineIdentifier/1"


def upgrade(d: Mapping[str, Any]) -> Mapping[str, Any]:
    """``d`` in the current format (``ValueError``/``KeyError`` when it is no state at all)."""
    if d.get("format") == FORMAT and d.get("version") == VERSION:
        return d
    if d.get("format") == _FORMAT_V1:
        return _from_v1(d)
    raise ValueError(f"unknown format {d.get('format')!r} (version {d.get('version')!r})")


def _from_v1(d: Mapping[str, Any]) -> dict[str, Any]:
    sc, ar, li = d["scalars"], d["arrays"], d["lists"]
    options = d["options"]
    if options.get("mode") == "kalman":
        stage1: dict[str, Any] = {"x": d["kalman"]["x"], "P": d["kalman"]["P"]}
    else:
        stage1 = {"ls": {"G": ar["G_ls"], "h": ar["h_ls"], "theta": ar["theta_ls"]},
                  "iv": {"G": ar["G_iv"], "h": ar["h_iv"], "theta": ar["theta_iv"], "Szz": ar["Szz"],
                         "stable": sc["iv_ok"]}}
    first = [row[0] for row in li["ypl"]], [row[0] for row in li["spl"]], [row[0] for row in li["s2pl"]]
    return {
        "format": FORMAT,
        "version": VERSION,
        "orders": d["orders"],
        "options": options,
        "counters": {k: sc[k] for k in ("n", "nreg", "niv", "rejected", "projections", "resets", "frozen",
                                        "iv_on", "error")},
        "lags": {"fill": sc["fill"], "y": first[0], "u": li["ul"], "s": first[1], "st": first[2]},
        "aux": {"a": li["aux_a"], "b": li["aux_b"], "hold": sc["aux_hold"]},
        "rows": {"m": sc["m"], "X": ar["Xb"], "Z": ar["Zb"], "Y": ar["Yb"], "Q2": ar["Q2b"], "Z2": ar["Z2b"]},
        "stage1": stage1,
        "residual": {"sigma2": sc["sigma2"], "wsum": sc["wsum"]},
        "stage2": {"G2": ar["G2"], "S2": ar["S2"]},
        "refiner": {"on": sc["ml_on"], "blocks": sc["ml_blocks"], "phi": ar["phi"], "S": ar["S"], "Nw": sc["Nw"],
                    "hist": {"n": ar["hn"], "s": ar["hs"], "delta": sc["hdelta"], "origin": sc["horigin"]}},
    }
