"""The operator's controls of an online identifier: what ``<prefix>/<plant>/control`` does.

One home for the meaning of a control, used by the service when it accepts one and by the
replay when it applies a recorded one at the same ``seq``:

=============  ==============================================================
``reset``      :meth:`OnlineIdentifier.reset`: forget everything (options kept)
``freeze``     :meth:`OnlineIdentifier.freeze`: predict without adapting
``unfreeze``   :meth:`OnlineIdentifier.unfreeze`
``set``        :meth:`OnlineIdentifier.set_option` of an option that may change
               live (:attr:`OnlineIdentifier.LIVE_OPTIONS`: ``forgetting``)
=============  ==============================================================

With the online delay search (``serve --delay auto LO HI``, a
:class:`~online_wiener.online.delay_search.DelaySearch` next to the identifier):
``reset`` also resets the search (a new search from its start delay), ``freeze``
stops feeding it too (the reported delay and model stop moving), ``unfreeze``
restarts its lags (the samples of the frozen time are a gap for it), ``set
forgetting`` sets its forgetting factor too.
"""

from __future__ import annotations

from typing import Any, Mapping

from .errors import ConfigError

__all__ = ["apply_control"]


def apply_control(ident: Any, control: Mapping[str, Any], search: Any = None) -> None:
    """Apply a parsed control (:func:`online_wiener.contract.parse_control`) to ``ident``
    (and to its delay search ``search``, when there is one: see the module notes).

    Raises
    ------
    ConfigError
        When the control is not allowed now (freeze of a frozen identifier,
        unfreeze of one that is not, set of an option that cannot change live or
        a bad value); nothing is changed then.

    Examples
    --------
    >>> from online_wiener import OnlineIdentifier
    >>> ident = OnlineIdentifier(1, 1, 2)
    >>> apply_control(ident, {"command": "freeze"}); ident.frozen
    True
    >>> apply_control(ident, {"command": "freeze"})
    Traceback (most recent call last):
    ...
    online_wiener.errors.ConfigError: the identifier is already frozen
    """
    cmd = control["command"]
    if cmd == "reset":
        ident.reset()
        if search is not None:
            search.reset()
    elif cmd == "freeze":
        if ident.frozen:
            raise ConfigError("the identifier is already frozen")
        ident.freeze()
    elif cmd == "unfreeze":
        if not ident.frozen:
            raise ConfigError("the identifier is not frozen")
        ident.unfreeze()
        if search is not None:
            search.restart_lags()
    elif cmd == "set":
        ident.set_option(control["option"], control["value"])
        if search is not None and control["option"] == "forgetting":
            search.forgetting = float(control["value"])
    else:
        raise ConfigError(f"unknown command {cmd!r}")
