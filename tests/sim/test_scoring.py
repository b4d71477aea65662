"""Milestones and success: a hand-over must be seen for the transfer to count."""

from __future__ import annotations

import pytest

from chi0.sim.scoring import Facts, Tracker
from chi0.sim.tasks import get_family, get_task


def _facts(*, picker: str, receiver: str, lifted: bool, pt: bool, pg: bool, rt: bool, rg: bool) -> Facts:
    return Facts(touch={(picker, "box"): pt, (receiver, "box"): rt},
                 grasp={(picker, "box"): pg, (receiver, "box"): rg},
                 on_table={"box": not lifted}, lifted={"box": lifted})


@pytest.mark.parametrize("task", ["transfer_cube", "transfer_cube_mirrored"])
def test_receiver_grabbing_the_cube_alone_is_no_transfer(task):
    spec = get_task(task)
    p, r = spec.roles["picker"], spec.roles["receiver"]
    t = Tracker(spec, get_family(task).rubric)
    t.update(_facts(picker=p, receiver=r, lifted=False, pt=False, pg=False, rt=True, rg=True))
    t.update(_facts(picker=p, receiver=r, lifted=True, pt=False, pg=False, rt=True, rg=True))  # lifted by the receiver
    assert not t.succeeded and "release" not in t.reached and t.score < 100


@pytest.mark.parametrize("task", ["transfer_cube", "transfer_cube_mirrored"])
def test_a_seen_hand_over_then_release_is_a_transfer(task):
    spec = get_task(task)
    p, r = spec.roles["picker"], spec.roles["receiver"]
    t = Tracker(spec, get_family(task).rubric)
    t.update(_facts(picker=p, receiver=r, lifted=True, pt=True, pg=True, rt=False, rg=False))  # picker lifts
    assert not t.succeeded
    t.update(_facts(picker=p, receiver=r, lifted=True, pt=True, pg=True, rt=True, rg=True))  # both hold
    assert not t.succeeded and "handover" in t.observed
    t.update(_facts(picker=p, receiver=r, lifted=True, pt=False, pg=False, rt=True, rg=True))  # picker lets go
    assert t.succeeded and t.score == 100
