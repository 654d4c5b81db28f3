"""The orchestrator watch (``net.watch``) that hosts and the recorder share:
its verdicts from plain clock values and router states, no Zenoh."""

from __future__ import annotations

import pytest

from net.watch import TOKEN_GRACE_S, OrchestratorWatch, Verdict


def router_up() -> bool:
    return True


def router_down() -> bool:
    return False


def never() -> bool:
    raise AssertionError("the router was asked while the token was there")


def test_a_present_token_never_asks_the_router() -> None:
    w = OrchestratorWatch(30.0)
    assert w.check(0.0, never) is Verdict.ON
    w.down(1.0)
    w.up()
    assert w.check(100.0, never) is Verdict.ON


def test_a_token_gone_while_the_router_is_there_ends_the_run_after_the_grace() -> None:
    w = OrchestratorWatch(30.0)
    w.down(10.0)
    assert w.check(10.1, router_up) is Verdict.ON  # the grace starts when the router is seen
    assert w.check(10.1 + TOKEN_GRACE_S, router_up) is Verdict.ON
    assert w.check(10.2 + TOKEN_GRACE_S, router_up) is Verdict.ORCHESTRATOR_GONE
    assert w.outages == 0


def test_the_token_back_within_the_grace_goes_on_without_a_gap() -> None:
    w = OrchestratorWatch(30.0)
    w.down(10.0)
    assert w.check(10.5, router_up) is Verdict.ON
    assert w.up() is False
    assert w.check(100.0, never) is Verdict.ON


def test_a_router_outage_within_the_window_is_a_gap_and_restarts_the_grace() -> None:
    w = OrchestratorWatch(5.0)
    w.down(10.0)
    assert w.check(10.5, router_up) is Verdict.ON
    assert w.check(11.0, router_down) is Verdict.ON and w.outages == 1
    assert w.check(14.9, router_down) is Verdict.ON and w.outages == 1  # one outage, counted once
    # The router back: the grace counts from then, not from the token's loss.
    assert w.check(15.0, router_up) is Verdict.ON
    assert w.check(15.0 + TOKEN_GRACE_S, router_up) is Verdict.ON
    assert w.up() is True  # the token back after an outage: a gap
    assert w.up() is False and w.outages == 1


def test_a_router_not_back_within_the_window_is_lost() -> None:
    w = OrchestratorWatch(5.0)
    w.down(10.0)
    assert w.check(14.9, router_down) is Verdict.ON
    assert w.check(15.0, router_down) is Verdict.ROUTER_LOST


@pytest.mark.parametrize(("relink", "verdict_at_half"), [(0.0, Verdict.ORCHESTRATOR_GONE), (1.0, Verdict.ON)])
def test_without_a_window_the_routers_loss_is_the_orchestrators_unless_it_relinks(
    relink: float, verdict_at_half: Verdict
) -> None:
    """``--router-window 0``: the router is the orchestrator's own. A host
    leaves at once; the recorder (``relink``) lets a closed link come back."""
    w = OrchestratorWatch(0.0, relink)
    w.down(10.0)
    assert w.check(10.5, router_down) is verdict_at_half
    assert w.check(11.0, router_down) is Verdict.ORCHESTRATOR_GONE


def test_an_outage_is_noted_as_the_token_goes_even_if_over_by_the_next_check() -> None:
    w = OrchestratorWatch(30.0)
    assert w.note_router(False) is False  # the token there: no outage of the orchestrator's
    w.down(10.0)
    assert w.note_router(False) is True
    assert w.note_router(False) is False and w.outages == 1
    assert w.check(10.1, router_up) is Verdict.ON
    assert w.up() is True


def test_each_loss_of_the_token_is_its_own_outage() -> None:
    w = OrchestratorWatch(30.0)
    for k in range(3):
        w.down(10.0 * k)
        w.down(10.0 * k + 1)  # again while gone: still the first time
        assert w.gone == 10.0 * k
        assert w.check(10.0 * k + 2, router_down) is Verdict.ON
        assert w.up() is True
    assert w.outages == 3
