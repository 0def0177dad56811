"""The randomly drawn novelty suite (issue 26, part 7): seeded, every class, within range."""

from capa.rl.aba import draws
from capa.rl.envs.changes import Changes


def test_a_draw_is_seeded_and_covers_every_class():
    assert draws.draw(30, 5) == draws.draw(30, 5) and draws.draw(30, 5) != draws.draw(30, 6)
    many = draws.draw(300, 1)
    assert {c.klass for c in many} == set(draws.CLASSES)
    for case in many:
        parsed = Changes.parse(case.change, case.change_steps)
        if case.klass == "pair":
            assert len(parsed.parts) == 2
        if case.klass == "noise onset":
            assert case.change == "push=1" and 0.01 <= case.noise <= 0.1
        if case.klass == "ramp":
            assert parsed.ramps and 5_000 <= case.change_steps <= 40_000
        if case.klass == "out of range" and parsed.parts[0].kind == "delay":
            assert 3 <= parsed.delay <= 6
        if case.klass == "harmless":
            assert parsed.parts[0].kind in ("push", "offset")


def test_a_ramps_onset_is_where_it_passes_one_and_a_half_times_its_start():
    assert draws.Case("ramp", "drift=3", change_steps=20_000).onset_steps() == 5_000  # 1 + 2 x 1/4 = 1.5
    assert draws.Case("ramp", "drift_push=0.5", change_steps=9_000).onset_steps() == 6_000  # 1 - 0.5 x 2/3 = 1/1.5
    assert draws.Case("dynamics", "gravity=3").onset_steps() == 0
    assert draws.Case("ramp", "drift=1.2", change_steps=100).onset_steps() == 100  # never gets there: the end
