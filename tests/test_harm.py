"""Harm-aware metrics (issue 26, part 6), worked by hand on two small runs."""

from capa.rl.aba import harm


def _run(success, starts, events, cap=10):
    phases = ("A1", "B", "A2")
    return {
        "trials": len(success),
        "condition": "simple",
        "config": {"max_epochs": cap},
        "reports_events": True,
        "success": {p: [s[i] for s in success] for i, p in enumerate(phases)},
        "start_step": {p: [s[i] for s in starts] for i, p in enumerate(phases)},
        "epoch_steps": {p: [[200] * 10 for _ in success] for p in phases},
        "events": events,
    }


def test_a_detection_after_which_the_trial_does_worse_than_ddqn_is_harmful():
    starts = [[0, 2000, 4000], [0, 2000, 4000], [0, 2000, None]]
    detected_b = [{"step": 2001, "event": "alarm"}, {"step": 2021, "event": "remap"}]
    capa = _run(
        success=[[5, 3, 2], [5, None, 4], [5, 7, None]],
        starts=starts,
        events=[detected_b, detected_b + [{"step": 4001, "event": "alarm"}, {"step": 4021, "event": "reload"}], []],
    )  # trial 2: B's change never detected
    ddqn = _run(success=[[5, 6, 2], [5, 8, 3], [5, 6, None]], starts=starts, events=[[], [], []])
    # trial 0, B: detected, 3 epochs against 6 - helpful; A2: not detected.
    assert harm.trial_harm(capa, ddqn, 0, "B") == {"detected": True, "epochs": 3, "ddqn_epochs": 6, "harmful": False}
    assert harm.trial_harm(capa, ddqn, 0, "A2")["detected"] is False
    # trial 1, B: detected, never met the rule (cap 10 -> 11) against DDQN's 8: harmful; A2 4 > 3: harmful.
    assert harm.trial_harm(capa, ddqn, 1, "B") == {"detected": True, "epochs": 11, "ddqn_epochs": 8, "harmful": True}
    assert harm.trial_harm(capa, ddqn, 1, "A2")["harmful"] is True
    # trial 2: worse than DDQN in B (7 > 6) but nothing was detected, so nothing was a response;
    # it never reached A2.
    assert harm.trial_harm(capa, ddqn, 2, "B")["harmful"] is False and harm.trial_harm(capa, ddqn, 2, "A2") is None
    summary = harm.harm(capa, ddqn)
    assert (summary["responses"], summary["detected"], summary["harmful"], summary["helpful"]) == (5, 3, 2, 1)
    assert summary["median_epochs_vs_ddqn"] == 1.0  # of 3 - 6, 11 - 8, 4 - 3
