"""`import capa` registers capa's Gymnasium environments, as Gymnasium's convention asks,
without importing Gymnasium (which `capa --help` must not pay for).

If Gymnasium is already imported, the environments are registered at once; otherwise a
finder waits on `sys.meta_path` for Gymnasium's own import and registers them as soon as its
package has run. The environment modules themselves load only when an environment is made.
"""

from __future__ import annotations

import sys
from importlib.machinery import ModuleSpec, PathFinder
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Sequence
    from importlib.abc import Loader
    from types import ModuleType
    from typing import Any

ENVS = (  # id, entry point, vector entry point
    ("capa/CartPoleABA-v0", "capa.rl.envs.cartpole_aba:CartPoleABA", "capa.rl.envs.vector:CartPoleABAVector"),
    ("capa/HRITaskSelect-v0", "capa.rl.taskset.training:make_env", None),
)


def register_envs() -> None:
    from gymnasium.envs.registration import register, registry

    for env_id, entry_point, vector in ENVS:
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point, vector_entry_point=vector)


class _Registering:
    """Gymnasium's own loader, which registers capa's environments once the package has run."""

    def __init__(self, inner: Loader) -> None:
        self._inner = inner

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)  # resources, source, and the rest: Gymnasium's loader answers

    def create_module(self, spec: ModuleSpec) -> ModuleType | None:
        return self._inner.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        self._inner.exec_module(module)
        register_envs()


class _AfterGymnasium:  # a finder needs only find_spec (importlib.abc's base would cost every start 17 ms)
    def find_spec(
        self, name: str, path: Sequence[str] | None = None, target: ModuleType | None = None
    ) -> ModuleSpec | None:
        if name != "gymnasium":
            return None
        sys.meta_path.remove(self)  # once: the next finders find the real package
        spec = PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _Registering(spec.loader)  # type: ignore[assignment]
        return spec


def install() -> None:
    if "gymnasium" in sys.modules:
        register_envs()
    elif not any(isinstance(f, _AfterGymnasium) for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterGymnasium())
