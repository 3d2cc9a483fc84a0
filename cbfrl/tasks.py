"""A run's task from its arguments: one of the algorithm's own env ids, the import path of a
function building a user's task, or a Gymnasium env with the import path of its safety spec; and
the other way, the id or import path a run stores for an env or spec given as an object.
"""

from __future__ import annotations

import importlib
import inspect
import re
import sys
from collections.abc import Callable
from typing import Any

from cbfrl.algos import base

_IMPORT_PATH = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*")


def check_env(algorithm: base.Algorithm, env: str, spec: str = "") -> None:
    """``env`` names one of the algorithm's tasks or has the shape of an import path; with a
    ``spec``, it may also be any Gymnasium id, and the spec must be an import path."""
    if spec:
        if not _IMPORT_PATH.fullmatch(spec):
            raise ValueError(
                f"spec {spec!r} must be the import path module:name of a SafetySpec (or a function making one)"
            )
        if not env:
            raise ValueError("a spec needs an env: a Gymnasium id or module:function building the env")
        return
    if env not in algorithm.tasks and not _IMPORT_PATH.fullmatch(env):
        raise ValueError(
            f"env {env!r} is not one {algorithm.name} runs on: choose from {sorted(algorithm.tasks)}, "
            "give the import path module:function of a function that builds your task, or a "
            "Gymnasium id with --spec module:name, its safety spec"
        )


def _imported(path: str, what: str) -> Any:
    module, _, name = path.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"{what} {path!r}: cannot import it ({e})") from None


def _takes_no_arguments(fn: Callable) -> bool:
    try:
        inspect.signature(fn).bind()
    except (TypeError, ValueError):
        return False
    return True


def make_task(algorithm: base.Algorithm, env: str, spec: str = "") -> Any:
    """The task of ``env``: one of the algorithm's own ids, or ``"module:function"``, the import
    path of a function of no arguments that builds the task (a user's
    :class:`~cbfrl.envs.base.SafeTask` or :class:`~cbfrl.envs.gym_task.GymTask`; run
    directories store the path, so resuming rebuilds it). With ``spec``, the import path of a
    :class:`~cbfrl.envs.gym_task.SafetySpec` (or of a function of no arguments returning one),
    ``env`` is a Gymnasium environment, a registered id or ``"module:function"`` building it, and
    the task is the :class:`~cbfrl.envs.gym_task.GymTask` of the two."""
    check_env(algorithm, env, spec)
    if spec:
        from cbfrl.envs.gym_task import GymTask, SafetySpec

        safety = _imported(spec, "spec")
        if callable(safety) and _takes_no_arguments(safety):
            safety = safety()
        if not isinstance(safety, SafetySpec):
            raise ValueError(f"spec {spec!r} is not a cbfrl SafetySpec (it is a {type(safety).__name__})")
        make = _imported(env, "env") if _IMPORT_PATH.fullmatch(env) else env
        if not isinstance(make, str) and not callable(make):
            raise ValueError(f"env {env!r} is not a function (it is a {type(make).__name__})")
        return GymTask(make, safety, name=env)
    if env in algorithm.tasks:
        return algorithm.tasks[env]()
    build = _imported(env, "env")
    if not callable(build):
        raise ValueError(f"env {env!r} is not a function (it is a {type(build).__name__})")
    return build()


def env_id(env: Any, argument: str = "env") -> str:
    """An env (or spec) argument as a run stores it: an id or import path as given; a module-level
    function, or a function or spec (a ``SafetySpec``) bound to a module-level name, as its
    import path. ``argument`` names it in the error."""
    if isinstance(env, str):
        return env
    module, name = getattr(env, "__module__", None), getattr(env, "__qualname__", "")
    if callable(env) and module not in (None, "__main__") and name.isidentifier():
        return f"{module}:{name}"
    # an object bound to a module-level name: a spec (a SafetySpec), or a lambda given a name
    bound = _module_level_name(env) if argument == "spec" or callable(env) else None
    if bound:
        return bound
    if argument == "env" and type(env).__name__ == "SafetySpec":
        raise ValueError(
            f"a SafetySpec is the spec= argument; env is the Gymnasium env it makes a task of, got env={env!r}"
        )
    what = {"env": "an env id, an import path module:function", "spec": "an import path module:name"}[argument]
    kind = "a lambda or a nested function" if callable(env) and not name.isidentifier() else type(env).__name__
    raise ValueError(
        f"{argument} must be {what}, or a module-level function or object of an importable module (a "
        f"run stores how to rebuild its task, and {kind} has no import path; a script's own names are "
        f"__main__'s: give 'script_module:name'), got {env!r}"
    )


def _module_level_name(obj: Any) -> str | None:
    """``module:name`` of the one global of an imported module (not ``__main__``) bound to this
    very object; None when there is none or more than one."""
    found = {
        f"{m}:{k}"
        for m, mod in list(sys.modules.items())
        if m != "__main__" and mod is not None
        for k, v in list(getattr(mod, "__dict__", {}).items())
        if v is obj and k.isidentifier() and not k.startswith("_")
    }
    return found.pop() if len(found) == 1 else None
