"""`fsd run`'s start order: the one-shot simulator waits for every other child's first health message."""

from __future__ import annotations

from services.runtime import supervisor as sv


def test_oneshot_held_until_every_other_child_reported_health(capsys) -> None:
    sup = sv.Supervisor(["gateway", "lidar"], start_router=True, extra=[("recorder", ["true"])],
                        oneshot=[("sim", ["true"])], hold_oneshot=True)
    sim = next(c for c in sup.children if c.name == "sim")
    assert sup._held(sim, now=100.0)
    for c in sup.children:
        if c.name in ("gateway", "lidar"):
            c.health = object()  # type: ignore[assignment]
    assert sup._held(sim, now=101.0)  # the recorder has not reported yet (the router never does)
    next(c for c in sup.children if c.name == "recorder").health = object()  # type: ignore[assignment]
    assert not sup._held(sim, now=102.0)


def test_oneshot_starts_anyway_after_the_limit_and_without_hold(capsys) -> None:
    sup = sv.Supervisor(["gateway"], start_router=False, oneshot=[("sim", ["true"])], hold_oneshot=True)
    sim = next(c for c in sup.children if c.name == "sim")
    assert sup._held(sim, now=10.0)
    assert not sup._held(sim, now=10.0 + sv.HOLD_MAX_S + 1)
    assert "reported no health" in capsys.readouterr().err
    free = sv.Supervisor(["gateway"], start_router=False, oneshot=[("sim", ["true"])])
    assert not free._held(next(c for c in free.children if c.name == "sim"), now=0.0)
