"""The service's warm-up: a simulated plant of any orders that takes each option set's
identifier through its stages, without a rejection, before the first sample."""

import numpy as np
import pytest

from online_wiener.recursive import OnlineIdentifier
from online_wiener.replay import new_delay_search
from online_wiener.service import identifier
from online_wiener.service.identifier import WARM_SAMPLES, warm_up


@pytest.mark.parametrize("orders", [(1, 1, 1), (1, 1, 2), (2, 2, 5), (3, 2, 4), (2, 3, 6), (4, 3, 2), (6, 6, 2),
                                    (6, 6, 9), (10, 1, 2), (1, 10, 2), (40, 2, 3)])
def test_the_warm_up_takes_the_default_identifier_into_its_refinement(orders):
    ident = OnlineIdentifier(*orders)
    warm_up(ident)
    est = ident.estimate()
    assert (est.n, est.rejected, est.resets) == (WARM_SAMPLES, 0, 0)
    # the refinement has published a maximiser: its kernels ran
    assert est.stage == "ml" and est.model_key is not None
    assert np.isfinite(est.model.gamma).all()


@pytest.mark.parametrize("options, stage", [
    ({"refine": None}, "iv"),
    ({"forgetting": 0.999}, "ml"),
    ({"delay": 3}, "ml"),
    ({"mode": "kalman", "refine": None}, "ls"),  # LS-type
])
def test_the_warm_up_runs_each_option_set_to_its_last_stage(options, stage):
    ident = OnlineIdentifier(2, 2, 3, **options)
    warm_up(ident)
    est = ident.estimate()
    assert (est.stage, est.rejected) == (stage, 0)


def test_the_warm_up_feeds_the_delay_search_too():
    search = new_delay_search((2, 2, 3), [1, 3], {})
    warm_up(OnlineIdentifier(2, 2, 3), search)
    choice = search.update(0.0, 0.0)
    assert (choice.n, choice.rejected) == (WARM_SAMPLES + 1, 0)
    assert choice.evaluations > 0 and choice.model is not None


def test_the_warm_up_stops_at_its_time_budget(monkeypatch):
    """Orders of hundreds of parameters take seconds over the warm-up's samples: it stops after
    WARM_SECONDS (here none: after its first sample), whatever samples are left."""
    monkeypatch.setattr(identifier, "WARM_SECONDS", 0.0)
    ident = OnlineIdentifier(500, 1, 1)
    warm_up(ident)
    assert ident.estimate().n == 1
