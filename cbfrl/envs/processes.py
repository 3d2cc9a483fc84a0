"""A Gymnasium environment in a process of its own, for :class:`~cbfrl.envs.gym_task.GymEnvs`.

A slow environment (one whose step costs more than a round trip through a pipe) can step its
copies side by side, each in its own process: :meth:`RemoteEnv.step_async` sends every copy its
action before :meth:`RemoteEnv.step_wait` collects any result (as Gymnasium's
``AsyncVectorEnv``, which cbfrl does not use because its copies reset together, where cbfrl's
drivers reset one copy at a time from its own seed). The process is started by ``spawn`` (JAX is
not fork-safe), so the function building the env and the spec's ``state`` function must be
importable: a Gymnasium id or module-level functions.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import pickle
from collections.abc import Callable
from typing import Any

import gymnasium as gym


def _serve(conn, build: Callable[[bool], gym.Env], state: Callable[[gym.Env], Any] | None, render: bool) -> None:
    """The worker: build the env, then answer commands until ``close`` (errors are sent back as
    their text, so the parent raises them where the call was made)."""
    try:
        env = build(render)
        conn.send(("ok", (env.observation_space, env.action_space, time_limit(env))))
    except Exception as e:  # (any failure of the user's env is reported, not lost)
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    while True:
        command, args = conn.recv()
        try:
            if command == "reset":
                obs, _ = env.reset(seed=args[0])
                out = (obs, state(env) if state else None)
            elif command == "step":
                result = env.step(args[0])
                if len(result) == 6:  # Safety-Gymnasium's step: (obs, reward, cost, terminated, truncated, info)
                    obs, reward, cost, terminated, truncated, _ = result
                else:
                    obs, reward, terminated, truncated, info = result
                    cost = info.get("cost") if isinstance(info, dict) else None
                out = (obs, reward, terminated, truncated, cost, state(env) if state else None)
            elif command == "render":
                out = env.render()
            elif command == "close":
                env.close()
                conn.send(("ok", None))
                return
            else:
                raise ValueError(f"unknown command {command!r}")
            conn.send(("ok", out))
        except Exception as e:
            conn.send(("error", f"{type(e).__name__}: {e}"))


def time_limit(env: Any) -> int | None:
    """The steps of ``env``'s TimeLimit wrapper, else its registration's ``max_episode_steps``
    (a copy in its own process: what its process read)."""
    if isinstance(env, RemoteEnv):
        return env.max_episode_steps
    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, gym.wrappers.TimeLimit):
            return int(e._max_episode_steps)
        e = e.env
    return getattr(env.spec, "max_episode_steps", None) if env.spec is not None else None


class RemoteEnv:
    """One env in its own process, with the calls :class:`GymEnvs` makes: ``reset``, ``step``
    (Gymnasium's five values; ``info`` holds only the step's cost), ``render``, and the state
    that the spec's ``state`` read after the last reset or step."""

    def __init__(
        self, build: Callable[[bool], gym.Env], state: Callable[[gym.Env], Any] | None, render: bool, name: str
    ):
        try:
            pickle.dumps((build, state))
        except Exception:  # (pickle raises several kinds for a lambda or a closure)
            raise ValueError(
                f"task {name!r}: envs in processes need a Gymnasium id or module-level functions (the env "
                "builder and the spec's state), which a new process can import; a lambda or a closure cannot be"
            ) from None
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_serve, args=(child, build, state, render), daemon=True)
        self._process.start()
        child.close()
        self.name = name
        self.observation_space, self.action_space, self.max_episode_steps = self._answer()
        self.spec = None
        self.state: Any = None

    def _answer(self) -> Any:
        try:
            kind, payload = self._conn.recv()
        except EOFError:
            raise RuntimeError(f"task {self.name!r}: the env's process ended") from None
        if kind == "error":
            raise RuntimeError(f"task {self.name!r}, in the env's process: {payload}")
        return payload

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._conn.send(("reset", (seed,)))
        obs, self.state = self._answer()
        return obs, {}

    def step_async(self, action) -> None:
        self._conn.send(("step", (action,)))

    def step_wait(self):
        obs, reward, terminated, truncated, cost, self.state = self._answer()
        return obs, reward, terminated, truncated, {} if cost is None else {"cost": cost}

    def step(self, action):
        self.step_async(action)
        return self.step_wait()

    def render(self):
        self._conn.send(("render", ()))
        return self._answer()

    def close(self) -> None:
        """End the env's process: asked to close its env, killed if it does not within 5 s (a step
        that hangs, or a process whose answers were never read)."""
        if self._conn.closed:
            return
        if self._process.is_alive():
            try:
                self._conn.send(("close", ()))
                if self._conn.poll(5):
                    self._conn.recv()
            except (BrokenPipeError, EOFError, OSError):
                pass
            self._process.join(timeout=5)
        if self._process.is_alive():
            self._process.kill()
        self._conn.close()

    def __del__(self):
        with contextlib.suppress(Exception):  # (at interpreter shutdown)
            self.close()
