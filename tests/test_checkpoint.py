"""Checkpoints are data (issue 32): every learner's run continues from one exactly as from the
live state, and reading one runs nothing it names."""

from __future__ import annotations

import dataclasses
import io
import json

import numpy as np
import pytest
import torch

from capa.rl.aba import checkpoint
from capa.rl.aba import experiment as aba
from capa.rl.learners import make_config


def _advance(state: aba.ABAState, steps: int) -> None:
    count = [0]

    def stop() -> bool:
        count[0] += 1
        return count[0] > steps

    aba.advance(state, every_seconds=1e9, should_stop=stop)


def _outcome(state: aba.ABAState) -> tuple:
    return (
        [dataclasses.asdict(t) for t in state.logs],
        getattr(state.learner, "events", None),
        state.obs.tolist(),
        state.total_steps,
    )


@pytest.mark.parametrize("learner", ["q", "pg", "ddqn", "ac", "ppo", "capa"])
def test_a_run_continues_from_its_checkpoint_exactly_as_from_the_live_state(learner):
    config = aba.ABAConfig(trials=2, max_epochs=30, success_window=5, change="invert+swap=0,2")
    overrides = {"warmup": "300", "calibration": "300"} if learner == "capa" else {}
    state = aba.start(learner, make_config(learner, overrides), config)
    _advance(state, 1500)
    blob = checkpoint.dumps(state)
    assert blob.startswith(b"PK")  # an npz archive, not a pickle
    back = checkpoint.loads(blob)
    assert isinstance(back, aba.ABAState) and back is not state
    _advance(state, 1500)
    _advance(back, 1500)
    assert _outcome(back) == _outcome(state)


def test_objects_met_twice_and_tensors_sharing_storage_stay_shared():
    base = torch.arange(12.0)
    parameter = torch.nn.Parameter(torch.ones(3))
    state = {
        "whole": base,
        "view": base[2:8].view(2, 3),
        "twice": [parameter, parameter],
        "rng": np.random.default_rng(5),
        "scalar": np.float32(0.1),
        "keys": {(1, 2): "pair", 3: "int"},
    }
    back = checkpoint.loads(checkpoint.dumps(state))
    back["whole"][3] = -1.0
    assert back["view"][0, 1].item() == -1.0  # still a view of the same storage
    assert back["twice"][0] is back["twice"][1] and isinstance(back["twice"][0], torch.nn.Parameter)
    assert back["rng"].random() == np.random.default_rng(5).random()
    assert back["scalar"] == np.float32(0.1) and back["scalar"].dtype == np.float32
    assert back["keys"] == {(1, 2): "pair", 3: "int"}


def test_what_a_checkpoint_cannot_say_is_refused_when_written():
    class Holder:
        pass

    with pytest.raises(checkpoint.Uncheckpointable, match="function"):
        checkpoint.dumps({"callback": lambda: None})
    with pytest.raises(checkpoint.Uncheckpointable, match="Holder"):
        checkpoint.dumps([Holder()])  # not one of capa's classes
    with pytest.raises(checkpoint.Uncheckpointable, match="objects"):
        checkpoint.dumps(np.array([object()]))


def _crafted(root: dict) -> bytes:
    buffer = io.BytesIO()
    skeleton = json.dumps({"format": checkpoint.FORMAT, "root": root}).encode()
    np.savez(buffer, skeleton=np.frombuffer(skeleton, dtype=np.uint8))
    return buffer.getvalue()


def test_reading_a_crafted_checkpoint_runs_nothing_and_says_why():
    for root, said in (
        ({"id": 0, "object": "os._wrap_close", "attrs": {}}, "may not hold a os._wrap_close"),
        ({"id": 0, "enum": "subprocess.Popen", "name": "x"}, "may not hold a subprocess.Popen"),
        ({"id": 0, "function": "os.system"}, "unreadable"),
        ({"id": 0, "generator": "os"}, "not a random generator"),
        (
            {"id": 0, "tensor": {"storage": 0, "offset": 0, "size": [1], "stride": [1], "dtype": "load"}},
            "not a tensor type",
        ),
        ({"id": 0, "array": 7}, "unreadable"),
    ):
        with pytest.raises(checkpoint.CheckpointError, match=said):
            checkpoint.loads(_crafted(root))
    with pytest.raises(checkpoint.OtherFormat, match="format 1-4, pickled"):
        checkpoint.loads(b"\x80\x05N.")
    with pytest.raises(checkpoint.CheckpointError, match="not a capa checkpoint"):
        checkpoint.loads(b"PK\x03\x04 damaged")


def _renamed(blob: bytes, moves: dict[str, str]) -> bytes:
    """The blob with its classes named as `moves` says (new module -> old), arrays unchanged."""
    with np.load(io.BytesIO(blob), allow_pickle=False) as archive:
        members = {k: archive[k] for k in archive.files}
    text = members[checkpoint.SKELETON].tobytes().decode("utf-8")
    for new, old in moves.items():
        text = text.replace(f'"{new}.', f'"{old}.')
    members[checkpoint.SKELETON] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, **members)
    return buffer.getvalue()


def test_a_checkpoint_written_before_the_modules_moved_still_loads():
    config = aba.ABAConfig(trials=2, max_epochs=10, success_window=5)
    state = aba.start("ddqn", make_config("ddqn", {}), config)
    _advance(state, 300)
    blob = checkpoint.dumps(state)
    old = _renamed(blob, {"capa.rl.aba.experiment": "capa.rl.aba", "capa.rl.nn.stacked": "capa.rl.learners.nets"})
    assert b"capa.rl.learners.nets." in old and b"capa.rl.nn.stacked." not in old
    back = checkpoint.loads(old)
    _advance(state, 300)
    _advance(back, 300)
    assert _outcome(back) == _outcome(state)
