"""Several changes at once, ramps of any quantity over a chosen length, ranges in the message
(issue 26, parts 3 and 5)."""

import json
from dataclasses import replace

import numpy as np
import pytest

from capa.core.errors import InputError
from capa.rl.aba import experiment as aba
from capa.rl.envs import CartPoleABA, CartPoleABAVector
from capa.rl.envs.changes import Change, Changes
from capa.rl.envs.physics import PRESETS, integrate


def test_several_changes_parse_print_and_combine():
    both = Changes.parse("invert+swap=0,2")
    assert str(both) == "invert+swap=0,2" and Changes.parse(str(both)) == both
    assert [c.kind for c in both.parts] == ["invert", "swap"]
    np.testing.assert_array_equal(both.force_factors(2), [-1.0, -1.0])
    assert str(Changes.parse("offset=+0.1")) == "offset=0.1"  # a "+" inside a value is the value's
    assert Changes.parse("delay=2+push=0.5").delay == 2
    np.testing.assert_array_equal(Changes.parse("force_left=0.5+push=2").force_factors(2), [1.0, 2.0])
    p = Changes.parse("gravity=2+length=3").physics(PRESETS["seed"])
    assert (p.gravity, p.length) == (PRESETS["seed"].gravity * 2, PRESETS["seed"].length * 3)


def test_one_sensor_kind_on_several_readings():
    true = np.array([1.0, 2.0, 3.0, 4.0], dtype=np.float32)
    np.testing.assert_allclose(Changes.parse("scale=1:0.5+scale=3:2").read(true), [1.0, 1.0, 3.0, 8.0])
    np.testing.assert_allclose(Changes.parse("bias=0:0.5+bias=3:-1").read(true), [1.5, 2.0, 3.0, 3.0])
    np.testing.assert_array_equal(Changes.parse("swap=0,1+swap=2,3").read(true), [2.0, 1.0, 4.0, 3.0])
    np.testing.assert_array_equal(Changes.parse("flip=0+flip=2").read(true), [-1.0, 2.0, -3.0, 4.0])


def test_sensor_changes_compose_in_the_order_given():
    true = np.array([1.0, 2.0, 3.0, 4.0], dtype=np.float32)
    np.testing.assert_allclose(Changes.parse("bias=1:0.25").read(true), [1.0, 2.25, 3.0, 4.0])
    assert str(Change.parse("bias=3:-0.5")) == "bias=3:-0.5"
    # swap 0 and 2 first, then the (new) reading 0 is scaled by 10, then the angle reading offset
    read = Changes.parse("swap=0,2+scale=0:10+offset=0.1").read(true)
    np.testing.assert_allclose(read, [30.0, 2.0, 1.1, 4.0], rtol=1e-6)
    flipped_then_swapped = Changes.parse("flip=0+swap=0,1").read(true)
    np.testing.assert_array_equal(flipped_then_swapped, [2.0, -1.0, 3.0, 4.0])


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("invert+invert", "each kind of change at most once"),
        ("delay=30+invert+delay=30", "at most once"),
        ("scale=2:0.5+scale=2:3", "reading 2 altered twice by scale"),
        ("swap=0,1+swap=1,2", "reading 1 altered twice by swap"),
        ("offset=0.1+offset=0.05", "reading 2 altered twice by offset"),
        ("offset=0.5", r"offset takes from -0.2095 to 0.2095 \(the pole counts as fallen at 0.2095 rad"),
        ("gravity=500", r"gravity takes from 0 \(excluded\) to 100"),
        ("invert+swap=0", "two readings"),
        ("bias=1", "READING:AMOUNT"),
        ("bias=0:3", "bias takes from -2.4 to 2.4"),
    ],
)
def test_bad_combinations_are_one_clear_error(text, fragment):
    with pytest.raises(InputError, match=fragment):
        Changes.parse(text)
    with pytest.raises(InputError, match="--change-steps 0: out of range; from 1"):
        Changes.parse("drift=2", ramp_steps=0)


@pytest.mark.parametrize(
    "kind, field", [("drift_masspole", "masspole"), ("drift_length", "length"), ("drift", "gravity")]
)
def test_a_ramp_goes_from_x1_to_xk_over_change_steps(kind, field):
    env = CartPoleABA(change=f"{kind}=3", changed=True, change_steps=100)
    env.reset(seed=2)
    seed = PRESETS["seed"]
    for b, factor in ((0, 1.0), (50, 2.0), (100, 3.0), (400, 3.0)):
        env.b_steps = b
        before = tuple(env.state)
        env.step(1)
        expected = integrate(*before, 10.0, replace(seed, **{field: getattr(seed, field) * factor}))
        np.testing.assert_array_equal(env.state, expected)
        env.reset(seed=2)


def test_a_push_ramp_scales_the_force():
    env = CartPoleABA(change="drift_push=0.2", changed=True, change_steps=10)
    env.reset(seed=3)
    env.b_steps = 5
    before = tuple(env.state)
    env.step(1)
    np.testing.assert_array_equal(env.state, integrate(*before, 10.0 * 0.6, PRESETS["seed"]))


def test_abatest_takes_several_changes_and_a_ramp_length(cli):
    result = cli(
        "abatest",
        "--learner",
        "q",
        "--trials",
        "1",
        "--max-epochs",
        "3",
        "--success-window",
        "2",
        "--change",
        "invert",
        "--change",
        "swap=0,2",
        "--change-steps",
        "500",
        "--json",
    )
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["change"] == "invert+swap=0,2"
    bad = cli("abatest", "--learner", "q", "--change", "offset=1")
    assert bad.exit_code == 2 and "offset takes from -0.2095 to 0.2095" in bad.output
    assert "Traceback" not in bad.output


def test_the_run_applies_both_changes_in_b():
    config = aba.ABAConfig(trials=2, max_epochs=3, success_window=2, change="invert + gravity=2")
    assert config.change == "invert+gravity=2"  # stored in one spelling
    env = CartPoleABAVector(2, change=config.change, change_steps=config.change_steps)
    assert env.change == Changes.parse("invert+gravity=2")
    np.testing.assert_array_equal(env._factors, [-1.0, -1.0])
    assert env._changed_physics.gravity == PRESETS["seed"].gravity * 2
    assert Change.parse("invert") in env.change.parts
