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
"""

from __future__ import annotations

from typing import Any, Mapping

from .errors import ConfigError

__all__ = ["apply_control"]


def apply_control(ident: Any, control: Mapping[str, Any]) -> None:
    """Apply a parsed control (:func:`online_wiener.contract.parse_control`) to ``ident``.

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
    elif cmd == "freeze":
        if ident.frozen:
            raise ConfigError("the identifier is already frozen")
        ident.freeze()
    elif cmd == "unfreeze":
        if not ident.frozen:
            raise ConfigError("the identifier is not frozen")
        ident.unfreeze()
    elif cmd == "set":
        ident.set_option(control["option"], control["value"])
    else:
        raise ConfigError(f"unknown command {cmd!r}")
