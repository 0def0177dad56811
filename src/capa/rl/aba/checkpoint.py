"""A run's checkpoint as data: JSON for its structure, arrays for its numbers, no code.

A checkpoint is read from a database that others may write to (a shared KB), so reading one
must not run anything it names: pickle would call whatever callable the blob names. Here a
checkpoint is an `.npz` archive (read with `allow_pickle=False`) holding one JSON skeleton and
the arrays it points to. The skeleton can say only: a number, string, list, tuple, dict or set;
an array or a tensor (by index); a numpy scalar, dtype or random generator's state; one of
a network's activation functions, by name; or an
object of a class in `allowed()` - capa's own learner, environment and harness classes and the
few torch and gymnasium ones they hold - rebuilt as `cls.__new__(cls)` with its attributes set,
so none of its methods runs. Anything else is refused: when writing (`Uncheckpointable`: a
learner holding a process, as ONA's reasoners) and when reading (`CheckpointError`).

Objects met twice are written once and referred to (a parameter is in its network and in its
optimiser's state), and tensors that share storage still share it when read back (views of
one replay buffer), so a resumed run continues exactly.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections import OrderedDict, defaultdict
from enum import Enum
from functools import cache
from importlib import import_module
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from capa.rl.aba.experiment import CHECKPOINT_FORMAT as FORMAT  # 1-4: pickled by earlier capa versions, refused

if TYPE_CHECKING:
    from collections.abc import Mapping

SKELETON = "skeleton"

_MODULES = (  # every class defined in these may be rebuilt from a checkpoint
    "capa.rl.aba.experiment",
    "capa.rl.envs.changes",
    "capa.rl.envs.physics",
    "capa.rl.envs.vector",
    "capa.rl.learners.base",
    "capa.rl.learners.q",
    "capa.rl.learners.pg",
    "capa.rl.learners.ddqn",
    "capa.rl.learners.ac",
    "capa.rl.learners.ppo",
    "capa.rl.learners.adaptive",
    "capa.rl.nn.stacked",
    "capa.rl.learners.streams",
    "capa.rl.agent.coping",
    "capa.rl.agent.contexts",
    "capa.rl.agent.delay",
    "capa.rl.agent.detector",
    "capa.rl.agent.dyna",
    "capa.rl.agent.forward",
    "capa.rl.agent.planner",
    "capa.rl.agent.search",
    "capa.rl.agent.sensors",
    "capa.rl.nn.ppo",
)
# Where those modules were before the layout of issue 30: a checkpoint written by an older capa
# names its classes so, and still loads (what is allowed stays the same set of classes).
_MOVED = {
    "capa.rl.aba": "capa.rl.aba.experiment",
    "capa.rl.learners.nets": "capa.rl.nn.stacked",
    "capa.rl.ppo": "capa.rl.nn.ppo",
}
_FACTORIES = {"dict": dict, "list": list, "int": int, "float": float, "set": set}  # of a defaultdict
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")
_FUNCTIONS = {"torch.relu": torch.relu, "torch.tanh": torch.tanh}  # a network's activation


class CheckpointError(Exception):
    """The blob is not a checkpoint this capa reads."""


class OtherFormat(CheckpointError):
    """A checkpoint of another capa version (`made_by`: its format)."""

    def __init__(self, made_by: int | str) -> None:
        super().__init__(f"format {made_by}, this one reads {FORMAT}")
        self.made_by = made_by


class Uncheckpointable(Exception):
    """The state holds something a checkpoint cannot say (a process, a function)."""


def _name(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


@cache
def allowed() -> dict[str, type]:
    """Class name -> class, for every class a checkpoint may hold as an object."""
    import gymnasium.spaces

    out: dict[str, type] = {}
    for module in map(import_module, _MODULES):
        out |= {_name(v): v for v in vars(module).values() if isinstance(v, type) and v.__module__ == module.__name__}
    for old, new in _MOVED.items():
        out |= {old + name[len(new) :]: cls for name, cls in list(out.items()) if name.startswith(new + ".")}
    for cls in (
        torch.nn.ParameterList,
        torch.nn.ModuleList,
        torch.nn.Linear,
        torch.nn.Sequential,
        torch.nn.ReLU,
        torch.nn.Tanh,
        torch.optim.Adam,
        gymnasium.spaces.Box,
        gymnasium.spaces.Discrete,
        gymnasium.spaces.MultiDiscrete,
    ):
        out[_name(cls)] = cls
    return out


class _Writer:
    def __init__(self) -> None:
        self.arrays: list[np.ndarray] = []
        self.seen: dict[int, int] = {}  # id(obj) -> reference number
        self.alive: list[Any] = []  # keeps what was seen alive, so no id is reused meanwhile
        self.storages: dict[tuple[int, str], int] = {}  # (data pointer, dtype) -> array index

    def array(self, a: np.ndarray) -> int:
        if a.dtype.hasobject:
            raise Uncheckpointable("an array of Python objects")
        self.arrays.append(np.ascontiguousarray(a))
        return len(self.arrays) - 1

    def tensor(self, t: torch.Tensor) -> dict:
        t = t.detach()
        storage = t.untyped_storage()
        key = (storage.data_ptr(), str(t.dtype))
        if key not in self.storages:
            whole = torch.empty(0, dtype=t.dtype, device=t.device).set_(storage).cpu()
            self.storages[key] = self.array(whole.numpy())
        return {
            "storage": self.storages[key],
            "offset": t.storage_offset(),
            "size": list(t.shape),
            "stride": list(t.stride()),
            "dtype": str(t.dtype).removeprefix("torch."),
        }

    def encode(self, obj: Any) -> Any:
        if obj is None or isinstance(obj, (bool, str)):
            return obj
        if type(obj) in (int, float):
            return obj
        if id(obj) in self.seen:
            return {"ref": self.seen[id(obj)]}
        ref = self.seen[id(obj)] = len(self.seen)
        self.alive.append(obj)
        return {"id": ref, **self._value(obj)}

    def _value(self, obj: Any) -> dict:
        if isinstance(obj, torch.nn.Parameter):
            return {"parameter": self.tensor(obj), "requires_grad": obj.requires_grad}
        if isinstance(obj, torch.Tensor):
            return {"tensor": self.tensor(obj), "requires_grad": obj.requires_grad}
        if isinstance(obj, np.ndarray):
            return {"array": self.array(obj)}
        if isinstance(obj, np.generic):
            return {"scalar": obj.dtype.str, "value": obj.item()}
        if isinstance(obj, np.dtype):
            return {"dtype": obj.str}
        if isinstance(obj, torch.dtype):
            return {"torch_dtype": str(obj).removeprefix("torch.")}
        if isinstance(obj, torch.device):
            return {"device": str(obj)}
        function = next((n for n, f in _FUNCTIONS.items() if f is obj), None)
        if function is not None:
            return {"function": function}
        if isinstance(obj, np.random.Generator):
            bits = obj.bit_generator
            if type(bits).__name__ not in _BIT_GENERATORS:
                raise Uncheckpointable(f"a {type(bits).__name__} generator")
            return {"generator": type(bits).__name__, "state": bits.state}
        if type(obj) is list:
            return {"list": [self.encode(v) for v in obj]}
        if type(obj) is tuple:
            return {"tuple": [self.encode(v) for v in obj]}
        if type(obj) in (set, frozenset):
            return {"set": [self.encode(v) for v in obj], "frozen": type(obj) is frozenset}
        if type(obj) in (dict, OrderedDict, defaultdict):
            items = [[self.encode(k), self.encode(v)] for k, v in obj.items()]
            if type(obj) is defaultdict:
                factory = next((n for n, f in _FACTORIES.items() if f is obj.default_factory), None)
                if factory is None:
                    raise Uncheckpointable(f"a defaultdict of {obj.default_factory!r}")
                return {"defaultdict": items, "factory": factory}
            return {"ordered" if type(obj) is OrderedDict else "dict": items}
        cls = type(obj)
        if allowed().get(_name(cls)) is not cls:
            raise Uncheckpointable(f"a {_name(cls)}")
        if isinstance(obj, Enum):
            return {"enum": _name(cls), "name": obj.name}
        if not hasattr(obj, "__dict__"):
            raise Uncheckpointable(f"a {_name(cls)} without attributes")
        return {"object": _name(cls), "attrs": {k: self.encode(v) for k, v in vars(obj).items()}}


def dumps(state: Any) -> bytes:
    """`state` as a checkpoint blob; `Uncheckpointable` if it holds what a checkpoint cannot say."""
    writer = _Writer()
    skeleton = json.dumps({"format": FORMAT, "root": writer.encode(state)}).encode("utf-8")
    buffer = io.BytesIO()
    members: dict[str, Any] = {SKELETON: np.frombuffer(skeleton, dtype=np.uint8)}
    members |= {f"a{i}": a for i, a in enumerate(writer.arrays)}
    np.savez(buffer, **members)
    return buffer.getvalue()


def format_of(blob: bytes) -> int | str:
    """The format a blob was written in (1-4 are pickles of earlier capa versions)."""
    if not blob.startswith(b"PK"):
        return "1-4, pickled" if blob.startswith(b"\x80") else "unknown"
    try:
        with zipfile.ZipFile(io.BytesIO(blob)) as z, z.open(f"{SKELETON}.npy") as f:
            return int(json.loads(np.lib.format.read_array(f, allow_pickle=False).tobytes())["format"])
    except Exception as err:  # noqa: BLE001 - whatever is wrong with it, it is not a checkpoint
        raise CheckpointError(f"not a capa checkpoint ({type(err).__name__})") from None


class _Reader:
    def __init__(self, arrays: Mapping[str, np.ndarray]) -> None:
        self.arrays = arrays
        self.made: dict[int, Any] = {}
        self.bases: dict[int, torch.Tensor] = {}

    def array(self, i: int) -> np.ndarray:
        return np.array(self.arrays[f"a{int(i)}"])  # a copy the run owns

    def tensor(self, spec: dict) -> torch.Tensor:
        dtype = getattr(torch, spec["dtype"])
        if not isinstance(dtype, torch.dtype):
            raise CheckpointError(f"not a tensor type: {spec['dtype']}")
        i = int(spec["storage"])
        if i not in self.bases:
            self.bases[i] = torch.from_numpy(self.array(i)).to(dtype)
        base = self.bases[i]
        return torch.empty(0, dtype=dtype).set_(
            base.untyped_storage(),
            int(spec["offset"]),
            [int(s) for s in spec["size"]],
            [int(s) for s in spec["stride"]],
        )

    def decode(self, node: Any) -> Any:
        if node is None or isinstance(node, (bool, str, int, float)):
            return node
        if not isinstance(node, dict):
            raise CheckpointError(f"unexpected {type(node).__name__} in the skeleton")
        if "ref" in node:
            return self.made[int(node["ref"])]
        ref = int(node["id"])
        kind = next((k for k in _KINDS if k in node), None)
        if kind is None:
            raise CheckpointError(f"unknown entry {sorted(node)}")
        return _KINDS[kind](self, node, ref)

    def keep(self, ref: int, obj: Any) -> Any:
        self.made[ref] = obj
        return obj


def _parameter(r: _Reader, n: dict, ref: int) -> torch.nn.Parameter:
    return r.keep(ref, torch.nn.Parameter(r.tensor(n["parameter"]), requires_grad=bool(n["requires_grad"])))


def _tensor(r: _Reader, n: dict, ref: int) -> torch.Tensor:
    return r.keep(ref, r.tensor(n["tensor"]).requires_grad_(bool(n["requires_grad"])))


def _generator(r: _Reader, n: dict, ref: int) -> np.random.Generator:
    if n["generator"] not in _BIT_GENERATORS:
        raise CheckpointError(f"not a random generator: {n['generator']}")
    bits = getattr(np.random, n["generator"])()
    bits.state = n["state"]
    return r.keep(ref, np.random.Generator(bits))


def _container(r: _Reader, n: dict, ref: int) -> Any:
    if "list" in n:
        out: list = r.keep(ref, [])
        out.extend(r.decode(v) for v in n["list"])
        return out
    if "tuple" in n:
        return r.keep(ref, tuple(r.decode(v) for v in n["tuple"]))
    if "set" in n:
        items = (r.decode(v) for v in n["set"])
        return r.keep(ref, frozenset(items) if n.get("frozen") else set(items))
    if "defaultdict" in n:
        factory = _FACTORIES.get(n["factory"])
        if factory is None:
            raise CheckpointError(f"not a defaultdict factory: {n['factory']}")
        mapping: dict = r.keep(ref, defaultdict(factory))
        items = n["defaultdict"]
    else:
        mapping = r.keep(ref, OrderedDict() if "ordered" in n else {})
        items = n["ordered"] if "ordered" in n else n["dict"]
    for k, v in items:
        mapping[r.decode(k)] = r.decode(v)
    return mapping


def _class(name: str) -> type:
    cls = allowed().get(name)
    if cls is None:
        raise CheckpointError(f"a checkpoint may not hold a {name}")
    return cls


def _object(r: _Reader, n: dict, ref: int) -> Any:
    cls: Any = _class(n["object"])
    obj = r.keep(ref, cls.__new__(cls))  # no __init__, no __setstate__: nothing of the class runs
    vars(obj).update({str(k): r.decode(v) for k, v in n["attrs"].items()})
    return obj


def _enum(r: _Reader, n: dict, ref: int) -> Enum:
    cls = _class(n["enum"])
    if not issubclass(cls, Enum):
        raise CheckpointError(f"not an enumeration: {n['enum']}")
    return r.keep(ref, cls[n["name"]])


def _torch_dtype(r: _Reader, n: dict, ref: int) -> torch.dtype:
    dtype = getattr(torch, str(n["torch_dtype"]), None)
    if not isinstance(dtype, torch.dtype):
        raise CheckpointError(f"not a tensor type: {n['torch_dtype']}")
    return r.keep(ref, dtype)


_KINDS = {
    "parameter": _parameter,
    "tensor": _tensor,
    "array": lambda r, n, ref: r.keep(ref, r.array(n["array"])),
    "scalar": lambda r, n, ref: r.keep(ref, np.dtype(str(n["scalar"])).type(n["value"])),
    "dtype": lambda r, n, ref: r.keep(ref, np.dtype(str(n["dtype"]))),
    "torch_dtype": _torch_dtype,
    "device": lambda r, n, ref: r.keep(ref, torch.device(str(n["device"]))),
    "generator": _generator,
    "function": lambda r, n, ref: r.keep(ref, _FUNCTIONS[str(n["function"])]),
    "list": _container,
    "tuple": _container,
    "set": _container,
    "dict": _container,
    "ordered": _container,
    "defaultdict": _container,
    "enum": _enum,
    "object": _object,
}


def loads(blob: bytes) -> Any:
    """The state a checkpoint blob holds; `CheckpointError` if it is not one this capa reads."""
    made_by = format_of(blob)
    if made_by != FORMAT:
        raise OtherFormat(made_by)
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as arrays:
            skeleton = json.loads(arrays[SKELETON].tobytes())
            return _Reader(arrays).decode(skeleton["root"])
    except CheckpointError:
        raise
    except Exception as err:  # noqa: BLE001 - a damaged or crafted blob: one clear error
        raise CheckpointError(f"unreadable ({type(err).__name__}: {err})") from None
